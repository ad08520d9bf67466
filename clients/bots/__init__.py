"""Scripted bot clients and load testing (``lattice bots``).

A scenario is a short async function of a :class:`SessionRun` (see :mod:`clients.bots.scenarios`);
:func:`clients.bots.runner.run` provisions sessions, runs a scenario in each, checks that every
bot's scene hash equals the server's and returns the report and histograms
(:mod:`clients.bots.metrics`).
"""

from clients.bots.bot import Bot, SessionRun
from clients.bots.config import RunConfig, RunError
from clients.bots.metrics import CLOCK, Histogram, Recorder
from clients.bots.options import Options, options_for
from clients.bots.runner import RunOutcome, run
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
