"""Marking the right tissue (issue 24): clicks land only on what is visible, pins and incision
lines are drawn in screen pixels with their text and their author's colour, and marks are
selected, edited, deleted and flown to from the list. Two pages (presenter, viewer) on a live
server whose session has a faded skin sphere around the mandible (tests/ux_support.py)."""

from __future__ import annotations

import contextlib
import json
import math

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
)

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

PIN_RGB = (255, 204, 0)
APP = "window.latticeApp"


async def run(page, *calls: str) -> int:
    """Run latticeApp calls one after the other; returns the last one's result (a seq)."""
    body = "".join(f"r = await {APP}.{call}; " for call in calls)
    return await page.evaluate(f"(async () => {{ let r; {body}return r; }})()")


conf, fresh = conference_fixtures("marking")


async def test_clicks_pass_through_the_faded_skin_to_the_bone(fresh, tmp_path):
    p, v = fresh.presenter, fresh.viewer
    x, y, hit = await find_pick(p, "mandible")
    assert hit["distance"] < 0.01  # on the bone's surface, not in front of it
    # The skin is in front of that pixel: made opaque enough, it takes the click.
    seq = await p.evaluate("window.latticeApp.setOpacity('skin', 0.5)")
    await synced([p], seq)
    assert (await p.evaluate(f"window.latticeApp.pickAt({x}, {y})"))["node"] == "skin"
    await p.evaluate("window.latticeApp.setClickThrough(0.6)")  # this page's own threshold
    assert (await p.evaluate(f"window.latticeApp.pickAt({x}, {y})"))["node"] == "mandible"
    await p.evaluate("window.latticeApp.setClickThrough(0.35)")
    # Opaque but locked by the presenter: clicks pass, on every page.
    seq = await run(p, "setOpacity('skin', 1)", "setLock('skin', true)")
    await synced([p, v], seq)
    for page in (p, v):
        assert (await page.evaluate(f"window.latticeApp.pickAt({x}, {y})"))["node"] == "mandible"
    assert await v.evaluate("window.latticeApp.state().locked") == ["skin"]
    # Opacity 0 is never hit, whatever the threshold; nor is a hidden model.
    await p.evaluate("window.latticeApp.setClickThrough(0)")
    seq = await run(p, "setLock('skin', false)", "setOpacity('skin', 0)")
    await synced([p], seq)
    assert (await p.evaluate(f"window.latticeApp.pickAt({x}, {y})"))["node"] == "mandible"
    seq = await run(p, "setOpacity('skin', 1)", "setVisible('skin', false)")
    await synced([p], seq)
    assert (await p.evaluate(f"window.latticeApp.pickAt({x}, {y})"))["node"] == "mandible"
    await p.evaluate("window.latticeApp.setClickThrough(0.35)")
    seq = await run(p, "setVisible('skin', true)", "setOpacity('skin', 0.2)")
    await synced([p, v], seq)

    # A real click with the Pin tool, through the faded skin: the pin is on the bone, for both.
    await p.check("input[name=tool][value=annotate]")
    await p.fill("#note", "condyle")
    await p.mouse.click(x, y)
    pin = await until(v, "window.latticeApp.state().annotations.find((a) => a.text === 'condyle')")
    assert pin["anchor"][0] == "mandible"
    await p.check("input[name=tool][value=orbit]")
    # The pointer others see lands on the bone too.
    await p.mouse.move(x + 1, y)
    await p.mouse.move(x, y)
    me = await p.evaluate("window.latticeApp.state().participant")
    anchor = await until(v, f"window.latticeApp.state().pointers[{json.dumps(me)}]")
    assert anchor[0] == "mandible"

    # Pixels: the pin's disc is drawn where the click was, over the faded skin.
    await p.mouse.move(1, 1)
    await settle(p)
    pixels = await screenshot(p, tmp_path / "pin_through_skin.png")
    around = pixels[int(y) - 8 : int(y) + 9, int(x) - 8 : int(x) + 9]
    assert near_colour(around, PIN_RGB, 60).sum() >= 20, "no pin disc at the click"


