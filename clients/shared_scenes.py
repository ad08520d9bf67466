"""Scenes shared by the mirrors of one session that live in one process.

Every :class:`~clients.client.SessionClient` mirrors the whole scene and applies every op with
:func:`session.scene.apply`. Fifty bots of one session in one process would do the same pure
work fifty times per op: a 150-vertex lattice edit costs about 0.2 ms to validate and apply, so
fifty mirrors spend 10 ms on it in one burst, exactly when fifty receive stamps are due.

``apply`` is pure and scenes are immutable values, so mirrors holding equal scenes can hold the
same object and apply each op to it once. :class:`SharedScenes` is that memo. A mirror gets a
shared result only when its scene *is* the one the result came from and its record equals the
one applied, that is, only when it would have computed the same value itself; a mirror that
missed or reordered an op has a scene of its own and does its own work. So sharing never hides
a divergence from the convergence check. Snapshots are interned: a snapshot equal to the scene
another mirror holds at the same seq is replaced by that scene, which joins the two chains.

Both tables are bounded (oldest entries dropped first); a miss only costs the work it would
have cost anyway.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping

from session.scene import Scene, apply


class SharedScenes:
    """A bounded memo of ``apply(scene, record)`` and of the scene reached at each seq.

    Args:
        capacity: entries kept in each table (a few seconds of one session's ops is plenty:
            the mirrors of one session apply each op within milliseconds of each other).
    """

    def __init__(self, capacity: int = 512) -> None:
        if capacity < 1:
            raise ValueError(f"capacity={capacity} must be at least 1")
        self.capacity = capacity
        # (id of the scene before, seq) -> (scene before, record, scene after). The entry holds
        # the scene before, so its id cannot be reused while the entry lives.
        self._applied: OrderedDict[tuple[int, int], tuple[Scene, Mapping, Scene]] = OrderedDict()
        self._at_seq: OrderedDict[int, Scene] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def apply(self, scene: Scene, record: Mapping) -> Scene:
        """``session.scene.apply(scene, record)``, computed once per (scene, record).

        Raises OpRejected as ``apply`` does (rejections are not remembered).
        """
        key = (id(scene), record["seq"])
        entry = self._applied.get(key)
        if entry is not None and entry[0] is scene and entry[1] == record:
            self.hits += 1
            return entry[2]
        self.misses += 1
        after = apply(scene, record)
        self._remember(self._applied, key, (scene, record, after))
        self._remember(self._at_seq, record["seq"], after)
        return after

    def intern(self, scene: Scene, seq: int) -> Scene:
        """The scene another mirror holds at ``seq`` if it equals ``scene``, else ``scene``."""
        known = self._at_seq.get(seq)
        if known is not None and known == scene:
            return known
        self._remember(self._at_seq, seq, scene)
        return scene

    def _remember(self, table: OrderedDict, key, value) -> None:
        table[key] = value
        table.move_to_end(key)
        if len(table) > self.capacity:
            table.popitem(last=False)
