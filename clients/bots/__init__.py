"""Scripted bot clients and load testing (``lattice bots``).

A scenario is a short async function of a :class:`SessionRun` (see :mod:`clients.bots.scenarios`);
:func:`clients.bots.runner.run` provisions sessions, runs a scenario in each, checks that every
bot's scene hash equals the server's and returns the report and histograms
(:mod:`clients.bots.metrics`).
"""

from clients.bots.bot import Bot, Options, SessionRun, options_for
from clients.bots.metrics import CLOCK, Histogram, Recorder
from clients.bots.runner import RunConfig, RunError, RunOutcome, run
from clients.bots.scenarios import SCENARIOS

__all__ = [
    "CLOCK",
    "SCENARIOS",
    "Bot",
    "Histogram",
    "Options",
    "Recorder",
    "RunConfig",
    "RunError",
    "RunOutcome",
    "SessionRun",
    "options_for",
    "run",
]
