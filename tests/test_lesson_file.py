"""Lesson files (session/lesson_file.py): a scene's lesson written and read back to the same
lesson, and every kind of bad file refused whole with the place named."""

from __future__ import annotations

import json

import pytest

from session.lesson_file import MAX_FILE_BYTES, LessonFileError, read_lesson, write_lesson
from session.optypes.lesson import lesson_of
from session.scene import apply, scene_hash
from tests.test_lesson_ops import CAM, base_log


def test_a_written_lesson_reads_back_to_the_same_lesson():
    log = base_log()
    text = write_lesson(log.scene)
    doc = json.loads(text)
    assert doc["format"] == "lattice-lesson" and doc["version"] == 1
    assert [s["step"] for s in doc["steps"]] == ["preop", "lines", "rotate"]
    assert doc["steps"][1]["segment"] is None and doc["steps"][0]["segment"] == [0.0, 0.0]
    op = read_lesson(text.encode())
    again = apply(log.scene, log.stamp(op))
    assert lesson_of(again) == lesson_of(log.scene)
    assert scene_hash(again) == scene_hash(log.scene)
    assert write_lesson(again) == text


def _file(**changes) -> str:
    doc = {
        "format": "lattice-lesson",
        "version": 1,
        "title": "t",
        "steps": [{"step": "a", "camera": CAM}],
    }
    doc.update(changes)
    return json.dumps(doc)


BAD_FILES = [
    ("not-json", '{"format": "lattice-lesson",', "is not JSON: Expecting"),
    ("not-utf8", b"\xff\xfe{}", "is not UTF-8 text (byte 0)"),
    ("array", "[]", "is not a JSON object"),
    ("other-format", _file(format="lattice-recording"), "is not a lesson file"),
    ("version-2", _file(version=2), "has version 2; this reader knows version 1"),
    ("extra-key", _file(author="x"), "unknown key 'author'"),
    (
        "no-steps",
        json.dumps({"format": "lattice-lesson", "version": 1}),
        "steps=None (NoneType) is not a list",
    ),
    (
        "bad-fov",
        _file(steps=[{"step": "a", "camera": {**CAM, "fov": 0}}]),
        "steps[0].camera.fov=0.0 is outside [0.001, 179.0]",
    ),
    (
        "unknown-step-key",
        _file(steps=[{"step": "a", "camera": CAM, "zoom": 1}]),
        "steps[0] has no field 'zoom'",
    ),
    ("too-large", " " * (MAX_FILE_BYTES + 1), f"has {MAX_FILE_BYTES + 1} bytes"),
]


@pytest.mark.parametrize(
    ("data", "text"), [r[1:] for r in BAD_FILES], ids=[r[0] for r in BAD_FILES]
)
def test_bad_files_are_refused_naming_the_place(data, text):
    with pytest.raises(LessonFileError) as info:
        read_lesson(data, name="cleft.json")
    assert str(info.value).startswith("cleft.json"), str(info.value)
    assert text in str(info.value), str(info.value)
