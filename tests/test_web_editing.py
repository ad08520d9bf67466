"""Undo, reset and a sensible pivot (issue 24): the gizmo turns a model about its centre (or a
picked point), undo and redo send ops that restore previous values (synced, logged and hashed
like any edit), "reset model" and "reset view", and the standard anatomical views. Two pages on
a live server (tests/ux_support.py)."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from lattice_core.demo import demo_model
from session.scene import scene_hash
from tests.ux_support import (
    IDENTITY,
    OFFSET,
    conference_fixtures,
    find_pick,
    screenshot,
    settle,
    synced,
    until,
)

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

APP = "window.latticeApp"


conf, fresh = conference_fixtures("editing")


def apply_rows(rows: list[float], point) -> np.ndarray:
    m = np.array(rows).reshape(4, 4)
    return m[:3, :3] @ np.asarray(point) + m[:3, 3]


async def server_hash(conf) -> tuple[int, str]:
    room = await conf.running.server.room(conf.session)
    await room.wait_committed(room.head)
    return room.committed, scene_hash(room.committed_scene)


async def test_the_gizmo_turns_a_model_about_its_centre_or_a_picked_point(fresh):
    p, v = fresh.presenter, fresh.viewer
    await p.click("#gizmo-rotate")
    gizmo = await until(p, f"{APP}.state().gizmo")
    centre = np.array(gizmo["position"])
    # The gizmo sits at the model's centre (its bounding box's), not at the world origin.
    exact = await p.evaluate(f"{APP}.surfacePoint('mandible', 0, 0.5, 0.5)")
    mesh = demo_model()
    middle = OFFSET + (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    assert np.linalg.norm(centre - middle) < 0.02 * exact["diagonal"]
    assert np.linalg.norm(centre) > 0.4 * exact["diagonal"]
    seq0 = await p.evaluate(f"{APP}.state().seq")
    await p.evaluate(f"{APP}.turn('mandible', [0, 0, 1], 10)")
    await p.evaluate(f"{APP}.turn('mandible', [0, 0, 1], 10, true)")
    await until(v, f"{APP}.state().seq > {seq0}")
    transform = (await v.evaluate(f"{APP}.state()"))["nodes"]["mandible"]["transform"]
    assert transform != IDENTITY
    # A turn of 20 degrees about z through the centre: the centre stays where it was.
    assert np.linalg.norm(apply_rows(transform, centre) - centre) < 1e-6 * exact["diagonal"]
    m = np.array(transform).reshape(4, 4)
    assert np.degrees(np.arctan2(m[1, 0], m[0, 0])) == pytest.approx(20, abs=1e-6)
    assert await v.evaluate(f"{APP}.state().seq") == seq0 + 1  # one op for the whole turn
    # About a picked point instead: that point stays.
    _, _, hit = await find_pick(p, "mandible")
    await p.evaluate(f"{APP}.setPivot('mandible', {json.dumps(hit['point'])})")
    before = np.array((await p.evaluate(f"{APP}.state()"))["nodes"]["mandible"]["transform"])
    local = np.linalg.solve(before.reshape(4, 4), [*hit["point"], 1])[:3]
    seq = await p.evaluate(f"{APP}.state().seq")
    await p.evaluate(f"{APP}.turn('mandible', [1, 0, 0], 15, true)")
    await until(v, f"{APP}.state().seq > {seq}")
    after = (await v.evaluate(f"{APP}.state()"))["nodes"]["mandible"]["transform"]
    assert np.linalg.norm(apply_rows(after, local) - hit["point"]) < 1e-5 * exact["diagonal"]
    await p.click("#gizmo-off")


async def test_undo_and_redo_are_ops_that_everyone_gets(fresh):
    conf = fresh
    p, v = conf.presenter, conf.viewer
    for value in (0.5, 0.3):
        seq = await p.evaluate(f"{APP}.setOpacity('mandible', {value})")
    await synced([v], seq)
    seq = await p.evaluate(f"{APP}.undo()")
    await synced([v], seq)
    assert (await v.evaluate(f"{APP}.state()"))["nodes"]["mandible"]["opacity"] == 0.5
    # Ctrl+Z on the page (focus on the view, not in a text field) undoes the one before.
    await p.focus("#view")
    await p.keyboard.press("Control+z")
    await until(v, f"{APP}.state().nodes.mandible.opacity === 1")
    await p.keyboard.press("Control+Shift+z")
    await until(v, f"{APP}.state().nodes.mandible.opacity === 0.5")
    # The buttons: Redo redoes the 0.3, Undo takes it back again.
    await p.click("#redo")
    await until(v, f"{APP}.state().nodes.mandible.opacity === 0.3")
    await p.click("#undo")
    await until(v, f"{APP}.state().nodes.mandible.opacity === 0.5")
    # A pin: undo removes it everywhere, redo puts the same one back.
    seq = await p.evaluate(f"{APP}.annotate('mandible', 5, 0.5, 0.5, 'Menton')")
    await synced([v], seq)
    pin = (await v.evaluate(f"{APP}.state().annotations"))[0]
    seq = await p.evaluate(f"{APP}.undo()")
    await synced([v], seq)
    assert await v.evaluate(f"{APP}.state().annotations") == []
    seq = await p.evaluate(f"{APP}.redo()")
    await synced([v], seq)
    again = (await v.evaluate(f"{APP}.state().annotations"))[0]
    assert (again["id"], again["anchor"], again["text"]) == (pin["id"], pin["anchor"], "Menton")
    # Removing an incision, then undoing that, brings it back as it was.
    seq = await p.evaluate(f"{APP}.addIncision('mandible', [[1, .2, .2], [2, .8, .8]], true)")
    await synced([v], seq)
    cut = (await v.evaluate(f"{APP}.state().incisions"))[0]
    seq = await p.evaluate(f"{APP}.removeIncision({json.dumps(cut['id'])})")
    seq = await p.evaluate(f"{APP}.undo()")
    await synced([v], seq)
    back = (await v.evaluate(f"{APP}.state().incisions"))[0]
    assert (back["id"], back["points"], back["closed"]) == (cut["id"], cut["points"], True)
    # The viewer has nothing to undo (its role edits nothing) and its buttons say so.
    assert await v.evaluate("document.getElementById('undo').disabled")
    assert await v.evaluate(f"{APP}.undo()") is None
    # Undo and redo went through the log like any edit: the pages and the server agree.
    seq, server = await server_hash(conf)
    await synced([p, v], seq)
    for page in (p, v):
        assert await page.evaluate(f"{APP}.sceneHash()") == server
    room = await conf.running.server.room(conf.session)
    log = [msgpack.unpackb(r.data) for r in await room.store.read(conf.session, 0)]
    of_pin = [r["type"] for r in log if r.get("annotation") == pin["id"]]
    assert of_pin == ["annotation.add", "annotation.remove", "annotation.add"]


async def test_reset_model_and_reset_view(fresh):
    p, v = fresh.presenter, fresh.viewer
    moved = [1, 0, 0, 12, 0, 1, 0, -3, 0, 0, 1, 4, 0, 0, 0, 1]
    seq = await p.evaluate(f"{APP}.setTransform('mandible', {moved})")
    await synced([v], seq)
    await p.evaluate("window.latticeApp.selectMark(null)")
    await p.click("#reset-model")
    await until(v, f"{APP}.state().nodes.mandible.transform[3] === 0")
    assert (await v.evaluate(f"{APP}.state()"))["nodes"]["mandible"]["transform"] == IDENTITY
    seq = await p.evaluate(f"{APP}.undo()")  # the reset is undone like any edit
    await synced([v], seq)
    assert (await v.evaluate(f"{APP}.state()"))["nodes"]["mandible"]["transform"] == moved
    # Reset view: from wherever the camera went back to the framing of everything.
    framed = await p.evaluate(f"{APP}.resetView() || {APP}.state().camera")
    await p.evaluate(f"{APP}.lookAt([900, 900, 900], [50, 50, 50])")
    await p.click("#reset-view")
    camera = await p.evaluate(f"{APP}.state().camera")
    assert camera["eye"] == pytest.approx(framed["eye"], abs=1e-6)
    assert camera["target"] == pytest.approx(framed["target"], abs=1e-6)


async def test_standard_views(fresh, tmp_path):
    p = fresh.presenter
    directions = {
        "anterior": (0, -1, 0),
        "posterior": (0, 1, 0),
        "left": (1, 0, 0),
        "right": (-1, 0, 0),
        "superior": (0, 0, 1),
        "inferior": (0, 0, -1),
    }
    shots = {}
    for name, direction in directions.items():
        await p.click(f"[data-view={name}]")
        camera = await p.evaluate(f"{APP}.state().camera")
        away = np.array(camera["eye"]) - np.array(camera["target"])
        assert away / np.linalg.norm(away) == pytest.approx(direction, abs=2e-3), name
        await settle(p)
        shots[name] = await screenshot(p, tmp_path / f"view_{name}.png")
    # Each view shows the model differently (its silhouette is not the same picture).
    names = list(shots)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            differ = (np.abs(shots[a] - shots[b]).sum(axis=2) > 60).mean()
            assert differ > 0.01, (a, b)
    await p.evaluate(f"{APP}.resetView()")
