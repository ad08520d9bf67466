"""A replay player as a client's feed: code written for a live session runs on a recording.

:func:`client_for` returns a :class:`~clients.client.SessionClient` whose mirror follows a
:class:`~replay.player.Player` (:class:`PlayerFeed`): :meth:`~clients.client.SessionClient.connect`
attaches it, and from then on every op the player applies arrives as an ``op`` event and every
jump (seek, step back) as a ``snapshot`` event. Models come from the recording; ``server_now()``
is the recorded time at the player's position; ``send`` raises OpRejected("forbidden").
"""

from __future__ import annotations

from clients.client import SessionClient
from clients.mirror import OnJump, OnOp
from replay.player import Player
from session.scene import Scene


class PlayerFeed:
    """The :class:`clients.mirror.Feed` of a replay player."""

    def __init__(self, player: Player) -> None:
        self.player = player
        self._callbacks: tuple[OnOp, OnJump] | None = None

    @property
    def session(self) -> str:
        return self.player.recording.header.session

    def attach(self, on_op: OnOp, on_jump: OnJump) -> tuple[Scene, int]:
        self.detach()
        self._callbacks = (on_op, on_jump)
        self.player.on("op", on_op)
        self.player.on("seek", on_jump)
        return self.player.scene, self.player.seq

    def detach(self) -> None:
        if self._callbacks is not None:
            on_op, on_jump = self._callbacks
            self.player.off("op", on_op)
            self.player.off("seek", on_jump)
            self._callbacks = None

    def now(self) -> float:
        return self.player.recorded_time()

    async def model(self, sha256: str) -> bytes:
        data = self.player.recording.models.get(sha256)
        if data is None:
            raise KeyError(f"model {sha256} is not embedded in the recording")
        return data


def client_for(player: Player, *, n: int = 8) -> SessionClient:
    """A SessionClient without a server whose mirror follows ``player`` (``n``: its level of
    detail)."""
    return SessionClient(feed=PlayerFeed(player), n=n, reconnect=False)
