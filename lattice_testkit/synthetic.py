"""Synthetic sessions for benchmarks and tests: a conference's op mix through the real server.

:func:`synthetic_log` drives a real :class:`session.room.Room` (validation, roles, stamping,
:func:`session.scene.apply`, record encoding, group commit) on an in-memory op log with a manual
clock, so the records are exactly what a server would log. The mix imitates a planning
conference around the built-in mandible model: mostly final poses of drags, then lattice edits,
chat, annotations, incisions, playback commands, display changes, viewers coming and going.
Seeded: the same arguments give the same records.
"""

from __future__ import annotations

import functools
import io
import math
import random
from collections.abc import Callable

from session.clock import ManualClock
from session.ops import OpRejected
from session.room import Room, RoomConfig
from session.scene import Scene
from session.store import MemoryOpLog

SESSION = "synthetic"
NODES = ("mandible", "maxilla", "guide", "plate")
STAFF = {"p-host": "host", "p-surgeon": "presenter", "p-resident": "editor"}
VIEWERS = tuple(f"p-viewer{i}" for i in range(8))
WORDS = (
    "osteotomy",
    "line",
    "mandible",
    "ramus",
    "condyle",
    "plate",
    "screw",
    "guide",
    "margin",
    "nerve",
    "canal",
    "bone",
    "cut",
    "rotate",
    "advance",
    "setback",
    "left",
    "right",
    "here",
    "there",
    "check",
    "again",
    "ok",
    "yes",
    "no",
    "distance",
    "mm",
)

# (weight, kind): the op mix, by frequency.
MIX = (
    (0.60, "transform"),
    (0.10, "lattice.move"),
    (0.02, "lattice.weights"),
    (0.08, "chat"),
    (0.04, "annotation.add"),
    (0.02, "annotation.edit"),
    (0.015, "annotation.remove"),
    (0.01, "incision.add"),
    (0.005, "incision.remove"),
    (0.03, "playback"),
    (0.03, "display"),
    (0.01, "presence"),
    (0.005, "track"),
    (0.005, "implant"),
)


def _transform(rng: random.Random) -> list[float]:
    """A rigid motion: a random rotation (unit quaternion) and a translation within 20 mm."""
    w, x, y, z = (rng.gauss(0.0, 1.0) for _ in range(4))
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    t = [rng.uniform(-20.0, 20.0) for _ in range(3)]
    return [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), t[0],
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), t[1],
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), t[2],
        0.0, 0.0, 0.0, 1.0,
    ]  # fmt: skip


