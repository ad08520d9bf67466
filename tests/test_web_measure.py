"""Measurement (issue 24): distances and angles between picked surface points, synced as
annotations of a measurement kind, evaluated on the exact surface (so they do not change with
the level of detail), shown as labelled overlays in the model's units, and a scale bar. Two
pages on a live server (tests/ux_support.py)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math

import numpy as np
import pytest

from lattice_core import codec
from lattice_core.demo import demo_model
from lattice_core.surface import round_mesh
from tests.ux_support import (
    OFFSET,
    conference_fixtures,
    find_pick,
    near_colour,
    screenshot,
    settle,
    synced,
    until,
)

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

APP = "window.latticeApp"
MEASURE_RGB = (0, 229, 255)


conf, fresh = conference_fixtures("measure")


async def exact_points(conf, node: str, anchors) -> np.ndarray:
    """The anchors evaluated by the Python core on the model the server stores (its frame is
    the world: the node is unmoved)."""
    room = await conf.running.server.room(conf.session)
    model = room.scene.nodes[node].model
    surface = round_mesh(codec.decode(conf.running.server.models.read(model)))
    patch, u, v = (np.array([a[i] for a in anchors]) for i in (1, 2, 3))
    return surface.evaluate(patch.astype(int), u, v)[0]


async def drawn_middle(page, anchors) -> list[float]:
    """Client pixels of the middle of a segment between two anchors as drawn (on the current
    tessellation; the node frame is the world here)."""
    ends = [await page.evaluate(f"{APP}.surfacePoint(...{json.dumps(a)})") for a in anchors]
    middle = np.mean([e["rendered"] for e in ends], axis=0)
    return await page.evaluate(f"{APP}.screenOf({json.dumps(list(middle))})")


async def test_distance_and_angle_from_clicks_match_the_core_and_sync(fresh, tmp_path):
    conf = fresh
    p, v = conf.presenter, conf.viewer
    # Three points across the mandible, wherever the first view framed it: the leftmost,
    # middle and rightmost columns of the view where a click lands on it.
    found = []
    for fx in range(20, 81, 4):
        with contextlib.suppress(AssertionError):
            grid = [(fx / 100, fy / 100) for fy in range(45, 80, 2)]
            x, y, hit = await find_pick(p, "mandible", grid)
            found.append((x, y, ["mandible", hit["patch"], hit["u"], hit["v"]]))
    assert len(found) >= 3, found
    spots = [found[0], found[len(found) // 2], found[-1]]
    # Two clicks with the Distance tool, three with the Angle tool.
    await p.check("input[name=tool][value=distance]")
    for x, y, _ in spots[:2]:
        await p.mouse.click(x, y)
    await p.check("input[name=tool][value=angle]")
    for x, y, _ in spots:
        await p.mouse.click(x, y)
    await p.check("input[name=tool][value=orbit]")
    state = await until(v, f"(s => s.measurements.length === 2 && s)({APP}.state())")
    by_kind = {m["kind"]: m for m in state["measurements"]}
    a, b, c = await exact_points(conf, "mandible", [s[2] for s in spots])
    assert by_kind["distance"]["value"] == pytest.approx(np.linalg.norm(a - b), rel=1e-6)
    assert by_kind["distance"]["units"] == "mm"
    u, w = a - b, c - b
    angle = math.degrees(math.acos(u @ w / np.linalg.norm(u) / np.linalg.norm(w)))
    assert by_kind["angle"]["value"] == pytest.approx(angle, rel=1e-6)
    # They are annotations of a measurement kind, anchored on the surface like pins.
    annotations = {x["kind"]: x for x in state["annotations"]}
    assert annotations["distance"]["anchor"][0] == "mandible"
    assert len(annotations["angle"]["anchors"]) == 2
    presenter = {m["kind"]: m for m in await p.evaluate(f"{APP}.state().measurements")}
    assert presenter["distance"]["label"] == by_kind["distance"]["label"]
    assert by_kind["distance"]["label"] == f"{by_kind['distance']['value']:.1f} mm"

    # Drawn: the segment in the measurement colour between the two points, the label on it.
    await v.evaluate(f"{APP}.setFollow(false)")
    await settle(v)
    pixels = await screenshot(v, tmp_path / "distance.png")
    ends = [await v.evaluate(f"{APP}.screenPoint({json.dumps(s[2])})") for s in spots[:2]]
    middle = await drawn_middle(v, [s[2] for s in spots[:2]])
    samples = [
        np.array(ends[0]) + t * (np.array(ends[1]) - ends[0]) for t in (0.2, 0.35, 0.65, 0.8)
    ]
    drawn = sum(
        near_colour(pixels[int(y) - 3 : int(y) + 4, int(x) - 3 : int(x) + 4], MEASURE_RGB, 90).any()
        for x, y in samples
    )
    assert drawn >= 3, "the distance segment is not drawn between its points"
    label = next(
        item for item in await v.evaluate(f"{APP}.labels()")
        if item["mark"] == annotations["distance"]["id"]
    )  # fmt: skip
    assert label["text"] == by_kind["distance"]["label"] and not label["hidden"]
    assert math.dist((label["x"], label["y"]), middle) < 1.5

    # Another level of detail: the same values (the exact surface), the label still on it.
    for n in (2, 9):
        await v.evaluate(f"{APP}.setTessellation({n})")
        await settle(v)
        again = {m["kind"]: m for m in await v.evaluate(f"{APP}.state().measurements")}
        assert again["distance"]["value"] == by_kind["distance"]["value"]
        assert again["angle"]["value"] == by_kind["angle"]["value"]
        middle = await drawn_middle(v, [s[2] for s in spots[:2]])
        label = next(
            item for item in await v.evaluate(f"{APP}.labels()")
            if item["mark"] == annotations["distance"]["id"]
        )  # fmt: skip
        assert math.dist((label["x"], label["y"]), middle) < 1.5
    await v.evaluate(f"{APP}.setAutoDetail(true)")
    await v.evaluate(f"{APP}.setFollow(true)")


async def test_a_measurement_across_models_and_in_the_models_units(fresh):
    conf = fresh
    p, v = conf.presenter, conf.viewer
    # A model stored in centimetres (its .lat metadata says so): a distance on it is in cm.
    mesh = demo_model()
    lat = codec.encode(mesh.with_vertices((mesh.vertices + OFFSET) / 10), metadata={"units": "cm"})
    server = conf.running.server
    entry = await asyncio.to_thread(server.models.put_lat, lat, conf.session)
    room = await server.room(conf.session)
    seq = room.submit_system({"type": "node.add", "node": "cm-copy", "model": entry.sha256,
                              "name": "Copy in cm", "visible": False})  # fmt: skip
    await room.wait_committed(seq)
    await until(v, f"{APP}.state().shown.includes('cm-copy')")
    try:
        seq = await p.evaluate(
            f"{APP}.measure('distance', [['cm-copy', 3, 0.5, 0.5], ['cm-copy', 90, 0.5, 0.5]])"
        )
        await synced([v], seq)
        m = (await v.evaluate(f"{APP}.state().measurements"))[0]
        assert m["units"] == "cm" and m["label"].endswith(" cm")
        # From the mandible to the skin: a distance across two models, in the first's unit.
        seq = await p.evaluate(
            f"{APP}.measure('distance', [['mandible', 3, 0.5, 0.5], ['skin', 7, 0.5, 0.5]], 'gap')"
        )
        await synced([v], seq)
        across = next(x for x in await v.evaluate(f"{APP}.state().measurements") if x["text"])
        a = (await exact_points(conf, "mandible", [["mandible", 3, 0.5, 0.5]]))[0]
        b = (await exact_points(conf, "skin", [["skin", 7, 0.5, 0.5]]))[0]
        assert across["value"] == pytest.approx(np.linalg.norm(a - b), rel=1e-6)
        assert (across["label"], across["text"]) == (f"{across['value']:.1f} mm", "gap")
        drawn = await until(v, f"{APP}.labels().find((l) => l.mark === {json.dumps(across['id'])})")
        assert drawn["text"] == f"{across['label']} gap"
        # Removing a node it is anchored on removes the measurement.
        seq = room.submit_system({"type": "node.remove", "node": "cm-copy"})
        await room.wait_committed(seq)
        await until(v, f"{APP}.state().measurements.length === 1")
    finally:
        if "cm-copy" in room.scene.nodes:
            room.submit_system({"type": "node.remove", "node": "cm-copy"})


async def test_the_scale_bar_is_true_to_the_view(fresh):
    p = fresh.presenter
    bars = []
    camera = await p.evaluate(f"{APP}.state().camera")
    target, eye = np.array(camera["target"]), np.array(camera["eye"])
    for zoom in (1.0, 0.3):
        closer = target + zoom * (eye - target)
        await p.evaluate(f"{APP}.lookAt({json.dumps(list(closer))}, {json.dumps(list(target))})")
        await settle(p)
        width = await p.evaluate(
            "document.getElementById('scalebar-bar').getBoundingClientRect().width"
        )
        text = await p.evaluate("document.getElementById('scalebar-text').textContent")
        height = await p.evaluate("document.getElementById('view').clientHeight")
        length, units = text.split()
        distance = np.linalg.norm(closer - target)
        per_mm = height / (2 * distance * math.tan(math.radians(camera["fov"] / 2)))
        # The bar is `length` mm at the target's depth, between 60 and 150 pixels long.
        assert units == "mm"
        assert width == pytest.approx(float(length) * per_mm, rel=0.02, abs=1.5)
        assert 60 <= width <= 150
        bars.append(float(length))
    assert bars[1] < bars[0]  # closer in, a shorter length fills the bar
    await p.evaluate(f"{APP}.resetView()")
