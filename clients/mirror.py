"""The client's mirror of a session's scene, and what a client can mirror instead of a server.

:class:`SceneMirror` is built with the same :func:`session.scene.apply` as the server, from a
snapshot and the ordered op stream, so its scene hash equals the server's at the same seq. It
never guesses: a gap in the seqs or a record that does not apply (a diverged mirror) is
counted and reported, and the caller asks the server for a fresh snapshot.

:class:`Feed` is a local source of a scene's ops and jumps that a
:class:`~clients.client.SessionClient` mirrors in place of a server (a replay player:
:mod:`replay.mirror`), so code written for a live session runs unchanged on it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from session.ops import OpRejected
from session.scene import EMPTY_SCENE, Scene, apply

if TYPE_CHECKING:
    from clients.shared_scenes import SharedScenes

log = logging.getLogger("lattice.client")

OnOp = Callable[[dict, Scene], None]
OnJump = Callable[[Scene, int], None]


class SceneMirror:
    """A scene and the seq it is at, moved by op records and replaced by snapshots.

    Args:
        on_op: called with (record, scene after it) for each op the mirror applies.
        on_snapshot: called with (scene, seq) each time the mirror is replaced.
        shared: scenes shared with the other mirrors of this session in this process (bots):
            each op is then applied once for all of them (see :mod:`clients.shared_scenes`).
    """

    def __init__(self, on_op: OnOp, on_snapshot: OnJump, shared: SharedScenes | None = None):
        self.scene: Scene = EMPTY_SCENE
        self.seq = 0
        self.ops_applied = 0
        self.snapshots = 0
        self.gaps = 0
        self.divergences = 0
        self._on_op = on_op
        self._on_snapshot = on_snapshot
        self._shared = shared

    def apply_records(self, records: list[dict]) -> bool:
        """Apply an ``ops`` frame's records in order (those at or below :attr:`seq` are skipped:
        an overlap after a resync). Returns False when the mirror needs a fresh snapshot: a gap
        (a lost frame) or a record that does not apply (the mirror diverged from the server,
        which applied it); the scene is then left at the last record that applied."""
        for record in records:
            seq = record["seq"]
            if seq <= self.seq:
                continue
            if seq != self.seq + 1:
                self.gaps += 1
                return False
            try:
                shared = self._shared
                scene = (apply if shared is None else shared.apply)(self.scene, record)
            except OpRejected as exc:
                log.warning("record %d does not apply to the mirror (%s); resyncing", seq, exc)
                self.divergences += 1
                return False
            self.took(record, scene)
        return True

    def took(self, record: dict, scene: Scene) -> None:
        """The scene moved to ``scene``, the scene after ``record`` (applied by the mirror, or
        by a feed that applies ops itself)."""
        self.scene = scene
        self.seq = record["seq"]
        self.ops_applied += 1
        self._on_op(record, scene)

    def replace(self, scene: Scene, seq: int, *, from_wire: bool = False) -> None:
        """Replace the scene by ``scene`` at ``seq`` (a snapshot, or a replay's jump);
        ``from_wire``: a snapshot just decoded, interned with the shared scenes if any."""
        if from_wire and self._shared is not None:
            scene = self._shared.intern(scene, seq)
        self.scene = scene
        self.seq = seq
        self.snapshots += 1
        self._on_snapshot(scene, seq)


class Feed(Protocol):
    """A local source of a session's scene that a SessionClient mirrors instead of a server.

    The client is read-only on a feed: it cannot send ops, and its clock is the feed's.
    """

    @property
    def session(self) -> str:
        """The session's name."""
        ...

    def attach(self, on_op: OnOp, on_jump: OnJump) -> tuple[Scene, int]:
        """Start calling ``on_op(record, scene)`` for each op and ``on_jump(scene, seq)`` for
        each jump; returns the current (scene, seq)."""
        ...

    def detach(self) -> None:
        """Stop calling the callbacks of :meth:`attach`."""
        ...

    def now(self) -> float:
        """The session's time (s, the server's clock) at the feed's position."""
        ...

    async def model(self, sha256: str) -> bytes:
        """A model's .lat bytes; KeyError when the feed does not have it."""
        ...