class _Mix:
    """Picks the next op and its author from the current scene."""

    def __init__(self, rng: random.Random, sha: str, counts: dict, track: tuple) -> None:
        self.rng = rng
        self.sha = sha
        self.counts = counts
        self.track = track
        self.serial = 0
        total = sum(w for w, _ in MIX)
        self.cumulative = []
        acc = 0.0
        for weight, kind in MIX:
            acc += weight / total
            self.cumulative.append((acc, kind))

    def _id(self, prefix: str) -> str:
        self.serial += 1
        return f"{prefix}{self.serial}"

    def next(self, scene: Scene) -> tuple[dict, str | None]:
        """(bare op, author); author None means a server op (join/leave)."""
        rng = self.rng
        r = rng.random()
        kind = next(k for acc, k in self.cumulative if r <= acc)
        nodes = sorted(scene.nodes)
        node = rng.choice(nodes)
        staff = rng.choice(("p-host", "p-surgeon", "p-surgeon", "p-resident"))
        stage = rng.choice(("p-host", "p-surgeon"))
        if kind == "lattice.move":
            k = rng.randint(1, 24)
            indices = rng.sample(range(self.counts["n_vertices"]), k)
            positions = [[rng.uniform(-40, 40) for _ in range(3)] for _ in indices]
            return {
                "type": "lattice.move",
                "node": node,
                "indices": indices,
                "positions": positions,
            }, staff
        if kind == "lattice.weights":
            target = rng.choice(("vertex", "edge"))
            count = self.counts["n_vertices" if target == "vertex" else "n_edges"]
            indices = rng.sample(range(count), rng.randint(1, 8))
            return {
                "type": "lattice.weights",
                "node": node,
                "target": target,
                "indices": indices,
                "weights": [rng.random() for _ in indices],
            }, staff
        if kind == "chat":
            words = " ".join(rng.choice(WORDS) for _ in range(rng.randint(2, 14)))
            author = rng.choice((*STAFF, *(v for v in VIEWERS if _online(scene, v))))
            return {"type": "chat.post", "text": words}, author
        if kind == "annotation.add" and len(scene.annotations) < 300:
            anchor = [node, rng.randrange(self.counts["n_patches"]), rng.random(), rng.random()]
            text = " ".join(rng.choice(WORDS) for _ in range(rng.randint(1, 6)))
            return {
                "type": "annotation.add",
                "annotation": self._id("a"),
                "anchor": anchor,
                "text": text,
            }, stage
        if kind in ("annotation.edit", "annotation.remove") and scene.annotations:
            ann = rng.choice(sorted(scene.annotations))
            if kind == "annotation.remove":
                return {"type": "annotation.remove", "annotation": ann}, stage
            return {
                "type": "annotation.edit",
                "annotation": ann,
                "text": rng.choice(WORDS) + " (edited)",
            }, stage
        if kind == "incision.add" and len(scene.incisions) < 100:
            n_points = rng.randint(2, 40)
            patch = rng.randrange(self.counts["n_patches"])
            points = [[patch, rng.random(), rng.random()] for _ in range(n_points)]
            return {
                "type": "incision.add",
                "incision": self._id("i"),
                "node": node,
                "points": points,
                "closed": rng.random() < 0.2,
            }, stage
        if kind == "incision.remove" and scene.incisions:
            return {"type": "incision.remove", "incision": rng.choice(sorted(scene.incisions))}, (
                stage
            )
        if kind == "playback":
            choice = rng.random()
            if choice < 0.35:
                return {"type": "playback.play", "loop": rng.random() < 0.5}, stage
            if choice < 0.6:
                return {"type": "playback.pause"}, stage
            if choice < 0.85:
                return {"type": "playback.seek", "position": rng.uniform(0, 2.2)}, stage
            return {"type": "playback.rate", "rate": rng.choice((0.25, 0.5, 1.0, 2.0))}, stage
        if kind == "display":
            choice = rng.random()
            if choice < 0.5:
                return {"type": "node.opacity", "node": node, "opacity": rng.random()}, staff
            if choice < 0.75:
                return {
                    "type": "node.visibility",
                    "node": node,
                    "visible": rng.random() < 0.8,
                }, staff
            color = [rng.random() for _ in range(3)]
            return {"type": "node.color", "node": node, "color": color}, staff
        if kind == "presence":
            viewer = rng.choice(VIEWERS)
            if _online(scene, viewer):
                return {"type": "participant.leave", "participant": viewer}, None
            return {
                "type": "participant.join",
                "participant": viewer,
                "name": f"Viewer {viewer}",
                "role": "viewer",
            }, None
        if kind == "track":
            if "jaw" in scene.tracks:
                return {"type": "track.remove", "track": "jaw"}, stage
            times, poses = self.track
            return {
                "type": "track.add",
                "track": "jaw",
                "node": "mandible",
                "times": times,
                "poses": poses,
            }, stage
        if kind == "implant":
            if "implant" in scene.nodes:
                return {"type": "node.remove", "node": "implant"}, stage
            return {
                "type": "node.add",
                "node": "implant",
                "model": self.sha,
                "name": "Implant",
                "parent": "mandible",
            }, stage
        return {"type": "node.transform", "node": node, "transform": _transform(rng)}, staff


def _online(scene: Scene, pid: str) -> bool:
    person = scene.participants.get(pid)
    return person is not None and person.online


