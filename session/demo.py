"""A generated session for tests and load runs that need no data: one model, a jaw track.

:func:`setup_demo` fills a session with the mandible-like model of
:func:`lattice_core.demo.demo_model` (built in code), a note and a jaw track that opens and
closes it about the condylar hinge axis, sampled every 0.11 s as in a recorded mandibular
movement, playing in a loop. The demo a surgeon opens (``lattice demo``) is built from real
anatomy by the scenes package (scenes/, docs/scenes.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from dataclasses import dataclass

from lattice_core.mesh import LatticeMesh
from session.server import SessionServer
from session.store import SessionExists

DEMO_SESSION = "demo"
SAMPLE_STEP = 0.11  # s between keyframes
CYCLE = 2.2  # s for one open-close cycle
MAX_OPENING = math.radians(22.0)


@dataclass(frozen=True)
class Hinge:
    """The condylar hinge: a point on the axis (mm, the axis is along x), the rotation sign
    that opens the mouth and the direction of the forward glide (+1: +y, -1: -y)."""

    point: tuple[float, float, float]
    opening_sign: float
    forward: float


#: The generated demo model's condyles; the model faces +y.
GENERATED_HINGE = Hinge((0.0, -30.0, 46.0), -1.0, 1.0)


def jaw_track(
    hinge: Hinge = GENERATED_HINGE,
    step: float = SAMPLE_STEP,
    cycle: float = CYCLE,
    max_opening: float = MAX_OPENING,
) -> tuple[list[float], list[list[float]]]:
    """Keyframe times and poses (tx, ty, tz, qw, qx, qy, qz) of one jaw open-close cycle.

    Rotation about the x axis through the hinge by max_opening * sin^2(pi t / cycle) (chin
    down), with a slight forward glide of the condyles (2 mm at full opening) as in a real jaw.
    """
    count = round(cycle / step) + 1
    times, poses = [], []
    _, cy, cz = hinge.point
    for i in range(count):
        t = round(i * step, 6)
        s = math.sin(math.pi * t / cycle) ** 2
        theta = hinge.opening_sign * max_opening * s
        c, sn = math.cos(theta), math.sin(theta)
        # x' = R (x - h) + h + glide  =>  translation = h - R h + glide
        ty = cy - (c * cy - sn * cz) + hinge.forward * 2.0 * s
        tz = cz - (sn * cy + c * cz)
        times.append(t)
        poses.append([0.0, ty, tz, math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0])
    return times, poses


@dataclass(frozen=True)
class DemoPart:
    node: str
    name: str
    mesh: LatticeMesh
    color: tuple[float, float, float]
    opacity: float = 1.0


def generated_parts() -> list[DemoPart]:
    from lattice_core.demo import demo_model

    return [DemoPart("mandible", "Mandible (demo)", demo_model(), (0.93, 0.89, 0.8))]


async def setup_demo(server: SessionServer) -> str:
    """Create (once) and fill the generated session; returns its id. Idempotent across
    restarts."""
    with contextlib.suppress(SessionExists):  # already made by an earlier start
        await server.create_session(DEMO_SESSION, name="Lattice demo: head and mandible")
    room = await server.room(DEMO_SESSION)
    if room.scene.nodes:
        return DEMO_SESSION
    parts = generated_parts()
    hinge = GENERATED_HINGE
    ops: list[dict] = []
    for part in parts:
        entry = await asyncio.to_thread(server.models.put_mesh, part.mesh)
        ops.append(
            {
                "type": "node.add",
                "node": part.node,
                "model": entry.sha256,
                "name": part.name,
                "color": list(part.color),
                "opacity": part.opacity,
            }
        )
    times, poses = jaw_track(hinge)
    ops += [
        {"type": "track.add", "track": "jaw", "node": "mandible", "times": times, "poses": poses},
        {
            "type": "annotation.add",
            "annotation": "a-chin",
            "anchor": ["mandible", 0, 0.5, 0.5],
            "text": "Demo note pinned to the surface",
        },
        {"type": "chat.post", "text": "Demo session ready: the jaw track plays in a loop."},
        {"type": "playback.play", "loop": True},
    ]
    last = 0
    for op in ops:
        last = room.submit_system(op)
    await room.wait_committed(last)
    return DEMO_SESSION
