"""Playing a recording: seek to any moment, play at 1/16x to 16x, pause, step op by op.

The player's state at recording position ``p`` (seconds after the header's ``t0``) is the scene
after every op whose server timestamp is at or before ``t0 + p``. It is reached from the nearest
keyframe at or before that op (or from the current state, when that is closer), by applying the
recorded records with :func:`session.scene.apply`; so the scene hash at a seq equals the live
session's hash at that seq.

Time is a transport: a :class:`session.scene.Playback` (the same value that drives a session's
shared timeline) read against the player's clock. Local controls (:meth:`Player.play`,
:meth:`Player.pause`, :meth:`Player.seek`, :meth:`Player.set_rate`) replace it;
:meth:`Player.follow` adopts one from elsewhere, which is how every viewer of a live replay
shows the same moment (replay/live.py). Nothing moves by itself: :meth:`Player.update` brings
the scene to the transport's position now, and :meth:`Player.run` does that on time.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from replay.format import Recording, RecordingError
from session.clock import Clock, MonotonicClock
from session.ops import MAX_RATE, MIN_RATE, OpRejected
from session.scene import EMPTY_SCENE, Playback, Scene, Segment, apply, scene_hash

log = logging.getLogger("lattice.replay")

EVENTS = ("op", "seek", "transport")
# Moving forward by at most this many ops applies them one by one (an "op" event each); a longer
# jump goes through the nearest keyframe (one "seek" event).
INCREMENTAL_OPS = 2000
MAX_WAIT = 0.25  # s: run() re-reads the transport at least this often


@dataclass(frozen=True, slots=True)
class PlayerStatistics:
    index: int  # ops applied (0 .. n_ops)
    seq: int
    position: float
    playing: bool
    rate: float
    ops_applied: int  # since the player was made, counting replays from keyframes
    seeks: int  # jumps through a keyframe
    keyframes_decoded: int
    last_seek_ms: float


@dataclass(frozen=True, slots=True)
class Verification:
    """Result of :func:`verify`: every op applied and every keyframe matched."""

    ops: int
    keyframes: int
    last_seq: int
    hash: str


def _check_rate(rate: Any) -> float:
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not math.isfinite(rate):
        raise ValueError(f"rate={rate!r} is not a finite number")
    if not MIN_RATE <= rate <= MAX_RATE:
        raise ValueError(f"rate={rate} is outside [{MIN_RATE}, {MAX_RATE}]")
    return float(rate)


def transport_position(playback: Playback, now: float, duration: float) -> float:
    """Recording position (s) a transport shows at time ``now``: its raw timeline position
    (docs/protocol.md §6.4) clamped to [0, duration], or wrapped modulo duration when it loops."""
    if duration <= 0.0:
        return 0.0
    raw = playback.raw_position(now)
    if playback.loop:
        return math.fmod(max(0.0, raw), duration)
    return min(max(raw, 0.0), duration)


class Player:
    """A scene that moves through a :class:`replay.format.Recording`.

    Args:
        recording: the parsed recording (plays up to its damage, if any).
        clock: time base of the transport (default a MonotonicClock). A follower passes the
            estimated server clock of its session.
    """

    def __init__(self, recording: Recording, *, clock: Clock | None = None) -> None:
        self.recording = recording
        self.clock: Clock = clock or MonotonicClock()
        self._rel = np.asarray(recording.op_ts - recording.t0, dtype=np.float64)
        self._rel.flags.writeable = False
        self.duration = float(self._rel[-1]) if len(self._rel) else 0.0
        self._start = recording.start_seq
        self._index = 0
        self.scene: Scene = self._base_scene()
        self._transport = Playback(Segment(False, 0.0, 1.0, self.clock.now()), None, False)
        # step() and seek_seq() hold an exact op index while the transport they set is current;
        # positions alone cannot tell apart ops that share a timestamp.
        self._pin: tuple[Playback, int] | None = None
        self._listeners: dict[str, list[Callable[..., Any]]] = {e: [] for e in EVENTS}
        self._wake: asyncio.Event | None = None
        self._ops_applied = 0
        self._seeks = 0
        self._last_seek_ms = 0.0

    @classmethod
    def open(cls, path: str | Path, *, clock: Clock | None = None) -> Player:
        """Read a .lrec file and make a player at its start. Raises RecordingError, OSError."""
        return cls(Recording.read(path), clock=clock)

    def _base_scene(self) -> Scene:
        if self._start == 0:
            return EMPTY_SCENE
        keyframe = self.recording.keyframes[0]
        return self.recording.keyframe_scene(keyframe)

    # -- events -----------------------------------------------------------------------------------
    def on(self, event: str, callback: Callable[..., Any]) -> None:
        """Register a callback (called synchronously):

        ``op(record, scene)`` for each op applied while moving forward step by step;
        ``seek(scene, seq)`` when the scene jumped (through a keyframe, or backwards);
        ``transport(playback)`` when the transport changed.
        """
        if event not in self._listeners:
            raise ValueError(f"event={event!r} is not one of {', '.join(EVENTS)}")
        self._listeners[event].append(callback)

    def off(self, event: str, callback: Callable[..., Any]) -> None:
        """Remove a callback registered with :meth:`on` (no error if it is not registered)."""
        with contextlib.suppress(KeyError, ValueError):
            self._listeners[event].remove(callback)

    def _emit(self, event: str, *args: Any) -> None:
        for callback in list(self._listeners[event]):
            try:
                callback(*args)
            except Exception:  # a faulty callback must not stop the replay
                log.exception("%s callback failed", event)

    # -- state ------------------------------------------------------------------------------------
    @property
    def index(self) -> int:
        """Number of recorded ops applied to :attr:`scene`."""
        return self._index

    @property
    def seq(self) -> int:
        """Seq of the scene (the session's seq of the last applied op)."""
        return self._start + self._index

    @property
    def n_ops(self) -> int:
        return len(self._rel)

    @property
    def transport(self) -> Playback:
        return self._transport

    @property
    def playing(self) -> bool:
        return self._transport.current.playing

    @property
    def rate(self) -> float:
        return self._transport.current.rate

    @property
    def loop(self) -> bool:
        return self._transport.loop

    def position(self, now: float | None = None) -> float:
        """Recording position (s) of the transport at clock time ``now`` (default: now),
        within [0, duration] (wrapped when looping)."""
        now = self.clock.now() if now is None else now
        return transport_position(self._transport, now, self.duration)

    def recorded_time(self, now: float | None = None) -> float:
        """Server time of the recorded session at the transport position: what viewers pass to
        ``session.timeline`` to animate the recorded tracks."""
        return self.recording.t0 + self.position(now)

    def op_position(self, index: int) -> float:
        """Position (s) at which op ``index`` (0-based) takes effect."""
        return float(self._rel[index])

    def scene_hash(self) -> str:
        return scene_hash(self.scene)

    def statistics(self) -> PlayerStatistics:
        return PlayerStatistics(
            index=self._index,
            seq=self.seq,
            position=self.position(),
            playing=self.playing,
            rate=self.rate,
            ops_applied=self._ops_applied,
            seeks=self._seeks,
            keyframes_decoded=self.recording.keyframes_decoded,
            last_seek_ms=self._last_seek_ms,
        )

    # -- transport --------------------------------------------------------------------------------
    def _set_transport(self, playback: Playback) -> None:
        self._transport = playback
        self._pin = None
        self._emit("transport", playback)
        if self._wake is not None:
            self._wake.set()

    def _segment(
        self,
        *,
        playing: bool | None = None,
        position: float | None = None,
        rate: float | None = None,
    ) -> Playback:
        now = self.clock.now()
        current = self._transport.current
        segment = Segment(
            current.playing if playing is None else playing,
            self.position(now) if position is None else position,
            current.rate if rate is None else rate,
            now,
        )
        return Playback(segment, None, self._transport.loop)

    def play(self, *, rate: float | None = None, loop: bool | None = None) -> Scene:
        """Play from the current position (at ``rate`` if given); returns the scene now."""
        playback = self._segment(playing=True, rate=None if rate is None else _check_rate(rate))
        if loop is not None:
            playback = Playback(playback.current, None, bool(loop))
        if self.position() >= self.duration and not playback.loop:
            playback = Playback(playback.current._replace(position=0.0), None, False)
        self._set_transport(playback)
        return self.update()

    def pause(self) -> Scene:
        """Hold the current position."""
        self._set_transport(self._segment(playing=False))
        return self.update()

    def set_rate(self, rate: float) -> Scene:
        """Change the speed (1/16x to 16x) without moving."""
        self._set_transport(self._segment(rate=_check_rate(rate)))
        return self.update()

    def seek(self, position: float) -> Scene:
        """Go to a recording position (s; clamped to [0, duration]) and keep playing or paused
        as before. Returns the scene there."""
        if isinstance(position, bool) or not isinstance(position, int | float):
            raise ValueError(f"position={position!r} is not a number")
        if not math.isfinite(position) or position < 0:
            raise ValueError(f"position={position} must be finite and >= 0")
        self._set_transport(self._segment(position=min(float(position), self.duration)))
        return self.update()

    def seek_seq(self, seq: int) -> Scene:
        """Pause at the scene after ``seq`` (start_seq .. last_seq). Returns it."""
        if isinstance(seq, bool) or not isinstance(seq, int):
            raise ValueError(f"seq={seq!r} is not an integer")
        if not self._start <= seq <= self.recording.last_seq:
            raise ValueError(
                f"seq={seq} is outside {self._start}..{self.recording.last_seq} of this recording"
            )
        return self._pin_at(seq - self._start)

    def step(self, count: int = 1) -> Scene:
        """Pause and move ``count`` ops forward (negative: backward), within the recording."""
        if isinstance(count, bool) or not isinstance(count, int):
            raise ValueError(f"count={count!r} is not an integer")
        return self._pin_at(min(max(self._index + count, 0), self.n_ops))

    def _pin_at(self, index: int) -> Scene:
        position = float(self._rel[index - 1]) if index > 0 else 0.0
        self._set_transport(self._segment(playing=False, position=position))
        self._pin = (self._transport, index)
        self._goto(index)
        return self.scene

    def follow(self, playback: Playback) -> Scene:
        """Adopt an external transport (anchors in this player's clock), e.g. a live replay
        session's shared playback; returns the scene now."""
        if not isinstance(playback, Playback):
            raise ValueError(f"playback={playback!r} is not a session.scene.Playback")
        self._set_transport(playback)
        return self.update()

    # -- moving -----------------------------------------------------------------------------------
    def target_index(self, now: float | None = None) -> int:
        """Ops that should be applied at clock time ``now``."""
        pin = self._pin
        if pin is not None and pin[0] is self._transport:
            return pin[1]
        return int(np.searchsorted(self._rel, self.position(now), side="right"))

    def update(self, now: float | None = None) -> Scene:
        """Bring the scene to the transport's position at ``now`` (default: the clock's now)."""
        self._goto(self.target_index(now))
        return self.scene

    def _apply_range(self, scene: Scene, start: int, stop: int, emit: bool) -> Scene:
        recording = self.recording
        for i in range(start, stop):
            record = recording.op(i)
            try:
                scene = apply(scene, record)
            except OpRejected as exc:
                raise RecordingError(
                    f"recorded op seq {record['seq']} does not apply: {exc}"
                ) from exc
            self._ops_applied += 1
            if emit:
                self._index = i + 1
                self.scene = scene
                self._emit("op", record, scene)
        return scene

    def _goto(self, index: int) -> None:
        current = self._index
        if index == current:
            return
        if current < index <= current + INCREMENTAL_OPS:
            self._apply_range(self.scene, current, index, emit=True)
            return
        started = time.perf_counter()
        keyframe = self.recording.keyframe_before(self._start + index)
        base_index = -1 if keyframe is None else keyframe.seq - self._start
        if current <= index and current >= base_index:
            scene, start = self.scene, current
        elif keyframe is None:
            scene, start = EMPTY_SCENE, 0
        else:
            scene, start = self.recording.keyframe_scene(keyframe), base_index
        # Computed aside and committed at the end: a record that fails leaves the state as it was.
        scene = self._apply_range(scene, start, index, emit=False)
        self.scene, self._index = scene, index
        self._seeks += 1
        self._last_seek_ms = (time.perf_counter() - started) * 1e3
        self._emit("seek", scene, self.seq)

    def _next_wait(self) -> float | None:
        """Clock seconds until the next op is due (None: nothing will happen by itself)."""
        now = self.clock.now()
        transport = self._transport
        waits = []
        if transport.previous is not None and now < transport.current.anchor:
            waits.append(transport.current.anchor - now)
        segment = transport.segment_at(now)
        if segment.playing and self._index < self.n_ops:
            ahead = float(self._rel[self._index]) - self.position(now)
            waits.append(max(0.0, ahead) / segment.rate)
        elif segment.playing and transport.loop:
            waits.append((self.duration - self.position(now)) / segment.rate)
        return min(waits) if waits else None

    async def run(self) -> None:
        """Keep the scene at the transport's position until cancelled: sleeps until the next op
        is due, or until the transport changes."""
        self._wake = asyncio.Event()
        try:
            while True:
                self.update()
                wait = self._next_wait()
                self._wake.clear()
                timeout = MAX_WAIT if wait is None else min(wait, MAX_WAIT)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), timeout)
        finally:
            self._wake = None


def verify(recording: Recording) -> Verification:
    """Apply every op of a recording from its start and check every keyframe's hash against the
    replayed scene. Raises RecordingError naming the first op or keyframe that disagrees."""
    scene = (
        EMPTY_SCENE
        if recording.start_seq == 0
        else recording.keyframe_scene(recording.keyframes[0])
    )
    keyframes = iter(recording.keyframes)
    pending = next(keyframes, None)
    checked = 0
    seq = recording.start_seq
    for i in range(recording.n_ops + 1):
        while pending is not None and pending.seq == seq:
            digest = scene_hash(scene)
            if digest != pending.hash:
                raise RecordingError(
                    f"keyframe at seq {seq} (byte {pending.offset}) has hash {pending.hash}, "
                    f"replaying the ops gives {digest}"
                )
            checked += 1
            pending = next(keyframes, None)
        if i == recording.n_ops:
            break
        record = recording.op(i)
        try:
            scene = apply(scene, record)
        except OpRejected as exc:
            raise RecordingError(f"recorded op seq {record['seq']} does not apply: {exc}") from exc
        seq = record["seq"]
    return Verification(recording.n_ops, checked, seq, scene_hash(scene))
