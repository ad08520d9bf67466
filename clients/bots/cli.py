"""``lattice bots``: run scripted bot clients against a session server (registered in
pyproject.toml's ``lattice.commands`` entry points).

    lattice bots URL --data DIR --scenario NAME --clients N [--sessions M] --duration S
                     [--json] [--plot out.png] [--token T]

Tokens are minted from the server's data dir (as ``lattice token`` does), or through the HTTP
API with ``--token`` (an admin token, or a session's host token). A progress line is kept on
stderr. Exit status: 0 when the run passed, 1 when it failed (a bot's scene hash differs from
the server's, a gap or duplicate, an unexpected error, a bot that did not resume, an abuse
probe with the wrong answer; each is printed), 2 when it could not run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from clients.bots.config import TARGETS, RunConfig, RunError
from clients.bots.options import options_for
from clients.bots.runner import run
from clients.bots.scenarios import SCENARIOS

_OPTION_FLAGS = (
    ("--drag-hz", float, "drag frames per second of each dragging bot (default 30)"),
    ("--draggers", int, "bots dragging a node: the presenter, then editors (default 1)"),
    ("--editors", int, "bots with the editor role, annotating and chatting (default 3)"),
    ("--editor-period", float, "mean seconds between an editor's durable ops (default 2)"),
    ("--sculptors", int, "editors sending large lattice edits (default 0; slow-reader: 1)"),
    ("--sculpt-hz", float, "lattice edits per second of a sculptor (default 10; slow-reader: 20)"),
    ("--slow-rate", float, "bytes/s of the slow reader's link (default 10000)"),
    ("--slow-at", float, "fraction of the load when the slow link slows (default 0.25)"),
    ("--slow-until", float, "fraction of the load when the slow link recovers (default 0.75)"),
    ("--phase-warmup", float, "seconds the slow reader's first @clear window leaves out (def. 2)"),
    ("--join-concurrency", int, "joins in flight at once (default 50)"),
    ("--settle-timeout", float, "seconds to wait for acks and convergence (default 30)"),
    ("--catchup-timeout", float, "extra seconds the slow reader gets to converge (default 60)"),
    ("--slice-hz", float, "slice moves per second of the slices scenario's presenter (def. 4)"),
    ("--slice-pixels", int, "in-plane samples of the slices scenario's volume (default 256)"),
    ("--lesson-hz", float, "steps per second of the lesson scenario's presenter (default 2)"),
    ("--motion-hz", float, "transport changes per second of the motion scenario (default 2)"),
    ("--track-file", str, "TRACK.json the motion scenario plays (default: the run's jaw track)"),
)


def add_bots(parser: argparse.ArgumentParser) -> None:
    """run scripted bot clients against a server (load test)"""
    parser.add_argument(
        "url",
        metavar="URL",
        nargs="+",
        help="server base URL, e.g. http://127.0.0.1:8765; several processes of one server "
        "(--store redis://...): bots are spread over them",
    )
    auth = parser.add_mutually_exclusive_group(required=True)
    auth.add_argument("--data", type=Path, help="the server's data dir (mints tokens locally)")
    auth.add_argument("--token", help="an admin token, or a host token of one session")
    parser.add_argument("--scenario", required=True, choices=sorted(SCENARIOS))
    parser.add_argument("--clients", type=int, required=True, help="bots in total")
    parser.add_argument("--sessions", type=int, default=1, help="sessions to spread them over")
    parser.add_argument("--duration", type=float, required=True, help="seconds of load")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--plot", type=Path, help="write PNG histograms to this file")
    parser.add_argument("--procs", type=int, default=1, help="bot processes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every bot's choices")
    parser.add_argument(
        "--target",
        choices=TARGETS,
        default="server",
        help="relay: bench/relay.py, the minimal broadcast relay (no setup, no convergence)",
    )
    parser.add_argument(
        "--server-pid", type=int, help="pid of a local server without /api/stats (CPU from /proc)"
    )
    for flag, kind, help_text in _OPTION_FLAGS:
        parser.add_argument(flag, type=kind, help=help_text)
    parser.set_defaults(func=run_bots)


def run_bots(args: argparse.Namespace) -> int:
    try:
        options = options_for(
            args.scenario,
            **{
                f[2:].replace("-", "_"): getattr(args, f[2:].replace("-", "_"))
                for f, _, _ in _OPTION_FLAGS
            },
        )
        config = RunConfig(
            url=args.url[0],
            also=tuple(args.url[1:]),
            scenario=args.scenario,
            clients=args.clients,
            duration=args.duration,
            sessions=args.sessions,
            data_dir=args.data,
            token=args.token,
            target=args.target,
            options=options,
            seed=args.seed,
            procs=args.procs,
            server_pid=args.server_pid,
        )
    except (RunError, ValueError) as exc:
        print(f"lattice bots: error: {exc}", file=sys.stderr)
        return 2
    line = ProgressLine(sys.stderr, config)
    try:
        outcome = asyncio.run(run(config, progress=line.update))
    except RunError as exc:
        line.clear()
        print(f"lattice bots: error: {exc}", file=sys.stderr)
        return 2
    line.clear()
    report = outcome.report
    if args.plot is not None:
        from clients.bots.plot import plot_runs

        title = f"{config.scenario}: {config.clients} clients, {config.sessions} session(s)"
        plot_runs({config.target: outcome.metrics}, args.plot, title)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
    if not report["passed"]:
        for failure in report["failures"]:
            print(f"lattice bots: FAILED: {failure}", file=sys.stderr)
        return 1
    return 0


class ProgressLine:
    """The live status line on stderr: rewritten in place on a terminal, else every 5 s."""

    def __init__(self, stream, config: RunConfig) -> None:
        self.stream = stream
        self.config = config
        self.tty = stream.isatty()
        self._last = -1e9
        self._width = 0

    def update(self, status: dict) -> None:
        if not self.tty and status["elapsed"] - self._last < 5.0:
            return
        self._last = status["elapsed"]
        text = self.format(status)
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def format(self, s: dict) -> str:
        c = self.config
        load = (
            ""
            if s["load_elapsed"] is None
            else f" {min(s['load_elapsed'], c.duration):5.1f}/{c.duration:g} s"
        )
        parts = [
            f"bots {c.scenario} [{s['phase']}{load}]",
            f"joined {s['joined']}/{c.clients} online {s['online']}",
            f"fan-out p99 {_ms(s['fanout_p99'])} (n={s['fanout_count']})",
            f"ack p99 {_ms(s['ack_p99'])}",
            f"errors {s['errors']}",
            f"cpu server {_pct(s['server_cpu'])} bots {_pct(s['bots_cpu'])}",
        ]
        return " | ".join(parts)

    def clear(self) -> None:
        if self.tty and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f} ms"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}%"


def format_report(r: dict) -> str:
    """A short human-readable summary of a report."""
    lines = [
        f"{r['scenario']} against {r['target']} {r['url']}: {r['bots_joined']}/{r['clients']} bots "
        f"in {r['sessions']} session(s), {r['duration_s']:g} s load, {r['wall_s']:g} s wall",
        "",
        f"{'latency (ms)':<16}{'count':>9}{'p50':>9}{'p90':>9}{'p99':>9}{'p99.9':>9}{'max':>9}",
    ]
    for key in sorted(k for k in r if k.endswith("_ms")):
        h = r[key]
        if not h["count"]:
            continue
        cells = "".join(f"{_cell(h[q]):>9}" for q in ("p50", "p90", "p99", "p999", "max"))
        lines.append(f"{key[:-3]:<16}{h['count']:>9}{cells}")
    for phase, hists in sorted(r["phases"].items()):
        for key, h in sorted(hists.items()):
            if h["count"]:
                cells = "".join(f"{_cell(h[q]):>9}" for q in ("p50", "p90", "p99", "p999", "max"))
                lines.append(f"{(key[:-3] + '@' + phase)[:16]:<16}{h['count']:>9}{cells}")
    saturated = " (bots saturated: latencies include bot-side delay)" if r["bots_saturated"] else ""
    lines += [
        "",
        f"server cpu: {_cpu(r['server_cpu'])} | bots cpu: {_cpu(r['bot_cpu'])}{saturated}",
        f"messages: {r['messages']}",
        f"bytes: {r['bytes']} | errors: {r['errors']} {r['errors_by_code'] or ''}"
        f"| gaps {r['gaps']} | duplicates {r['duplicates']}",
    ]
    for section in ("storm", "slow_reader"):
        if section in r:
            lines.append(f"{section}: {r[section]}")
    if "abuse" in r:
        probes = r["abuse"]["probes"]
        good = sum(p["ok"] for p in probes)
        lines.append(f"abuse: {good}/{len(probes)} probes answered as documented")
    converged = {True: "yes", False: "NO", None: "not checked (relay)"}[r["converged"]]
    lines.append(f"converged: {converged} | passed: {'yes' if r['passed'] else 'NO'}")
    return "\n".join(lines)


def _cpu(cpu: dict | None) -> str:
    return "n/a" if cpu is None else f"{cpu['mean_pct']}% mean, {cpu['peak_pct']}% peak"


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"