async def test_pins_have_labels_and_a_size_in_screen_pixels(fresh, tmp_path):
    p = fresh.presenter
    _, _, hit = await find_pick(p, "mandible")
    seq = await run(
        p, f"annotate('mandible', {hit['patch']}, {hit['u']}, {hit['v']}, 'Mental foramen')"
    )
    await synced([p], seq)
    anchor = ["mandible", hit["patch"], hit["u"], hit["v"]]
    diameters = []
    camera = await p.evaluate("window.latticeApp.state().camera")
    eye, target = np.array(camera["eye"]), np.array(camera["target"])
    point = np.array(hit["point"])
    for k, zoom in enumerate((1.0, 0.45)):
        # Closer to the pin: the model grows on screen, the pin does not.
        closer = json.dumps(list(point + zoom * (eye - point)))
        await run(p, f"lookAt({closer}, {json.dumps(list(point))})")
        await settle(p)
        sx, sy = await p.evaluate(f"window.latticeApp.screenPoint({json.dumps(anchor)})")
        pixels = await screenshot(p, tmp_path / f"pin_zoom_{k}.png")
        box = pixels[int(sy) - 20 : int(sy) + 21, int(sx) - 20 : int(sx) + 21]
        mask = near_colour(box, PIN_RGB, 60)
        assert mask.sum() > 0, f"pin not drawn at zoom {zoom}"
        diameters.append(2 * math.sqrt(mask.sum() / math.pi))
        # Its label is beside it, light text on a dark box.
        label = next(
            item for item in await p.evaluate("window.latticeApp.labels()")
            if item["text"] == "Mental foramen"
        )  # fmt: skip
        assert not label["hidden"]
        lx, ly = int(label["x"]) + 14, int(label["y"])
        text = pixels[ly - 12 : ly + 6, lx : lx + 90]
        assert (text.sum(axis=2) > 600).sum() > 40, "label text not readable"
        # (dark over the view's background and over a faded model: its box is 82 % opaque)
        assert (text.sum(axis=2) < 200).sum() > 200, "label has no dark box"
    # The disc's inner part is about the pin's 14 px (less its dark rim), at both zooms.
    assert abs(diameters[0] - diameters[1]) <= 2.5, diameters
    assert 7 <= diameters[0] <= 14, diameters
    await p.evaluate(
        f"window.latticeApp.lookAt({json.dumps(list(eye))}, {json.dumps(list(target))})"
    )


async def mandible_columns(page) -> list[list]:
    """Incision points [patch, u, v] on the mandible, one per view column (every 2 % of the
    width, left to right) where a height from the middle down picks it, wherever the first
    view framed it."""
    points = []
    for fx in range(10, 91, 2):
        with contextlib.suppress(AssertionError):
            grid = [(fx / 100, fy / 100) for fy in range(50, 80, 2)]
            _, _, hit = await find_pick(page, "mandible", grid)
            points.append([hit["patch"], hit["u"], hit["v"]])
    assert len(points) >= 10, points
    return points


async def test_incision_lines_have_a_pixel_width_and_their_authors_colour(fresh, tmp_path):
    conf = fresh
    p, v = conf.presenter, conf.viewer
    editor = await conf.open(conf.link("editor", name="Dr. Editor"))
    try:
        await until(editor, "window.latticeApp.state().editable")
        # Each line runs across the front of the bone as the pages see it (all of it in view).
        # The presenter's across the middle, the editor's on the left of the bone.
        columns = await mandible_columns(v)
        middle = len(columns) // 2
        lines = {"presenter": [columns[middle + k] for k in (-3, 0, 3)],
                 "editor": [columns[k] for k in (0, 2, 4)]}  # fmt: skip
        seq = 0
        for page, key in ((p, "presenter"), (editor, "editor")):
            seq = max(
                seq, await page.evaluate(f"window.latticeApp.addIncision('mandible', {lines[key]})")
            )
        await synced([p, v, editor], seq)
        state = await v.evaluate("window.latticeApp.state()")
        by = {i["by"] for i in state["incisions"]}
        assert len(by) == 2
        await v.evaluate("window.latticeApp.setFollow(false)")
        await settle(v)
        pixels = await screenshot(v, tmp_path / "incisions.png")
        colours = await v.evaluate(
            "[...document.querySelectorAll('#people .swatch')].map((s) =>"
            " [s.parentElement.dataset.participant, getComputedStyle(s).backgroundColor])"
        )
        rgb = {pid: tuple(int(c) for c in col[4:-1].split(",")) for pid, col in colours}
        authors = {i["points"][0][0]: i["by"] for i in state["incisions"]}
        for start, author in authors.items():
            line = lines["presenter"] if start == lines["presenter"][0][0] else lines["editor"]
            points = [await run(v, f"screenPoint(['mandible', {a}, {b}, {c}])") for a, b, c in line]
            near = near_colour(pixels, rgb[author], 75)  # seen through the faded skin
            xs = [int(px) for px, _ in points]
            ys = [int(py) for _, py in points]
            box = near[min(ys) - 10 : max(ys) + 11, min(xs) - 10 : max(xs) + 11]
            assert box.sum() > 20, f"no line in its author's colour near {points}"
        # Width in pixels: the line's pixel count over its length on screen is about 3, seen
        # from afar and from twice as close (the model's node frame is the world here).
        camera = await v.evaluate("window.latticeApp.state().camera")
        author = authors[lines["presenter"][0][0]]
        centre = np.mean(
            [(await run(v, f"surfacePoint('mandible', {a}, {b}, {c})"))["exact"]
             for a, b, c in lines["presenter"]], axis=0)  # fmt: skip
        away = np.array(camera["eye"]) - np.array(camera["target"])
        widths = []
        for k, zoom in enumerate((1.0, 0.5)):
            eye = centre + zoom * away
            await run(v, f"lookAt({json.dumps(list(eye))}, {json.dumps(list(centre))})")
            await settle(v)
            pixels = await screenshot(v, tmp_path / f"incision_zoom_{k}.png")
            pts = [np.array(await run(v, f"screenPoint(['mandible', {a}, {b}, {c}])"))
                   for a, b, c in lines["presenter"]]  # fmt: skip
            length = sum(np.linalg.norm(pts[i + 1] - pts[i]) for i in range(len(pts) - 1))
            lo = np.min(pts, axis=0).astype(int) - 12
            hi = np.max(pts, axis=0).astype(int) + 12
            count = near_colour(pixels[lo[1] : hi[1], lo[0] : hi[0]], rgb[author], 75).sum()
            widths.append(count / length)
        assert all(2.0 <= w <= 6.0 for w in widths), widths
        await v.evaluate("window.latticeApp.resetView()")
        await v.evaluate("window.latticeApp.setFollow(true)")
    finally:
        await editor.close()
        conf.pages.remove(editor)


