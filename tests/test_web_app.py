"""The conference view in Chromium: two pages (presenter and viewer) on one live server.

Every test starts a fresh server with the demo session (the built-in mandible, a looping jaw
track and a note), opens the presenter's and the viewer's join links, and drives the pages
through ``window.latticeApp`` (docs/web-client.md). Needs a built client (clients/web/dist).
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import aiohttp
import numpy as np
import pytest
import pytest_asyncio
from PIL import Image

from lattice_testkit.web import WEB
from session.demo import setup_demo
from session.server import ServerConfig, start_server
from session.web import CONTENT_SECURITY_POLICY

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.asyncio(loop_scope="session")]

XSS = "<img src=x onerror=alert(1)>"
BACKGROUND = np.array([0x20, 0x24, 0x2B])


async def until(page, expression: str, timeout: float = 5.0):
    """Poll a JS expression until it is truthy; returns its value (CSP forbids eval-based
    wait_for_function, but CDP evaluation is allowed)."""
    deadline = time.monotonic() + timeout
    while True:
        value = await page.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {expression}")
        await asyncio.sleep(0.03)


@dataclass
class Conference:
    running: object
    data: Path
    session: str
    presenter: object
    viewer: object
    dialogs: list
    errors: list

    async def server_hash(self) -> tuple[int, str]:
        signer = self.running.server.signer
        token = signer.mint(self.session, "host", name="checker")
        url = f"{self.running.url}/api/sessions/{self.session}"
        async with aiohttp.ClientSession() as http, http.get(url, params={"token": token}) as r:
            body = await r.json()
        return body["seq"], body["hash"]


async def _open(browser, link: str, dialogs: list, errors: list):
    page = await browser.new_page(viewport={"width": 800, "height": 520})
    page.on("dialog", lambda d: dialogs.append(d.message))
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    await page.goto(link)
    await until(page, "window.latticeApp && window.latticeApp.state().shown.length > 0", 20)
    return page


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def live(browser, tmp_path_factory):
    """One server, demo session and pair of pages for the module (tests reset what they use)."""
    if not (WEB / "dist" / "index.html").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    data = tmp_path_factory.mktemp("web_app") / "data"
    running = await start_server(ServerConfig(data))
    session = await setup_demo(running.server)
    signer = running.server.signer
    dialogs: list[str] = []
    errors: list[str] = []
    presenter = await _open(
        browser, running.server.link(signer.mint(session, "presenter", name="Presenter")),
        dialogs, errors,
    )  # fmt: skip
    viewer = await _open(
        browser, running.server.link(signer.mint(session, "viewer", name="Viewer <b>x</b>")),
        dialogs, errors,
    )  # fmt: skip
    conf = Conference(running, data, session, presenter, viewer, dialogs, errors)
    try:
        yield conf
    finally:
        for page in (presenter, viewer):
            await page.close()
        await conf.running.stop()


IDENTITY = "[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]"


@pytest_asyncio.fixture(loop_scope="session")
async def conference(live):
    """The module's conference with the model shown plain: opaque, visible, unmoved, n=4, and
    the timeline paused at 0 (where the jaw track's pose is the identity)."""
    seq = await live.presenter.evaluate(
        "(async () => { const a = window.latticeApp; a.setTessellation(4);"
        " await a.setOpacity('mandible', 1); await a.setVisible('mandible', true);"
        f" await a.setTransform('mandible', {IDENTITY}); await a.pause(); return a.seek(0); }})()"
    )
    await _synced(live, seq, 5.0)
    yield live
    assert live.errors == [], live.errors


async def _hashes(conf: Conference) -> list[str]:
    return [
        await p.evaluate("window.latticeApp.sceneHash()") for p in (conf.presenter, conf.viewer)
    ]


async def _synced(conf: Conference, seq: int, timeout: float = 1.0) -> float:
    """Seconds until both pages have applied ``seq``; fails past ``timeout``."""
    start = time.monotonic()
    for page in (conf.presenter, conf.viewer):
        await until(page, f"window.latticeApp.state().seq >= {seq}", timeout)
    return time.monotonic() - start


async def test_edits_reach_the_viewer_within_a_second_with_equal_hashes(conference):
    conf = conference
    p = conf.presenter
    edits = [
        "window.latticeApp.setOpacity('mandible', 0.35)",
        "window.latticeApp.setTransform('mandible', [1,0,0,5, 0,1,0,-2, 0,0,1,3, 0,0,0,1])",
        f"window.latticeApp.annotate('mandible', 3, 0.25, 0.75, {json.dumps(XSS)})",
        "window.latticeApp.addIncision('mandible', [[10, .5, .5], [11, .5, .5], [12, .2, .8]])",
        "window.latticeApp.chat('Look at the condyle')",
        "window.latticeApp.pause()",
        "window.latticeApp.seek(1.1)",
    ]
    for expression in edits:
        seq = await p.evaluate(expression)
        assert await _synced(conf, seq) < 1.0
    state = await conf.viewer.evaluate("window.latticeApp.state()")
    node = state["nodes"]["mandible"]
    assert node["opacity"] == 0.35
    assert node["transform"][3] == 5 and node["transform"][11] == 3
    assert [a["text"] for a in state["annotations"]][-1] == XSS
    assert state["incisions"][0]["points"][2] == [12, 0.2, 0.8]
    assert state["chat"][-1]["text"] == "Look at the condyle"
    assert state["playback"]["playing"] is False
    assert state["playback"]["position"] == pytest.approx(1.1)
    first, second = await _hashes(conf)
    assert first == second
    seq, server = await conf.server_hash()
    assert state["seq"] == seq and first == server
    for page in (conf.presenter, conf.viewer):  # the pages' own check against the server
        assert await page.evaluate("window.latticeApp.verifyHash()") is True

    # Playing again: both pages run the same timeline (offset by their own clock estimates).
    seq = await p.evaluate("window.latticeApp.setRate(2).then(() => window.latticeApp.play())")
    await _synced(conf, seq)
    await asyncio.sleep(0.3)
    probe = (
        "(() => { const a = window.latticeApp; const s = a.state().playback;"
        " return [s.playing, s.position, a.serverTime()]; })()"
    )
    samples = [await page.evaluate(probe) for page in (conf.presenter, conf.viewer)]
    assert all(playing for playing, _, _ in samples)
    # position = p0 + 2 (t - t0) mod 2.2 on both: compare after removing the rate term.
    phase = [(pos - 2 * t) % 2.2 for _, pos, t in samples]
    assert min(abs(phase[0] - phase[1]), 2.2 - abs(phase[0] - phase[1])) < 0.05


async def test_triangle_count_follows_the_formula_and_lod_swaps_free_memory(conference):
    page = conference.presenter
    state = await page.evaluate("window.latticeApp.state()")
    model = state["nodes"]["mandible"]["model"]
    info = conference.running.server.model_info(model)
    patches = info["n_patches"]
    baseline = None
    for n in (1, 2, 5, 8, 3):
        frames = await page.evaluate("window.latticeApp.state().frames")
        count = await page.evaluate(f"window.latticeApp.setTessellation({n})")
        assert count == 2 * n * n * patches
        assert await page.evaluate("window.latticeApp.triangleCount()") == count
        # renderer.info counts a geometry once a frame has drawn it
        await until(page, f"window.latticeApp.state().frames > {frames}")
        memory = await page.evaluate("window.latticeApp.rendererInfo()")
        baseline = baseline or memory["geometries"]
        assert memory["geometries"] == baseline  # the old geometry was disposed
    shown = await page.evaluate("document.getElementById('tris').textContent")
    assert shown.replace(",", "").startswith(str(2 * 9 * patches))


async def test_automatic_detail_picks_the_largest_affordable_n(conference):
    """The viewer page never set n by hand: the automatic level of detail chose it from the
    speed it measured, as the largest n within both budgets."""
    page = conference.viewer
    detail = await until(page, "window.latticeApp.detail().choice && window.latticeApp.detail()")
    choice = detail["choice"]
    state = await page.evaluate("window.latticeApp.state()")
    info = conference.running.server.model_info(state["nodes"]["mandible"]["model"])
    assert choice["patches"] == info["n_patches"]
    assert choice["softwareRendering"]  # the tests launch Chromium with --disable-gpu: SwiftShader

    def fits(n: int) -> bool:
        return (
            choice["msPerVertex"] * choice["patches"] * n * n <= choice["msBudget"]
            and 2 * choice["patches"] * n * n <= choice["triangleBudget"]
        )

    assert detail["auto"] and state["auto"] and detail["n"] == choice["n"] == state["n"]
    assert choice["n"] == 1 or fits(choice["n"])
    assert choice["n"] == 16 or not fits(choice["n"] + 1)
    assert state["triangles"] == 2 * choice["n"] ** 2 * choice["patches"]
    # Setting n by hand turns it off; turning it on chooses again.
    await page.evaluate("window.latticeApp.setTessellation(3)")
    assert (await page.evaluate("window.latticeApp.detail()"))["auto"] is False
    assert not await page.evaluate("document.getElementById('lod-auto').checked")
    await page.evaluate("window.latticeApp.setAutoDetail(true)")
    again = await until(
        page, "(d => d.choice && d.n === d.choice.n && d)(window.latticeApp.detail())"
    )
    assert again["auto"] and await page.evaluate("document.getElementById('lod-auto').checked")


def _model_pixels(png: bytes) -> tuple[np.ndarray, float]:
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    canvas = image[:, :500]  # the view; the side panel is on the right
    far = np.abs(canvas - BACKGROUND).sum(axis=2) > 60
    return canvas, float(far.mean())


async def test_screenshot_shows_the_model_and_opacity_changes_it(conference):
    page = conference.presenter
    await page.evaluate("window.latticeApp.pause()")
    await asyncio.sleep(0.2)
    canvas = await page.query_selector("#view")
    shot = await canvas.screenshot()
    pixels, covered = _model_pixels(shot)
    assert 0.03 < covered < 0.8, covered  # the model fills part of the view, not all of it
    lit = pixels[np.abs(pixels - BACKGROUND).sum(axis=2) > 60]
    # Lit bone colour (0.93, 0.89, 0.80): light, warm grey; not the background, not saturated.
    assert lit.mean() > 110 and (lit[:, 0] >= lit[:, 2] - 8).mean() > 0.9
    await page.evaluate("window.latticeApp.setOpacity('mandible', 0.2)")
    await until(page, "window.latticeApp.state().nodes.mandible.opacity === 0.2")
    await asyncio.sleep(0.2)
    faded, _ = _model_pixels(await canvas.screenshot())
    changed = np.abs(faded - pixels).sum(axis=2) > 30
    assert changed.mean() > 0.5 * covered  # the faded model looks different where it was
    seq = await page.evaluate("window.latticeApp.setVisible('mandible', false)")
    await _synced(conference, seq)
    await asyncio.sleep(0.2)
    _, covered_hidden = _model_pixels(await canvas.screenshot())
    assert covered_hidden < 0.2 * covered


async def test_viewer_cannot_edit(conference):
    viewer = conference.viewer
    before = await viewer.evaluate("window.latticeApp.sceneHash()")
    attempts = [
        "window.latticeApp.setOpacity('mandible', 0.1)",
        "window.latticeApp.setTransform('mandible', [2,0,0,0, 0,2,0,0, 0,0,2,0, 0,0,0,1])",
        "window.latticeApp.annotate('mandible', 0, 0.5, 0.5, 'nope')",
        "window.latticeApp.play()",
    ]
    for expression in attempts:
        code = await viewer.evaluate(f"{expression}.then(() => 'accepted', (e) => e.code)")
        assert code == "forbidden", expression
    assert await viewer.evaluate("window.latticeApp.sceneHash()") == before
    disabled = await viewer.evaluate(
        "[...document.querySelectorAll('.edit, .stage')].every((e) => e.disabled)"
    )
    assert disabled
    # Chat stays open to viewers, and their name is shown as text.
    seq = await viewer.evaluate("window.latticeApp.chat('question from the viewer')")
    await _synced(conference, seq)
    people = await conference.presenter.evaluate("document.getElementById('people').textContent")
    assert "Viewer <b>x</b>" in people


async def test_annotation_html_is_shown_as_text(conference):
    page = conference.presenter
    seq = await page.evaluate(
        f"window.latticeApp.annotate('mandible', 2, 0.5, 0.5, {json.dumps(XSS)})"
    )
    await _synced(conference, seq)
    for p in (conference.presenter, conference.viewer):
        listed = await p.evaluate("document.getElementById('annotations').textContent")
        assert XSS in listed
        assert await p.evaluate("document.querySelectorAll('img').length") == 0
    assert conference.dialogs == []
    async with aiohttp.ClientSession() as http, http.get(conference.running.url + "/") as r:
        assert r.headers["Content-Security-Policy"] == CONTENT_SECURITY_POLICY
        assert "'unsafe-inline'" not in r.headers["Content-Security-Policy"]


async def test_pick_refined_by_projection_lands_on_the_surface(conference):
    page = conference.presenter
    await page.evaluate("window.latticeApp.pause()")
    await asyncio.sleep(0.2)
    box = await page.evaluate(
        "(() => { const r = document.getElementById('view').getBoundingClientRect();"
        " return [r.left, r.top, r.width, r.height]; })()"
    )
    hit = None
    for fx, fy in ((0.5, 0.62), (0.3, 0.55), (0.7, 0.55), (0.22, 0.4)):
        hit = await page.evaluate(
            f"window.latticeApp.pick({box[0] + fx * box[2]}, {box[1] + fy * box[3]})"
        )
        if hit:
            break
    assert hit is not None, "no ray hit the model"
    assert 0 <= hit["u"] <= 1 and 0 <= hit["v"] <= 1
    assert hit["distance"] < 0.01  # the n = 4 triangles are within 1 % of the exact surface
    seq = await page.evaluate(
        f"window.latticeApp.annotate('mandible', {hit['patch']}, {hit['u']}, {hit['v']}, 'picked')"
    )
    await _synced(conference, seq)
    # Pins are placed on the rendered triangles at every n, and converge to the exact point.
    errors = []
    for n in (1, 2, 4, 8, 16):
        await page.evaluate(f"window.latticeApp.setTessellation({n})")
        at = await page.evaluate(
            f"window.latticeApp.surfacePoint('mandible', {hit['patch']}, {hit['u']}, {hit['v']})"
        )
        errors.append(math.dist(at["exact"], at["rendered"]) / at["diagonal"])
    assert errors[-1] < 1e-3 and errors[-1] < errors[0]
    assert (await page.evaluate("window.latticeApp.state().annotations")).pop()["text"] == "picked"


async def test_gizmo_drag_streams_then_commits_one_op(conference):
    p, v = conference.presenter, conference.viewer
    seq0 = await p.evaluate("window.latticeApp.state().seq")
    moved = "[1,0,0,12, 0,1,0,0, 0,0,1,-4, 0,0,0,1]"
    await p.evaluate(f"window.latticeApp.drag('mandible', {moved})")
    # The viewer shows the drag from the ephemeral lane; nothing durable happened yet.
    drags = await until(v, "Object.values(window.latticeApp.state().drags)[0]", 1.0)
    assert drags[3] == 12 and drags[11] == -4
    assert await p.evaluate("window.latticeApp.state().seq") == seq0
    await p.evaluate(f"window.latticeApp.drag('mandible', {moved}, true)")
    await until(v, "window.latticeApp.state().nodes.mandible.transform[3] === 12", 1.0)
    await until(v, "Object.keys(window.latticeApp.state().drags).length === 0", 1.0)
    state = await v.evaluate("window.latticeApp.state()")
    assert state["seq"] == seq0 + 1  # exactly one op for the whole drag


async def test_pointers_follow_mode_and_click_to_pin(conference):
    p, v = conference.presenter, conference.viewer
    box = await p.evaluate(
        "(() => { const r = document.getElementById('view').getBoundingClientRect();"
        " return [r.left, r.top, r.width, r.height]; })()"
    )
    spot = None
    for fx, fy in ((0.5, 0.62), (0.3, 0.55), (0.7, 0.55), (0.22, 0.4)):
        x, y = box[0] + fx * box[2], box[1] + fy * box[3]
        if await p.evaluate(f"window.latticeApp.pick({x}, {y})"):
            spot = (x, y)
            break
    assert spot is not None
    # Others' pointers: the presenter's mouse over the model shows on the viewer's page.
    await p.mouse.move(*spot)
    await p.mouse.move(spot[0] + 1, spot[1])
    me = await p.evaluate("window.latticeApp.state().participant")
    anchor = await until(v, f"window.latticeApp.state().pointers[{json.dumps(me)}]", 1.0)
    assert anchor[0] == "mandible"
    # Click to pin: the Pin tool with a text, one click on the model.
    await p.check("input[name=tool][value=annotate]")
    await p.fill("#note", "clicked pin")
    count = len(await v.evaluate("window.latticeApp.state().annotations"))
    await p.mouse.click(*spot)
    await until(v, f"window.latticeApp.state().annotations.length === {count + 1}", 1.0)
    assert (await v.evaluate("window.latticeApp.state().annotations")).pop()[
        "text"
    ] == "clicked pin"
    await p.check("input[name=tool][value=orbit]")
    # Follow the presenter's camera.
    await v.check("#follow")
    await p.evaluate("window.latticeApp.lookAt([300, -40, 90], [0, 10, 20])")
    camera = await until(
        v, "(c => Math.abs(c.eye[0] - 300) < 1e-6 && c)(window.latticeApp.state().camera)", 1.0
    )
    assert camera["target"] == pytest.approx([0, 10, 20])
    await v.uncheck("#follow")
    await p.evaluate("window.latticeApp.lookAt([-300, -40, 90], [0, 10, 20])")
    await asyncio.sleep(0.3)
    assert (await v.evaluate("window.latticeApp.state().camera"))["eye"][0] == pytest.approx(300)


async def test_both_pages_reconnect_and_resume_after_a_server_restart(conference):
    conf = conference
    port = conf.running.port
    epoch = await conf.presenter.evaluate("window.latticeApp.state().epoch")
    await conf.running.stop()
    for page in (conf.presenter, conf.viewer):
        await until(page, "window.latticeApp.state().status !== 'live'", 5)
    conf.running = await start_server(ServerConfig(conf.data), port=port)
    for page in (conf.presenter, conf.viewer):
        await until(page, "window.latticeApp.state().status === 'live'", 15)
        await until(page, f"window.latticeApp.state().epoch > {epoch}", 5)
    seq = await conf.presenter.evaluate("window.latticeApp.setOpacity('mandible', 0.5)")
    await _synced(conf, seq)
    assert (await conf.viewer.evaluate("window.latticeApp.state()"))["nodes"]["mandible"][
        "opacity"
    ] == 0.5
    first, second = await _hashes(conf)
    server_seq, server = await conf.server_hash()
    assert first == second == server
    assert math.isfinite(server_seq)
