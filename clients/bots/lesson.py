"""The lesson scenario: a presenter steps through a lesson while the rest of the conference
follows (docs/protocol.md section 15).

Before the load phase the presenter installs a lesson over the run's scene (its nodes, the
jaw track on ``n0`` that the segments play, and a pin): steps with their own camera, nodes
shown at different opacities, a pin shown or not, and every kind of timeline segment (played,
held, none), the mix of the cleft-lip lesson of ``lattice demo --scene lesson``. During the
load phase it goes to the next step (``lesson.go``, wrapping round) at ``lesson_hz``. Every
``lesson.go`` changes the shown nodes and the playback of every mirror; its fan-out to each
bot is ``op_fanout``, and the report's ``lesson`` counts the steps taken.
"""

from __future__ import annotations

import asyncio

from clients.bots.bot import Bot, SessionRun

PIN = "lesson-pin"


def lesson_ops(nodes: list[str], patches: int) -> list[dict]:
    """A pin on the first node and the ``lesson.set`` of a six-step lesson over ``nodes``."""

    def camera(k: int) -> dict:
        return {
            "eye": [40.0 * k - 100.0, -250.0, 30.0 + 10 * k],
            "target": [0.0, 0.0, 0.0],
            "up": [0.0, 0.0, 1.0],
            "fov": 30.0 + k,
        }

    every = [[node, 1.0] for node in nodes]
    faded = [[nodes[0], 1.0], *[[node, 0.35] for node in nodes[1:]]]
    steps = [
        {"step": "s1", "title": "Overview", "camera": camera(0), "nodes": every, "segment": [0, 0]},
        {
            "step": "s2",
            "title": "Landmark",
            "camera": camera(1),
            "nodes": every,
            "annotations": [PIN],
            "segment": [0, 0],
        },
        {"step": "s3", "title": "Faded", "camera": camera(2), "nodes": faded},
        {
            "step": "s4",
            "title": "Motion",
            "camera": camera(3),
            "nodes": faded,
            "segment": [0.0, 0.4],
        },
        {
            "step": "s5",
            "title": "Alone",
            "camera": camera(4),
            "nodes": [[nodes[0], 1.0]],
            "segment": [0.4, 0.4],
        },
        {
            "step": "s6",
            "title": "End",
            "camera": camera(5),
            "nodes": every,
            "annotations": [PIN],
            "segment": [0.2, 0.8],
        },
    ]
    pin = {
        "type": "annotation.add",
        "annotation": PIN,
        "anchor": [nodes[0], patches // 2, 0.5, 0.5],
        "text": "landmark",
    }
    return [pin, {"type": "lesson.set", "title": "Bots' lesson", "steps": steps}]


async def step_through(bot: Bot, hz: float, steps: list[str], stats: dict) -> None:
    """Go to the next step at ``hz`` steps a second, round and round."""
    k = 0
    while True:
        await asyncio.sleep(1.0 / hz)
        k += 1
        if bot.send_op({"type": "lesson.go", "step": steps[k % len(steps)]}) is not None:
            stats["steps"] += 1


async def lesson(run: SessionRun) -> None:
    """A teaching conference: one presenter, everyone else viewing, the presenter stepping
    through a six-step lesson at ``lesson_hz``. Reports the steps' fan-out (``op_fanout``)."""
    roles = ["presenter"] + ["viewer"] * (run.size - 1)
    bots = await run.join_all(roles)
    presenter = next(b for b in bots if b.role == "presenter")
    scene = presenter.client.scene
    nodes = sorted(scene.nodes)
    model = scene.models[scene.nodes[nodes[0]].model]
    seq = 0
    for op in lesson_ops(nodes, model.n_patches):
        if op["type"] == "annotation.add" and PIN in presenter.client.scene.annotations:
            continue  # a session of an earlier run
        seq = await presenter.client.submit(op)
    first = {"type": "lesson.go", "step": "s1"}
    seq = await presenter.client.submit(first)
    await asyncio.gather(*(b.client.wait_seq(seq) for b in bots))
    stats = {"steps": 0}
    run.report["lesson"] = stats
    await run.begin()
    run.spawn(
        step_through(presenter, run.options.lesson_hz, ["s1", "s2", "s3", "s4", "s5", "s6"], stats)
    )
    await run.end()