async def test_marks_are_selected_edited_deleted_and_flown_to_from_the_list(fresh):
    p, v = fresh.presenter, fresh.viewer
    seq = await p.evaluate("window.latticeApp.annotate('mandible', 120, 0.5, 0.5, 'Gonion')")
    seq = await p.evaluate(
        "window.latticeApp.addIncision('mandible', [[10, .5, .5], [12, .5, .5]])"
    )
    await synced([p, v], seq)
    ann = (await p.evaluate("window.latticeApp.state().annotations"))[0]
    # The list item flies the camera to the mark and selects it.
    await p.click(f"#annotations button.mark[data-mark={json.dumps(ann['id'])}]")
    await until(p, f"window.latticeApp.state().selection === {json.dumps(ann['id'])}")
    # The flight takes 350 ms of page time; under software rendering its last frame may come
    # later, so wait for the target to arrive within 1 % of the model's size.
    exact = await p.evaluate("window.latticeApp.surfacePoint('mandible', 120, 0.5, 0.5)")
    arrived = (
        "(() => { const t = window.latticeApp.state().camera.target;"
        f" const e = {json.dumps(exact['exact'])};"
        " return Math.hypot(t[0] - e[0], t[1] - e[1], t[2] - e[2]); })()"
        f" < {0.01 * exact['diagonal']}"
    )
    await until(p, arrived, 10)
    # Viewers may not change what the presenter made: no Edit or Delete for them.
    assert await v.evaluate("document.querySelectorAll('#annotations button').length") == 2
    # Edit the pin's text from the list.
    await p.click(f"#annotations li:has(button[data-mark={json.dumps(ann['id'])}]) >> text=Edit")
    field = p.locator("#annotations input[aria-label='New text']")
    await field.fill("Gonion (left)")
    await field.press("Enter")
    await until(v, "window.latticeApp.state().annotations[0].text === 'Gonion (left)'")
    # Close the incision's loop, then delete both marks.
    inc = (await p.evaluate("window.latticeApp.state().incisions"))[0]
    await p.click(f"#annotations li:has(button[data-mark={json.dumps(inc['id'])}]) >> text=Edit")
    await p.click("#annotations >> text=Close the loop")
    await until(v, "window.latticeApp.state().incisions[0].closed === true")
    for mark in (ann["id"], inc["id"]):
        await p.click(f"#annotations li:has(button[data-mark={json.dumps(mark)}]) >> text=Delete")
    await until(v, "(s => !s.annotations.length && !s.incisions.length)(window.latticeApp.state())")
    # A pin's label in the view selects it.
    seq = await p.evaluate("window.latticeApp.annotate('mandible', 60, 0.5, 0.5, 'Click me')")
    await synced([p], seq)
    await settle(p)
    label = p.locator("#labels .label", has_text="Click me")
    if await label.is_hidden():  # on the far side from here: look from where it faces
        await p.evaluate("window.latticeApp.view('posterior')")
        await settle(p)
    await label.click()
    pin = (await p.evaluate("window.latticeApp.state().annotations"))[0]
    await until(p, f"window.latticeApp.state().selection === {json.dumps(pin['id'])}")
    await p.evaluate("window.latticeApp.resetView()")
