"""The jaw scene in Chromium: two pages (presenter and viewer) of one session show the same
mandible pose at the same shared time, while it plays and after a seek, as the server's own
``node_matrix`` computes it; both draw the trails the server computes, and the presenter puts
a new trail on the model with the Trail tool. Needs a built client (clients/web/dist)."""

from __future__ import annotations

import numpy as np
import pytest
import pytest_asyncio

from lattice_testkit.web import WEB
from scenes.stage import build_scene
from session.optypes.motion import PART
from session.server import ServerConfig, start_server
from session.timeline import node_matrix
from session.trails import trail_path
from tests.test_web_app import until
from tests.web_support import canvas_pixels

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.asyncio(loop_scope="session")]

#: From the right side of the head, level with the teeth: the incisal path is seen edge-on.
SIDE = ([220.0, -60.0, 45.0], [0.0, -40.0, 45.0])


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def jaw(browser, tmp_path_factory):
    if not (WEB / "dist" / "index.html").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    running = await start_server(ServerConfig(tmp_path_factory.mktemp("web_jaw") / "data"))
    session = await build_scene(running.server, "jaw")
    signer = running.server.signer
    errors: list[str] = []
    pages = []
    for role in ("presenter", "viewer"):
        page = await browser.new_page(viewport={"width": 960, "height": 560})  # panel beside
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        await page.goto(running.server.link(signer.mint(session, role, name=role)))
        await until(
            page,
            "(() => { const a = window.latticeApp; if (!a) return false; const s = a.state();"
            " return s.status === 'live' && s.shown.length === 3 && !s.building; })()",
            60,
        )
        pages.append(page)
    try:
        yield running, session, pages[0], pages[1], errors
    finally:
        for page in pages:
            await page.close()
        await running.stop()
    assert errors == [], errors


def _scene(running, session):
    return running.server.rooms[session].committed_scene


async def _synced(pages, seq: int) -> None:
    for page in pages:
        await until(page, f"window.latticeApp.state().seq >= {seq}", 5)


async def test_both_pages_show_the_same_pose_at_the_same_shared_time(jaw):
    running, session, presenter, viewer, _ = jaw
    seq = await presenter.evaluate(
        "(async () => { const a = window.latticeApp; await a.seek(0);"
        " return a.play({loop: true}); })()"
    )
    await _synced((presenter, viewer), seq)
    scene = _scene(running, session)
    assert scene.playback.current.playing and scene.playback.current.rate == 0.25
    worst_pages = worst_server = worst_frame = 0.0
    for _ in range(6):
        shared = await presenter.evaluate("window.latticeApp.serverTime() + 0.25")
        expression = f"window.latticeApp.nodeMatrix('mandible', {shared})"
        a = np.array(await presenter.evaluate(expression))
        b = np.array(await viewer.evaluate(expression))
        want = node_matrix(scene, "mandible", shared).ravel()
        worst_pages = max(worst_pages, float(np.abs(a - b).max()))
        worst_server = max(worst_server, float(np.abs(a - want).max()))
        # What each page drew: its last frame's matrix at that frame's server time.
        for page in (presenter, viewer):
            frame = await page.evaluate("window.latticeApp.frameMatrix('mandible')")
            drawn = node_matrix(scene, "mandible", frame["time"]).ravel()
            worst_frame = max(worst_frame, float(np.abs(np.array(frame["matrix"]) - drawn).max()))
        await presenter.wait_for_timeout(170)
    assert worst_pages < 1e-9 and worst_server < 1e-9 and worst_frame < 1e-9, (
        worst_pages,
        worst_server,
        worst_frame,
    )
    # The pose moves: over one loop (3.2 s of shared time at a quarter speed; the last quarter
    # of the motion is at rest) the matrices a quarter second apart differ somewhere.
    t = await viewer.evaluate("window.latticeApp.serverTime()")
    poses = np.array([node_matrix(scene, "mandible", t + 0.25 * k) for k in range(14)])
    assert np.abs(np.diff(poses, axis=0)).max() > 0.01