@functools.cache
def demo_model_bytes() -> tuple[bytes, dict]:
    """The built-in mandible as .lat bytes and its counts (n_vertices, n_edges, n_patches);
    computed once per process (counting patches rounds the mesh)."""
    import hashlib

    from lattice_core.codec import encode
    from lattice_core.demo import demo_model
    from session.models import model_entry

    mesh = demo_model()
    lat = encode(mesh)
    entry = model_entry(mesh, hashlib.sha256(lat).hexdigest(), len(lat))
    return lat, dict(entry.counts())


async def synthetic_log(
    n_ops: int,
    duration: float,
    *,
    seed: int = 0,
    session: str = SESSION,
    progress: Callable[[int], None] | None = None,
) -> tuple[MemoryOpLog, dict[str, bytes]]:
    """A session of exactly ``n_ops`` records spread over about ``duration`` seconds.

    Returns the op log holding it and its models (sha256 -> .lat bytes).
    """
    import hashlib

    from session.demo import jaw_track

    if n_ops < 10:
        raise ValueError(f"n_ops={n_ops} must be >= 10 (the set-up alone takes 9)")
    if not duration > 0:
        raise ValueError(f"duration={duration} must be > 0")
    rng = random.Random(seed)
    lat, counts = demo_model_bytes()
    counts = dict(counts)
    sha = hashlib.sha256(lat).hexdigest()
    clock = ManualClock(1_750_000_000.0)
    store = MemoryOpLog()
    await store.create_session(
        session, created=clock.now(), meta={"name": "Synthetic planning conference"}
    )
    config = RoomConfig(snapshot_every_ops=10**9, snapshot_every_s=math.inf)
    room = await Room.open(
        session, store, clock, lambda kind, s: counts if s == sha else None, config
    )
    setup: list[tuple[dict, str | None]] = [
        ({"type": "participant.join", "participant": p, "name": p[2:].title(), "role": r}, None)
        for p, r in STAFF.items()
    ]
    for i, node in enumerate(NODES):
        setup.append(
            (
                {
                    "type": "node.add",
                    "node": node,
                    "model": sha,
                    "name": node.title(),
                    "transform": [1, 0, 0, 30.0 * i, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
                },
                "p-host",
            )
        )
    times, poses = jaw_track()
    setup.append(
        (
            {
                "type": "track.add",
                "track": "jaw",
                "node": "mandible",
                "times": times,
                "poses": poses,
            },
            "p-host",
        )
    )
    setup.append(({"type": "playback.play", "loop": True}, "p-host"))
    mix = _Mix(rng, sha, counts, (times, poses))
    cseqs: dict[str, int] = {}
    mean_gap = duration / n_ops
    queued = 0
    while room.head < n_ops:
        clock.advance(rng.expovariate(1.0 / mean_gap))
        op, by = setup.pop(0) if setup else mix.next(room.scene)
        try:
            if by is None:
                room.submit_system(op)
            else:
                cseqs[by] = cseqs.get(by, 0) + 1
                room.sequence(op, by, f"c-{by}", cseqs[by])
        except OpRejected:
            continue  # e.g. a removal racing an edit; a real client would see an error
        queued += 1
        if queued >= 1000:
            await room.wait_committed(room.head)
            queued = 0
            if progress is not None:
                progress(room.head)
    await room.wait_committed(room.head)
    await room.close()
    return store, {sha: lat}


async def synthetic_recording(
    n_ops: int,
    duration: float,
    *,
    seed: int = 0,
    keyframe_ops: int = 1000,
    keyframe_seconds: float = 60.0,
) -> bytes:
    """The .lrec bytes of :func:`synthetic_log`'s session."""
    from replay.recorder import export_store

    store, models = await synthetic_log(n_ops, duration, seed=seed)
    out = io.BytesIO()
    await export_store(
        store,
        SESSION,
        out,
        models.get,
        keyframe_ops=keyframe_ops,
        keyframe_seconds=keyframe_seconds,
    )
    return out.getvalue()
