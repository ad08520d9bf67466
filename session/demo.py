"""The demo session of ``lattice serve --demo``: a reconstructed head, a jaw track, a note.

With ``anatomy="phantom"`` (what the CLI uses) the models are reconstructed from the procedural
head phantom of :mod:`lattice_core.volume.phantom`: volume -> threshold (skin, then bone with a
seed point in the skull and one in the mandible) -> marching cubes -> conversion to Lattice
meshes of a few hundred bytes each. The skin starts faded so the bone shows through. With
``anatomy="generated"`` (quick, used by tests) the single mandible-like model of
:func:`lattice_core.demo.demo_model` is used instead.

The jaw track opens and closes the mandible about the condylar hinge axis, sampled every 0.11 s
as in a recorded mandibular movement, and plays in a loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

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
#: The phantom's condyles (ramus tops at y = 15, z = -25 mm); LPS, so anterior is -y.
PHANTOM_HINGE = Hinge((0.0, 15.0, -25.0), 1.0, -1.0)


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


def phantom_parts(
    progress: Callable[[str], None] | None = None, *, tolerance: float = 0.001
) -> list[DemoPart]:
    """Skin, skull and mandible Lattice models reconstructed from the head phantom.

    Takes tens of seconds (three conversions); ``progress`` receives one line per step.
    """
    from lattice_core.volume import head_phantom
    from lattice_core.volume.phantom import BONE_LEVEL, SKIN_LEVEL
    from lattice_core.volume.reconstruct import reconstruct

    say = progress or (lambda line: None)
    say("demo: building the head phantom volume (96^3, 2.5 mm voxels)")
    volume, geometry = head_phantom((96, 96, 96), field_of_view=(240.0, 240.0, 240.0), seed=1)
    chin = (
        0.0,
        geometry.mandible_center[1] - geometry.mandible_arc_radius,
        geometry.mandible_center[2],
    )
    crown = (
        0.0,
        geometry.skull_center[1],
        geometry.skull_center[2] + 0.5 * sum((geometry.skull_outer[2], geometry.skull_inner[2])),
    )
    specs: list[tuple[str, str, dict[str, Any], tuple[float, float, float], float]] = [
        ("skin", "Skin", {"threshold": SKIN_LEVEL}, (0.96, 0.80, 0.69), 0.35),
        ("skull", "Skull", {"threshold": BONE_LEVEL, "seed": crown}, (0.93, 0.91, 0.84), 1.0),
        ("mandible", "Mandible", {"threshold": BONE_LEVEL, "seed": chin}, (0.93, 0.89, 0.80), 1.0),
    ]
    parts = []
    for node, name, options, color, opacity in specs:
        say(f"demo: reconstructing the {name.lower()} and converting it to a Lattice mesh")
        mesh = reconstruct(volume, tolerance=tolerance, **options)
        parts.append(DemoPart(node, name, mesh, color, opacity))
    return parts


def generated_parts() -> list[DemoPart]:
    from lattice_core.demo import demo_model

    return [DemoPart("mandible", "Mandible (demo)", demo_model(), (0.93, 0.89, 0.8))]


async def setup_demo(server: SessionServer, *, anatomy: str = "generated") -> str:
    """Create (once) and fill the demo session; returns its id. Idempotent across restarts.

    Args:
        anatomy: "phantom" (skin, skull and mandible reconstructed from the head phantom, slow
            on the first start only) or "generated" (one built-in model, instant).
    """
    if anatomy not in ("phantom", "generated"):
        raise ValueError(f"anatomy={anatomy!r} must be 'phantom' or 'generated'")
    with contextlib.suppress(SessionExists):  # already made by an earlier start
        await server.create_session(DEMO_SESSION, name="Lattice demo: head and mandible")
    room = await server.room(DEMO_SESSION)
    if room.scene.nodes:
        return DEMO_SESSION
    if anatomy == "phantom":

        def progress(line: str) -> None:
            print(line, file=sys.stderr, flush=True)

        parts = await asyncio.to_thread(phantom_parts, progress)
        hinge = PHANTOM_HINGE
    else:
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
