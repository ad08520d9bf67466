"""The motion scenario: a presenter plays the jaw's track and works its transport while the
rest of the conference watches (docs/protocol.md sections 5 and 16).

Before the load phase the presenter puts the track on ``n0``: the run's jaw track, or the one
``track_file`` names (a TRACK.json of ``lattice track import``, such as the demo's real
hinge-open-chew motion in ``scenes/assets/``, sent as ``track.add`` and ``track.extend`` ops),
adds a motion trail at the demo mandible's incisal point, and starts the timeline in a loop.
During the load phase it changes the transport at ``motion_hz``: seeks to seeded positions
(most changes), pauses and plays again, changes the rate. Every change moves the pose on
every mirror; its fan-out to each bot is ``op_fanout``, and each viewer computes the node's
world matrix at the new shared time and the trail's path, as a client drawing them does. The
report's ``motion`` counts them.
"""

from __future__ import annotations

import asyncio
import random
from pathlib import Path

from clients.bots.bot import Bot, SessionRun
from session.timeline import node_matrix
from session.trails import trail_path

TRAIL = "bots-trail"
RATES = (0.25, 0.5, 1.0)
#: The demo mandible's incisal point (scenes/assets/jaw_landmarks.json, mm): the trail's point
#: in the node's frame, whatever model the run's node shows.
INCISAL_POINT = [-0.08, -45.96, 41.93]


def _track_op(track_file: str | None, node: str) -> dict | None:
    """The ``track.add`` op of ``track_file`` on ``node`` (None: keep the run's jaw track)."""
    if track_file is None:
        return None
    from clients.tracks import read_track_file

    return {**read_track_file(Path(track_file)), "track": "recorded", "node": node}


async def _install(run: SessionRun, presenter: Bot, node: str) -> str:
    """Put the track and the trail on ``node``; returns the id of the track played."""
    from clients.tracks import send_track

    client = presenter.client
    op = _track_op(run.options.track_file, node)
    on_node = sorted(t for t, track in client.scene.tracks.items() if track.node == node)
    if op is None:
        track = on_node[0]
    else:
        for old in on_node:  # one motion on the node, not two composed
            await client.submit({"type": "track.remove", "track": old})
        await send_track(client, op)
        track = op["track"]
    if TRAIL not in client.scene.part("trails"):
        trail = {"type": "trail.add", "trail": TRAIL, "node": node, "point": INCISAL_POINT}
        await client.submit({**trail, "name": "bots", "color": [1.0, 0.78, 0.1]})
    await client.submit({"type": "playback.play", "loop": True})
    return track


def _watch_poses(bot: Bot, node: str, stats: dict) -> None:
    """On every playback op: the node's world matrix at the shared time and the trail's path,
    from the bot's mirror (what a viewer's frame computes)."""

    def on_op(record: dict, scene) -> None:
        if not record["type"].startswith("playback."):
            return
        client = bot.client
        node_matrix(scene, node, client.clock.now() + client.clock_offset)
        trail_path(scene, TRAIL)
        stats["poses"] += 1

    bot.client.on("op", on_op)


async def work_transport(bot: Bot, hz: float, duration: float, stats: dict, seed: float) -> None:
    """Change the transport at ``hz``: seven seeks in ten, then pause, play, rate in turn."""
    rng = random.Random(seed)
    k = 0
    paused = False
    while True:
        await asyncio.sleep(1.0 / hz)
        k += 1
        if k % 10 == 7:
            op: dict = (
                {"type": "playback.play", "loop": True} if paused else {"type": "playback.pause"}
            )
            kind = "plays" if paused else "pauses"
            paused = not paused
        elif k % 10 == 9:
            op, kind = {"type": "playback.rate", "rate": RATES[(k // 10) % len(RATES)]}, "rates"
        else:
            op, kind = {"type": "playback.seek", "position": rng.uniform(0.0, duration)}, "seeks"
        if bot.send_op(op) is not None:
            stats[kind] += 1


async def motion(run: SessionRun) -> None:
    """A kinematics conference: one presenter, everyone else viewing, the jaw's track playing
    in a loop and the presenter seeking, pausing and changing the rate at ``motion_hz``.
    Reports the transport changes' fan-out (``op_fanout``) and what the viewers computed."""
    roles = ["presenter"] + ["viewer"] * (run.size - 1)
    bots = await run.join_all(roles)
    presenter = next(b for b in bots if b.role == "presenter")
    node = sorted(presenter.client.scene.nodes)[0]
    track = await _install(run, presenter, node)
    seq = presenter.client.seq
    await asyncio.gather(*(b.client.wait_seq(seq) for b in bots))
    duration = presenter.client.scene.tracks[track].times[-1]
    stats = {"seeks": 0, "pauses": 0, "plays": 0, "rates": 0, "poses": 0, "duration": duration}
    run.report["motion"] = stats
    for bot in bots:
        if bot is not presenter:
            _watch_poses(bot, node, stats)
    await run.begin()
    seed = presenter.rng.random()
    run.spawn(work_transport(presenter, run.options.motion_hz, duration, stats, seed))
    await run.end()
