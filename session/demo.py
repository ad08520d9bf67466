"""The demo session of ``lattice serve --demo``: the built-in mandible, a jaw track, a note.

The model is ``lattice_core.demo.demo_model()`` (a generated mandible-like Lattice mesh; the
reconstructed head phantom will replace it when it exists). The track opens and closes the jaw
about the condylar hinge axis, sampled every 0.11 s as in a recorded mandibular movement, and
plays in a loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

from session.server import SessionServer
from session.store import SessionExists

DEMO_SESSION = "demo"
SAMPLE_STEP = 0.11  # s between keyframes
CYCLE = 2.2  # s for one open-close cycle
MAX_OPENING = math.radians(22.0)
HINGE = (0.0, -30.0, 46.0)  # mm: midpoint of the demo model's condyles; the axis is along x


def jaw_track(
    step: float = SAMPLE_STEP, cycle: float = CYCLE, max_opening: float = MAX_OPENING
) -> tuple[list[float], list[list[float]]]:
    """Keyframe times and poses (tx, ty, tz, qw, qx, qy, qz) of one jaw open-close cycle.

    Rotation about the x axis through HINGE by -max_opening * sin^2(pi t / cycle) (chin down),
    with a slight forward glide of the condyles (2 mm at full opening) as in a real jaw.
    """
    count = round(cycle / step) + 1
    times, poses = [], []
    cy, cz = HINGE[1], HINGE[2]
    for i in range(count):
        t = round(i * step, 6)
        s = math.sin(math.pi * t / cycle) ** 2
        theta = -max_opening * s
        c, sn = math.cos(theta), math.sin(theta)
        # x' = R (x - h) + h + glide  =>  translation = h - R h + glide
        ty = cy - (c * cy - sn * cz) + 2.0 * s
        tz = cz - (sn * cy + c * cz)
        times.append(t)
        poses.append([0.0, ty, tz, math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0])
    return times, poses


async def setup_demo(server: SessionServer) -> str:
    """Create (once) and fill the demo session; returns its id. Idempotent across restarts."""
    from lattice_core.demo import demo_model

    with contextlib.suppress(SessionExists):  # already made by an earlier start
        await server.create_session(DEMO_SESSION, name="Lattice demo: mandible")
    room = await server.room(DEMO_SESSION)
    if room.scene.nodes:
        return DEMO_SESSION
    entry = await asyncio.to_thread(server.models.put_mesh, demo_model())
    times, poses = jaw_track()
    last = 0
    for op in (
        {
            "type": "node.add",
            "node": "mandible",
            "model": entry.sha256,
            "name": "Mandible (demo)",
            "color": [0.93, 0.89, 0.8],
        },
        {"type": "track.add", "track": "jaw", "node": "mandible", "times": times, "poses": poses},
        {
            "type": "annotation.add",
            "annotation": "a-chin",
            "anchor": ["mandible", 0, 0.5, 0.5],
            "text": "Demo note pinned to the surface",
        },
        {"type": "chat.post", "text": "Demo session ready: the jaw track plays in a loop."},
        {"type": "playback.play", "loop": True},
    ):
        last = room.submit_system(op)
    await room.wait_committed(last)
    return DEMO_SESSION
