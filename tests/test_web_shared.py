"""Shared state that is shared (issue 24): the playback rate is the committed one on every page
and after a reload, following the presenter is on by default for viewers (and absent for the
presenter), a late joiner or a reload gets the presenter's camera at once, moving a model does
not switch anyone's follow on, and the presenter's pointer leaves the others' views with the
mouse. Two pages (and a late third) on a live server (tests/ux_support.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.ux_support import (
    conference_fixtures,
    find_pick,
    near_colour,
    screenshot,
    settle,
    synced,
    until,
    view_box,
)

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

APP = "window.latticeApp"


conf, fresh = conference_fixtures("shared")


async def test_every_page_shows_the_committed_playback_rate(fresh):
    conf = fresh
    p, v = conf.presenter, conf.viewer
    await p.select_option("#rate", "0.5")
    await until(v, f"{APP}.state().playback.rate === 0.5")
    assert await v.evaluate("document.getElementById('rate').value") == "0.5"
    assert await p.evaluate(f"{APP}.state().playback.rate") == 0.5
    seq = await p.evaluate(f"{APP}.play({{loop: true}})")
    await synced([v], seq)
    assert (await v.evaluate("document.getElementById('time').textContent")).endswith("at 0.5x")
    # Positions advance at half speed on both pages.
    t0 = await v.evaluate(f"[{APP}.state().playback.position, {APP}.serverTime()]")
    await v.wait_for_timeout(1000)
    t1 = await v.evaluate(f"[{APP}.state().playback.position, {APP}.serverTime()]")
    ratio = ((t1[0] - t0[0]) % 2.2) / (t1[1] - t0[1])
    assert ratio == pytest.approx(0.5, abs=0.05)
    # A reload shows the committed rate, not the menu's default.
    await p.reload(wait_until="domcontentloaded")
    await until(p, f"{APP} && {APP}.state().synced && {APP}.state().shown.length === 2", 60)
    await until(p, "document.getElementById('rate').value === '0.5'")
    # A rate the menu does not offer (set by a script) is shown as an entry of its own.
    seq = await p.evaluate(f"{APP}.setRate(1.5)")
    await synced([v], seq)
    await until(v, "document.getElementById('rate').value === '1.5'")
    assert "1.5x" in await v.evaluate("document.getElementById('rate').textContent")
    # The viewer's menu is disabled (its role may not change it), but shows the value.
    assert await v.evaluate("document.getElementById('rate').disabled")
    seq = await p.evaluate(f"{APP}.setRate(1).then(() => {APP}.pause())")
    await synced([v], seq)


async def test_viewers_follow_the_presenter_and_late_joiners_get_its_camera_at_once(fresh):
    conf = fresh
    p, v = conf.presenter, conf.viewer
    # On by default for viewers; off and absent for the presenter.
    assert await v.evaluate(f"{APP}.state().follow") is True
    assert await v.evaluate("document.getElementById('follow').checked")
    assert await v.is_visible("#follow")
    assert await p.evaluate(f"{APP}.state().follow") is False
    assert not await p.is_visible("#follow")
    me = await p.evaluate(f"{APP}.state().participant")
    assert await v.evaluate(f"{APP}.state().leader") == me
    eye, target = [220.0, -160.0, 180.0], [40.0, -25.0, 95.0]
    await p.evaluate(f"{APP}.lookAt({eye}, {target})")
    camera = await until(v, f"(c => Math.abs(c.eye[0] - 220) < 1e-6 && c)({APP}.state().camera)")
    assert camera["target"] == pytest.approx(target)
    # The people list says who follows.
    watcher = json.dumps(await v.evaluate(f"{APP}.state().participant"))
    await until(p, f"{APP}.state().following[{watcher}] === true")
    # A late joiner shows the presenter's view at once: no presenter move since.
    late = await conf.open(conf.link("viewer", name="Dr. Late"), wait=None)
    try:
        await until(late, f"{APP} && {APP}.state().synced", 60)
        camera = await until(
            late, f"(c => Math.abs(c.eye[0] - 220) < 1e-6 && c)({APP}.state().camera)", 10
        )
        assert camera["eye"] == pytest.approx(eye) and camera["target"] == pytest.approx(target)
        # And so does a reload.
        await late.reload(wait_until="domcontentloaded")
        await until(late, f"{APP} && {APP}.state().synced", 60)
        camera = await until(
            late, f"(c => Math.abs(c.eye[0] - 220) < 1e-6 && c)({APP}.state().camera)", 10
        )
        assert camera["target"] == pytest.approx(target)
    finally:
        await late.close()
        conf.pages.remove(late)
    # Turning the view by hand (an orbit drag) stops following, visibly.
    box = await view_box(v)
    await v.mouse.move(box[0] + 0.5 * box[2], box[1] + 0.5 * box[3])
    await v.mouse.down()
    await v.mouse.move(box[0] + 0.6 * box[2], box[1] + 0.5 * box[3], steps=4)
    await v.mouse.up()
    await until(v, f"{APP}.state().follow === false")
    assert not await v.evaluate("document.getElementById('follow').checked")
    turned = (await v.evaluate(f"{APP}.state().camera"))["eye"]
    # Moving a model does not switch the viewer's follow on.
    await p.click("#gizmo-move")
    moved = [1, 0, 0, 5, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    seq = await p.evaluate(f"{APP}.state().seq")
    await p.evaluate(f"{APP}.drag('mandible', {moved})")
    await p.evaluate(f"{APP}.drag('mandible', {moved}, true)")
    await until(v, f"{APP}.state().seq > {seq}")
    await p.evaluate(f"{APP}.lookAt([-200, -200, 150], {target})")
    await v.wait_for_timeout(500)
    assert await v.evaluate(f"{APP}.state().follow") is False
    assert (await v.evaluate(f"{APP}.state().camera"))["eye"] == pytest.approx(turned)
    await p.click("#gizmo-off")
    await v.check("#follow")
    await until(v, f"(c => Math.abs(c.eye[0] + 200) < 1e-6)({APP}.state().camera)")


async def test_the_pointer_leaves_the_others_views_with_the_mouse(fresh, tmp_path):
    conf = fresh
    p, v = conf.presenter, conf.viewer
    await p.evaluate(f"{APP}.resetView()")
    await until(v, f"(c => c)({APP}.state().camera)")
    x, y, _ = await find_pick(p, "mandible")
    me = await p.evaluate(f"{APP}.state().participant")
    await p.mouse.move(x - 3, y)
    await p.mouse.move(x, y)
    anchor = await until(v, f"{APP}.state().pointers[{json.dumps(me)}]")
    assert anchor[0] == "mandible"
    # Drawn in the presenter's colour with the presenter's name.
    swatch = f"#people [data-participant={json.dumps(me)}] .swatch"
    colour = await v.evaluate(
        f"getComputedStyle(document.querySelector({json.dumps(swatch)})).backgroundColor"
    )
    rgb = tuple(int(c) for c in colour[4:-1].split(","))
    await settle(v)
    sx, sy = await v.evaluate(f"{APP}.screenPoint({json.dumps(anchor)})")
    before = await screenshot(v, tmp_path / "pointer_on.png")
    box = (slice(int(sy) - 8, int(sy) + 9), slice(int(sx) - 8, int(sx) + 9))
    assert near_colour(before[box], rgb, 60).sum() >= 10, "no pointer disc"
    names = [item["text"] for item in await v.evaluate(f"{APP}.labels()") if not item["hidden"]]
    assert "Dr. Presenter" in names
    # The mouse leaves the view (to the side panel): the pointer goes from the viewer's page.
    side = await p.evaluate(
        "(r => [r.left + 20, r.top + 20])(document.querySelector('aside').getBoundingClientRect())"
    )
    await p.mouse.move(*side)
    await until(v, f"!({json.dumps(me)} in {APP}.state().pointers)")
    await settle(v)
    after = await screenshot(v, tmp_path / "pointer_off.png")
    assert near_colour(after[box], rgb, 60).sum() == 0, "the pointer is still drawn"
    names = [item["text"] for item in await v.evaluate(f"{APP}.labels()") if not item["hidden"]]
    assert "Dr. Presenter" not in names
    assert np.abs(after - before).sum() > 0
