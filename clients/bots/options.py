"""The knobs of the scenarios: :class:`Options`, and the defaults that differ per scenario."""

from __future__ import annotations

from dataclasses import dataclass

# Option defaults that differ per scenario (the slow reader needs a stream it cannot keep up
# with); an explicit option always wins.
SCENARIO_DEFAULTS: dict[str, dict] = {
    "slow-reader": {"sculptors": 1, "sculpt_hz": 20.0, "phase_warmup": 2.0}
}


@dataclass(frozen=True)
class Options:
    """Knobs of the scenarios (every scenario reads the ones it needs).

    drag_hz: drag frames per second of each dragging bot.
    draggers: bots that drag a node (bot 0 is the presenter, the others editors).
    editors: bots with the editor role (annotating and chatting); draggers come first.
    editor_period: mean seconds between two durable ops of an annotating editor.
    sculptors: editors that send large lattice edits (``sculpt_vertices`` control vertices at
        ``sculpt_hz``), the stream a slow reader cannot keep up with.
    slow_rate: bytes per second of the slow reader's link.
    slow_at, slow_until: fractions of the load phase between which the slow reader's link is
        slow (it reads at full speed before and after).
    phase_warmup: seconds at the start of the load phase that the slow reader's ``@clear``
        phase leaves out (every behaviour starts at once then; at most half of that window).
    join_concurrency: joins in flight at once (join-storm ignores it: everyone at once).
    storm_at: fraction of the load phase at which reconnect-storm cuts every connection.
    settle_timeout: seconds to wait at the end for acks and for every mirror to catch up.
    catchup_timeout: extra seconds the slow reader gets to converge at the end.
    slice_hz: slice-plane moves per second of the slices scenario's presenter (every tenth
        one a window change).
    slice_pixels: in-plane samples of that scenario's volume (the head phantom, square slices).
    lesson_hz: steps per second of the lesson scenario's presenter.
    motion_hz: transport changes per second of the motion scenario's presenter.
    track_file: the track the motion scenario plays (a TRACK.json of ``lattice track import``;
        None: the run's jaw track).
    """

    drag_hz: float = 30.0
    draggers: int = 1
    editors: int = 3
    editor_period: float = 2.0
    sculptors: int = 0
    sculpt_hz: float = 10.0
    sculpt_vertices: int = 150
    slow_rate: float = 10_000.0
    slow_at: float = 0.25
    slow_until: float = 0.75
    phase_warmup: float = 0.0
    join_concurrency: int = 50
    storm_at: float = 1 / 3
    settle_timeout: float = 30.0
    catchup_timeout: float = 60.0
    slice_hz: float = 4.0
    slice_pixels: int = 256
    lesson_hz: float = 2.0
    motion_hz: float = 2.0
    track_file: str | None = None

    def __post_init__(self) -> None:
        checks = (
            ("drag_hz", self.drag_hz > 0),
            ("draggers", self.draggers >= 0),
            ("editors", self.editors >= 0),
            ("editor_period", self.editor_period > 0),
            ("sculptors", self.sculptors >= 0),
            ("sculpt_hz", self.sculpt_hz > 0),
            ("sculpt_vertices", self.sculpt_vertices >= 1),
            ("slow_rate", self.slow_rate > 0),
            ("slow_at", 0 <= self.slow_at < 1),
            ("slow_until", self.slow_at < self.slow_until <= 1),
            ("phase_warmup", self.phase_warmup >= 0),
            ("join_concurrency", self.join_concurrency >= 1),
            ("storm_at", 0 < self.storm_at < 1),
            ("settle_timeout", self.settle_timeout > 0),
            ("catchup_timeout", self.catchup_timeout > 0),
            ("slice_hz", self.slice_hz > 0),
            ("slice_pixels", 8 <= self.slice_pixels <= 1024),
            ("lesson_hz", self.lesson_hz > 0),
            ("motion_hz", self.motion_hz > 0),
        )
        for name, ok in checks:
            if not ok:
                raise ValueError(f"{name}={getattr(self, name)!r} is out of range")


def options_for(scenario: str, **given: object) -> Options:
    """Options for ``scenario``: its defaults (:data:`SCENARIO_DEFAULTS`), then ``given``
    (None values are ignored, so unset command-line flags keep the defaults)."""
    values = dict(SCENARIO_DEFAULTS.get(scenario, {}))
    values.update({k: v for k, v in given.items() if v is not None})
    return Options(**values)