async def test_a_seek_pauses_both_pages_on_the_same_pose(jaw):
    running, session, presenter, viewer, _ = jaw
    seq = await presenter.evaluate(
        "(async () => { const a = window.latticeApp; await a.pause(); return a.seek(0.31); })()"
    )
    await _synced((presenter, viewer), seq)
    scene = _scene(running, session)
    later = await presenter.evaluate("window.latticeApp.serverTime() + 1.0")
    want = node_matrix(scene, "mandible", later).ravel()
    track = scene.tracks["hinge_open_chew"]
    k = track.times.index(0.31)
    assert np.allclose(want[[3, 7, 11]], track.poses[k][:3])  # a keyframe's translation
    for page in (presenter, viewer):
        await until(page, "window.latticeApp.state().playback.position === 0.31", 5)
        await page.wait_for_timeout(100)  # a frame after the seek arrived
        frame = await page.evaluate("window.latticeApp.frameMatrix('mandible')")
        assert np.abs(np.array(frame["matrix"]) - want).max() < 1e-9


async def test_both_pages_draw_the_servers_trails(jaw):
    running, session, presenter, viewer, _ = jaw
    scene = _scene(running, session)
    for page in (presenter, viewer):
        trails = {t["id"]: t for t in await page.evaluate("window.latticeApp.trails()")}
        assert set(trails) == set(scene.part(PART))
        for trail_id, trail in trails.items():
            times, points = trail_path(scene, trail_id)
            assert trail["times"] == times.tolist()
            assert np.abs(np.array(trail["points"]) - points.ravel()).max() < 1e-9
    counts = []
    for page in (presenter, viewer):
        await page.evaluate(f"window.latticeApp.lookAt({SIDE[0]}, {SIDE[1]})")
        await page.wait_for_timeout(300)
        shot = await canvas_pixels(page)
        # The incisor's trail, (1.0, 0.78, 0.1) lit: yellow, which neither the ivory bone,
        # the white teeth, the pink nor the light blue condyle trails are.
        r, g, b = (shot[..., c].astype(int) for c in range(3))
        counts.append(int(((r > 200) & (g > 150) & (b < 130)).sum()))
    assert min(counts) > 40, counts  # the incisal path, over the bone, on both pages
    assert await viewer.evaluate("document.querySelector('input[value=trail]').disabled")


async def test_the_trail_tool_puts_a_trail_on_the_picked_point(jaw):
    running, session, presenter, viewer, _ = jaw
    await presenter.evaluate(f"window.latticeApp.lookAt({SIDE[0]}, {SIDE[1]})")
    box = await presenter.locator("#view").bounding_box()
    hit = None
    for dx, dy in ((0, 60), (-40, 80), (40, 80), (0, 100)):  # the mandible's body, below centre
        x, y = box["x"] + box["width"] / 2 + dx, box["y"] + box["height"] / 2 + dy
        hit = await presenter.evaluate(f"window.latticeApp.pick({x}, {y})")
        if hit and hit["node"] == "mandible":
            break
    assert hit and hit["node"] == "mandible", hit
    await presenter.check("input[value=trail]")
    await presenter.fill("#trail-name", "Gonion (picked)")
    await presenter.mouse.click(x, y)
    await until(
        viewer,
        "window.latticeApp.trails().some((t) => t.name === 'Gonion (picked)')",
        5,
    )
    scene = _scene(running, session)
    trail = next(t for t in scene.part(PART).values() if t.name == "Gonion (picked)")
    exact = await presenter.evaluate(
        f"window.latticeApp.surfacePoint('mandible', {hit['patch']}, {hit['u']}, {hit['v']})"
    )
    assert trail.node == "mandible"
    assert np.abs(np.array(trail.point) - exact["exact"]).max() < 1e-3 * exact["diagonal"]
    await presenter.check("input[value=orbit]")
