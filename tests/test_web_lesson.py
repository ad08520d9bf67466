"""The lesson in Chromium: a presenter walks the cleft-lip lesson on one page while a viewer's
page follows; at every step both pages are at the same step, show the same nodes at the same
opacity from the step's camera, and their canvases match pixel for pixel. Then a step is added
from the presenter's view and the lesson is exported and imported again. Needs a built client
(clients/web/dist)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import pytest_asyncio

from lattice_testkit.web import WEB
from session.server import ServerConfig, start_server
from tests.lesson_support import build_lesson
from tests.test_web_app import until
from tests.web_support import canvas_pixels

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

#: Tessellation number of both pages: the same n on both (the automatic choice times the page).
N = 3


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def pages(browser, tmp_path_factory):
    if not (WEB / "dist" / "index.html").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    folder = tmp_path_factory.mktemp("web_lesson")
    running = await start_server(ServerConfig(folder / "data"))
    await running.server.create_session("s1")
    content = await build_lesson(running.server)
    signer = running.server.signer
    errors: list[str] = []
    opened = []
    for role in ("presenter", "viewer"):
        page = await browser.new_page(viewport={"width": 560, "height": 420})
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        await page.goto(running.server.link(signer.mint("s1", role, name=role)))
        await until(page, "window.latticeApp && window.latticeApp.state().complete", 30)
        await page.evaluate(f"window.latticeApp.setTessellation({N})")
        opened.append(page)
    try:
        yield running, content, opened[0], opened[1], errors
    finally:
        for page in opened:
            await page.close()
        await running.stop()


async def _settled(page, step: str, end: float | None) -> dict:
    """Until the page is at ``step`` with the timeline at ``end`` (when the step plays one) and
    every model drawn; returns its state."""
    await until(page, f"window.latticeApp.lesson()?.current === {json.dumps(step)}", 15)
    if end is not None:
        await until(
            page,
            f"(() => {{ const p = window.latticeApp.state().playback;"
            f" return !p.playing && Math.abs(p.position - {end}) < 1e-9; }})()",
            20,
        )
    await until(page, "window.latticeApp.state().complete && !window.latticeApp.state().building")
    await page.evaluate("window.latticeApp.redraw ? window.latticeApp.redraw() : null")
    return await page.evaluate("window.latticeApp.state()")


async def test_two_pages_walk_the_lesson_step_by_step(pages):
    _running, content, presenter, viewer, errors = pages
    steps = content["lesson"]["steps"]
    shots = []
    for i, step in enumerate(steps):
        if i:
            await presenter.evaluate("window.latticeApp.lessonNext()")
        end = None if step.get("segment") is None else step["segment"][1]
        states = [await _settled(page, step["step"], end) for page in (presenter, viewer)]
        hashes = [await p.evaluate("window.latticeApp.sceneHash()") for p in (presenter, viewer)]
        assert hashes[0] == hashes[1], f"step {step['step']}: the pages' scenes differ"
        wanted = {node: opacity for node, opacity in step["nodes"]}
        for state in states:
            shown = {k: n["opacity"] for k, n in state["nodes"].items() if n["visible"]}
            assert shown == wanted, f"step {step['step']}: {shown} shown, {wanted} wanted"
            cam = state["camera"]
            assert cam["eye"] == pytest.approx(step["camera"]["eye"], abs=1e-6)
            assert cam["target"] == pytest.approx(step["camera"]["target"], abs=1e-6)
            assert cam["fov"] == step["camera"]["fov"]
        a, b = await canvas_pixels(presenter), await canvas_pixels(viewer)
        diff = np.abs(a.astype(int) - b.astype(int)).max(axis=2)
        assert (diff > 2).mean() < 1e-3, f"step {step['step']}: {(diff > 2).mean():.2%} differ"
        shots.append(a)
    # Every step shows something new: consecutive canvases differ.
    for i in range(1, len(shots)):
        changed = (np.abs(shots[i].astype(int) - shots[i - 1].astype(int)).max(axis=2) > 16).mean()
        assert changed > 0.01, f"step {steps[i]['step']} looks like the step before it"
    assert errors == []


async def test_the_viewer_may_not_lead_and_previous_goes_back(pages):
    _, _content, presenter, viewer, errors = pages
    code = await viewer.evaluate("window.latticeApp.lessonNext().then(() => 'sent', (e) => e.code)")
    assert code == "forbidden"
    await presenter.evaluate("window.latticeApp.lessonGo('flaps')")
    await presenter.evaluate("window.latticeApp.lessonPrevious()")
    for page in (presenter, viewer):
        await until(page, "window.latticeApp.lesson().current === 'design'")
    assert errors == []


async def test_a_view_added_as_a_step_and_the_lesson_round_trips_through_a_file(pages):
    _, content, presenter, viewer, errors = pages
    await presenter.evaluate("window.latticeApp.lessonGo('landmarks')")
    await until(presenter, "window.latticeApp.lesson().current === 'landmarks'")
    await presenter.evaluate("window.latticeApp.lookAt([80, -120, 10], [5, 0, -5])")
    await presenter.evaluate(
        "window.latticeApp.addStepFromView({step: 'side', title: 'From the side', hold: true})"
    )
    await until(viewer, "window.latticeApp.lesson().steps.some((s) => s.step === 'side')")
    side = await viewer.evaluate("window.latticeApp.lesson().steps.at(-1)")
    assert side["title"] == "From the side"
    assert side["camera"]["eye"] == pytest.approx([80, -120, 10])
    assert sorted(n for n, _ in side["nodes"]) == sorted(
        n for n, _ in content["lesson"]["steps"][1]["nodes"]
    )
    assert sorted(side["annotations"]) == sorted(content["annotations"])  # the step's pins
    assert side["segment"][0] == side["segment"][1]
    exported = await presenter.evaluate("window.latticeApp.exportLesson()")
    doc = json.loads(exported)
    assert [s["step"] for s in doc["steps"]][-1] == "side"
    await presenter.evaluate("window.latticeApp.removeStep('side')")
    await until(viewer, "!window.latticeApp.lesson().steps.some((s) => s.step === 'side')")
    await presenter.evaluate(f"window.latticeApp.importLesson({json.dumps(exported)})")
    await until(viewer, "window.latticeApp.lesson().steps.some((s) => s.step === 'side')")
    again = await viewer.evaluate("window.latticeApp.exportLesson()")
    assert again == exported
    bad = await presenter.evaluate(
        "window.latticeApp.importLesson('{\"format\": \"x\"}').then(() => 'sent', (e) => e.message)"
    )
    assert "not a lesson file" in bad
    assert errors == []
