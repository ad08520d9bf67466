"""The README's API tour is a doctest: its examples and the values they show cannot drift."""

from __future__ import annotations

import doctest
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_api_tour_runs_as_written(tmp_path, monkeypatch):
    text = README.read_text(encoding="utf-8")
    tour = re.search(r"## API tour\n.*?```pycon\n(.*?)```", text, re.S)
    assert tour is not None, "README.md has no ```pycon block under '## API tour'"
    monkeypatch.chdir(tmp_path)  # the tour writes jaw.lat and jaw.ply
    test = doctest.DocTestParser().get_doctest(tour.group(1), {}, "README API tour", None, 0)
    assert len(test.examples) >= 15
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    runner.run(test, out=print)
    assert runner.failures == 0, f"{runner.failures} README example(s) gave other output"
