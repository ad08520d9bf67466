"""One bot run's configuration: :class:`RunConfig`, checked when built, and :class:`RunError`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from clients.bots.options import Options
from clients.bots.scenarios import SCENARIOS

TARGETS = ("server", "relay")


class RunError(Exception):
    """The run could not be set up (bad arguments, unreachable server, refused token)."""


@dataclass(frozen=True)
class RunConfig:
    """One bot run.

    url: server base URL (``http://127.0.0.1:8765``).
    scenario: a name in :data:`SCENARIOS`.
    clients: bots in total, spread over ``sessions`` sessions (the first get one more when
        ``clients`` is not a multiple).
    duration: seconds of the load phase (joining comes before it).
    data_dir: the server's data dir, to mint tokens and create sessions locally; or
    token: an admin token (any number of sessions) or a session's host token (that session).
    target: ``server``, or ``relay`` for bench/relay.py (no scene: no setup, no statistics and
        no convergence check).
    procs: bot processes (sessions are split between them).
    server_pid: a local server process to read CPU from when the server has no stats endpoint
        (the relay); a real server tells its pid through GET /api/stats.
    """

    url: str
    scenario: str
    clients: int
    duration: float
    sessions: int = 1
    data_dir: Path | None = None
    token: str | None = None
    target: str = "server"
    options: Options = field(default_factory=Options)
    seed: int = 0
    procs: int = 1
    server_pid: int | None = None

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise RunError(f"scenario={self.scenario!r} is not one of {', '.join(SCENARIOS)}")
        if self.clients < 1:
            raise RunError(f"clients={self.clients} must be >= 1")
        if not 1 <= self.sessions <= self.clients:
            raise RunError(f"sessions={self.sessions} must be in 1..clients={self.clients}")
        if self.duration <= 0:
            raise RunError(f"duration={self.duration} must be positive")
        if self.target not in TARGETS:
            raise RunError(f"target={self.target!r} is not one of {', '.join(TARGETS)}")
        if (self.data_dir is None) == (self.token is None):
            raise RunError("pass exactly one of data_dir (mint tokens locally) or token")
        if not 1 <= self.procs <= self.sessions:
            raise RunError(f"procs={self.procs} must be in 1..sessions={self.sessions}")
        parts = urlsplit(self.url)
        if parts.scheme not in ("http", "https") or parts.hostname is None:
            raise RunError(f"url={self.url!r} is not an http(s) URL with a host")
