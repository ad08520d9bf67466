"""The client's outbox: durable ops by client seq until the server acks or rejects them.

Every unacked op is resent with its original client seq on each reconnect, and the server
applies it exactly once. The newest outcomes are kept (about :data:`MAX_IN_FLIGHT` * 2 to 4), so
that an ack that arrives before anyone waits for it is not lost.
"""

from __future__ import annotations

import asyncio

from session.ops import OpRejected

MAX_IN_FLIGHT = 512  # unacked ops; below the server's dedup window of 1024


class WouldBlock(Exception):
    """A ``_nowait`` call could not complete without waiting."""


class Outbox:
    """Unacked ops (at most :data:`MAX_IN_FLIGHT`) and the newest outcomes by client seq."""

    def __init__(self) -> None:
        self._pending: dict[int, tuple[dict, asyncio.Future]] = {}
        self._outcomes: dict[int, int | OpRejected | None] = {}
        self._next = 1

    def __len__(self) -> int:
        """Ops waiting for their ack."""
        return len(self._pending)

    @property
    def full(self) -> bool:
        return len(self._pending) >= MAX_IN_FLIGHT

    def add(self, op: dict) -> int:
        """Queue ``op``; returns its client seq. WouldBlock when the outbox is full."""
        if self.full:
            raise WouldBlock(f"{MAX_IN_FLIGHT} ops are waiting for their ack")
        cseq = self._next
        self._next += 1
        self._pending[cseq] = (op, asyncio.get_running_loop().create_future())
        return cseq

    def unacked(self) -> list[tuple[int, dict]]:
        """(client seq, op) of every unacked op, oldest first: what a reconnect resends."""
        return [(cseq, self._pending[cseq][0]) for cseq in sorted(self._pending)]

    def acked(self, cseq: int, seq: int | None) -> None:
        """The server acked ``cseq`` as ``seq`` (None: a duplicate whose seq it forgot)."""
        entry = self._pending.pop(cseq, None)
        self._remember(cseq, seq)
        if entry is not None and not entry[1].done():
            entry[1].set_result(seq)

    def rejected(self, cseq: int, error: OpRejected) -> bool:
        """The server rejected ``cseq``; returns whether it was waiting here."""
        entry = self._pending.pop(cseq, None)
        if entry is None:
            return False
        self._remember(cseq, error)
        if not entry[1].done():
            _fail(entry[1], error)
        return True

    async def wait(self, cseq: int) -> int:
        """Wait for the ack of ``cseq``; returns its seq or raises OpRejected."""
        if cseq in self._outcomes:
            return self.outcome_nowait(cseq)
        entry = self._pending.get(cseq)
        if entry is None:
            raise KeyError(f"cseq={cseq} was never sent or its outcome was already consumed")
        return await asyncio.shield(entry[1])

    def outcome_nowait(self, cseq: int) -> int:
        """The seq of an acked op (OpRejected if it was rejected); WouldBlock while pending."""
        if cseq not in self._outcomes:
            raise WouldBlock(f"cseq={cseq} is not acked yet")
        outcome = self._outcomes[cseq]
        if isinstance(outcome, OpRejected):
            raise outcome
        return outcome  # type: ignore[return-value]  # None only for a forgotten duplicate

    def fail_all(self, error: Exception) -> None:
        """Fail every unacked op with ``error`` (the client closed or gave up)."""
        for _, future in self._pending.values():
            if not future.done():
                _fail(future, error)
        self._pending.clear()

    def _remember(self, cseq: int, outcome: int | OpRejected | None) -> None:
        self._outcomes[cseq] = outcome
        if len(self._outcomes) > 4 * MAX_IN_FLIGHT:  # keep the newest outcomes only
            for old in list(self._outcomes)[: 2 * MAX_IN_FLIGHT]:
                del self._outcomes[old]


def _fail(future: asyncio.Future, error: Exception) -> None:
    future.set_exception(error)
    future.exception()  # nobody may await it (send without wait_acked): do not log it
