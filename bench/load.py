"""Load test: bots against the session server and against a minimal relay, on two cores.

    .venv/bin/python bench/load.py [--quick] [--only NAME ...] [--out DIR] [--procs P]

The server (``python -m session serve``, default limits) runs pinned to core 0 with
``taskset -c 0``; this process, which runs every bot, pins itself to core 1. Each row starts
a fresh server with a fresh data dir, runs one scenario of ``clients/bots`` (the same code as
``lattice bots``), then does the same against bench/relay.py on core 0: the same frames with no
scene, no log and no queues, the floor. Fan-out latency is the sender's send to each other
bot's receive on one monotonic clock (same host, loopback only).

Rows (issue 8 targets):
- conf-50: 50 clients, 5 dragging at 30 Hz (the presenter and 4 editors), editors annotating
  and chatting: p99 fan-out <= 20 ms;
- room-200: 200 clients in one session (conference: 1 dragger at 30 Hz, 3 editors): <= 50 ms;
- rooms-1000: 1,000 clients over 50 sessions (the same conference in each): <= 50 ms;
  rooms-1000-10hz is the same with drags at 10 Hz, which one bot core can keep up with;
- storm-500: reconnect storm, 500 clients in 10 sessions all cut at once: all resumed within
  10 s, no gaps, no duplicates, converged;
- slow-50: a 50-client session where one client's link reads 10 KB/s through the middle half
  of the load: the others' p99 moves by <= 10 %, its memory at the server stays bounded, it
  catches up when its link recovers and converges.

How slow-50 compares the others' p99 with and without the slow reader: within one run, the
same 49 bots under the same load (the conference plus a sculptor streaming large lattice
edits), in three windows of the load, clear, slow, clear: ``@clear`` from 2 s (leaving out
the start, when every behaviour starts at once) to a quarter and from three quarters to the end
(the slow reader reads at full speed), ``@slow`` in between (its link reads 10 KB/s, its send
queue at the server fills, is dropped and it is moved to resync). With the slow window in the
middle, a host that drifts over the run (this machine's CPU per frame varies by 20 % from one
run to the next) weighs on both sides alike; two sequential halves put all the drift on one
side. 60 s of load, so each side holds about 850 drag frames, 42,000 samples: a
p99 over one frame's 49 receivers moves in steps of 49 samples, and shorter phases let a
single slow second decide it. The slow reader and its throttling proxy run in a process of
their own at SCHED_IDLE priority on the bot core (clients/bots/isolated.py): what its client
does (the backlog it reads when the link recovers) never delays the others' receive time
stamps, and the CPU it used is reported; frames it sends itself (a pointer a second, stamped
in that idle process) are kept apart (``from_slow_fanout``). What it costs the server (its
queue, the resync snapshot built on the server's loop) is on the server's core and stays in
the others' latency. The report's ``bot_timeline`` and ``bot_cpu_timeline`` (the bot loop's
worst lag, collector pauses and bot CPU per second) tell where an outlier came from: a second
where the bot core did the same work at twice its usual CPU is the host, not the server.

Prints one table per row pair, the ratio of our p99 to the relay's, and writes PNG histograms
(server and relay overlaid) to --out. Bot-side CPU and event-loop lag are reported: when the
bot process saturates its core, latencies include bot-side delay, and the table says so.
The machine's load average is printed too: other processes on these cores skew every number.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.bots import RunConfig, options_for, run  # noqa: E402
from clients.bots.part import raise_fd_limit  # noqa: E402
from clients.bots.plot import plot_runs  # noqa: E402

SERVER_CORE, BOT_CORE = 0, 1


@dataclass(frozen=True)
class Row:
    name: str
    scenario: str
    clients: int
    sessions: int
    duration: float
    goal: str
    options: dict = field(default_factory=dict)


ROWS = (
    Row("conf-50", "conference", 50, 1, 20.0, "fan-out p99 <= 20 ms", {"draggers": 5}),
    Row("room-200", "conference", 200, 1, 20.0, "fan-out p99 <= 50 ms"),
    Row("rooms-1000", "conference", 1000, 50, 20.0, "fan-out p99 <= 50 ms"),
    # The same at 10 Hz: 30 Hz in 50 rooms is 28,500 frames/s into one bot process, which keeps
    # one core of Python bots busy; this row shows the server when the bots have headroom.
    Row("rooms-1000-10hz", "conference", 1000, 50, 20.0, "fan-out p99 <= 50 ms", {"drag_hz": 10.0}),
    Row("storm-500", "reconnect-storm", 500, 10, 20.0, "all resumed <= 10 s, no gaps/dups"),
    Row("slow-50", "slow-reader", 50, 1, 60.0, "others' p99 +<= 10 %, bounded, converges"),
)
QUICK = {
    "conf-50": 20,
    "room-200": 60,
    "rooms-1000": 200,
    "rooms-1000-10hz": 200,
    "storm-500": 100,
    "slow-50": 20,
}


def _spawn(argv: list[str], log: Path) -> tuple[subprocess.Popen, str]:
    """Start a server on core 0 and return it with the URL it prints."""
    proc = subprocess.Popen(
        ["taskset", "-c", str(SERVER_CORE), *argv],
        stdout=subprocess.PIPE,
        stderr=log.open("wb"),
        cwd=str(ROOT),
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "listening on " not in line:
        proc.kill()
        raise RuntimeError(f"{argv[1:3]} did not start: {line!r} (see {log})")
    return proc, line.split("listening on ")[1].split()[0]


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


async def run_row(row: Row, clients: int, duration: float, out: Path, procs: int) -> dict:
    options = options_for(row.scenario, **row.options)
    results = {}
    for target in ("server", "relay"):
        data = Path(tempfile.mkdtemp(prefix=f"load-{row.name}-{target}-"))
        log = out / f"{row.name}-{target}.log"
        if target == "server":
            argv = [sys.executable, "-m", "session", "serve", "--port", "0", "--data", str(data)]
        else:
            argv = [sys.executable, "bench/relay.py", "--port", "0"]
            argv += ["--nodes", str(max(1, options.draggers))]
        proc, url = _spawn(argv, log)
        load_before = os.getloadavg()[0]
        try:
            config = RunConfig(
                url=url,
                scenario=row.scenario,
                clients=clients,
                duration=duration,
                sessions=min(row.sessions, clients),
                data_dir=data,
                target=target,
                options=options,
                procs=min(procs, row.sessions),
                server_pid=proc.pid,
            )
            outcome = await run(config, progress=_progress(row.name, target))
        finally:
            _stop(proc)
        if sys.stderr.isatty():
            print(" " * 100, end="\r", file=sys.stderr)
        report = outcome.report
        report["loadavg"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
        results[target] = outcome
        (out / f"{row.name}-{target}.json").write_text(json.dumps(report, indent=1))
    title = (
        f"{row.name}: {row.scenario}, {clients} clients, {min(row.sessions, clients)} session(s)"
    )
    plot_runs(
        {"lattice server": results["server"].metrics, "relay floor": results["relay"].metrics},
        out / f"{row.name}.png",
        title,
    )
    return {t: o.report for t, o in results.items()}


def _progress(name: str, target: str):
    def show(s: dict) -> None:
        if not sys.stderr.isatty():
            return
        p99 = "-" if s["fanout_p99"] is None else f"{s['fanout_p99']:.1f} ms"
        line = (
            f"{name} vs {target} [{s['phase']}] joined {s['joined']} online {s['online']} "
            f"fan-out p99 {p99} errors {s['errors']} "
            f"cpu server {_pct(s['server_cpu'])} bots {_pct(s['bots_cpu'])}"
        )
        print(line.ljust(100)[:100], end="\r", file=sys.stderr, flush=True)

    return show


def _pct(v) -> str:
    return "-" if v is None else f"{v:.0f}%"


def _ms(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def _cpu(c) -> str:
    if c is None:
        return "-"
    waited = "" if c.get("waited_pct") is None else f" (waited {c['waited_pct']:.0f})"
    return f"{c['mean_pct']:.0f}/{c['peak_pct']:.0f}{waited}"


def table(rows: list[tuple[Row, dict]]) -> str:
    head = (
        "| row | target | fan-out p50 / p99 / p99.9 / max (ms) | op fan-out p99 | ack p99 "
        "| join p99 | server CPU mean/peak % | bot CPU mean/peak %, loop lag p99 | converged |"
    )
    lines = [head, "|" + "---|" * 9]
    for row, reports in rows:
        for target, r in reports.items():
            f = r["fanout_ms"]
            lag = r["loop_lag_ms"]["p99"]
            sat = " **saturated**" if r["bots_saturated"] else ""
            lines.append(
                f"| {row.name} | {target} | {_ms(f['p50'])} / {_ms(f['p99'])} / {_ms(f['p999'])}"
                f" / {_ms(f['max'])} | {_ms(r['op_fanout_ms']['p99'])} | {_ms(r['ack_ms']['p99'])}"
                f" | {_ms(r['join_ms']['p99'])} | {_cpu(r['server_cpu'])} | {_cpu(r['bot_cpu'])}, "
                f"{_ms(lag)} ms{sat} | {r['converged']} |"
            )
    return "\n".join(lines)


def verdicts(rows: list[tuple[Row, dict]]) -> str:
    lines = [
        "| row | goal | measured | relay floor | ours / relay p99 | met |",
        "|---|---|---|---|---|---|",
    ]
    for row, reports in rows:
        ours, relay = reports["server"], reports["relay"]
        p99, floor = ours["fanout_ms"]["p99"], relay["fanout_ms"]["p99"]
        ratio = "-" if not p99 or not floor else f"{p99 / floor:.2f}"
        if row.scenario == "reconnect-storm":
            storm = ours.get("storm", {})
            worst = ours["resume_ms"]["max"]
            measured = (
                f"{storm.get('resumed')}/{storm.get('bots')} resumed ({storm.get('resume_mode')} "
                f"from the tail), resume p99 {_ms(ours['resume_ms']['p99'])} max {_ms(worst)} ms, "
                f"gaps {ours['gaps']}, dups {ours['duplicates']}"
            )
            met = (
                storm.get("resumed") == storm.get("bots")
                and worst is not None
                and worst <= 10_000
                and not ours["gaps"]
                and not ours["duplicates"]
                and ours["converged"]
            )
            floor_text = f"reconnect p99 {_ms(relay['resume_ms']['p99'])} ms (fresh join)"
        elif row.scenario == "slow-reader":
            s = ours.get("slow_reader", {})
            change = s.get("others_fanout_p99_change_pct")
            queue, sndbuf = s.get("queue_peak", 1 << 40), s.get("socket_send_buffer") or 0
            bound = queue + sndbuf + s.get("transport_peak", 0)
            measured = (
                f"others' p99 {s.get('others_fanout_p99_ms')} ms ({change:+.1f} %); "
                f"its memory at the server peaked at {s.get('memory_peak')} B (queue "
                f"{queue} B of {s.get('send_queue_limit')}, asyncio {s.get('transport_peak')} B, "
                f"kernel {s.get('kernel_peak')} B), within queue peak + SO_SNDBUF {sndbuf} B "
                f"(+ asyncio) = {bound} B; resyncs {s.get('resyncs')} (at {s.get('resync_at')} s), "
                f"caught up {s.get('recovered_s')} s after its link recovered; its own process "
                f"({s.get('process')}) "
                f"used {(s.get('process_cpu') or {}).get('mean_pct')} % of a core while throttled"
                if change is not None
                else str(s)
            )
            met = (
                change is not None
                and change <= 10.0
                and queue <= s.get("send_queue_limit", 0) + (256 << 10)
                and sndbuf > 0
                and s.get("kernel_peak", 1 << 40) <= sndbuf
                and s.get("memory_peak", 1 << 40) <= bound
                and s.get("recovered_s") is not None
                and ours["converged"]
            )
            rs = relay.get("slow_reader", {})
            floor_text = f"others' p99 {rs.get('others_fanout_p99_ms')} ms"
        else:
            limit = 20.0 if row.name == "conf-50" else 50.0
            if options_for(row.scenario, **row.options).drag_hz != 30.0:
                measured_hz = f" at {options_for(row.scenario, **row.options).drag_hz:g} Hz"
            else:
                measured_hz = ""
            measured = f"p99 {_ms(p99)} ms, p99.9 {_ms(ours['fanout_ms']['p999'])} ms{measured_hz}"
            met = p99 is not None and p99 <= limit and ours["converged"]
            floor_text = f"p99 {_ms(floor)} ms"
        waited = (ours.get("bot_cpu") or {}).get("waited_pct")
        if waited is not None and waited > 10.0:
            measured += f" (other processes held the bot core {waited:.0f} % of the time)"
        elif ours["bots_saturated"]:
            measured += " (bots saturated)"
        verdict = "yes" if met else "NO"
        lines.append(
            f"| {row.name} | {row.goal} | {measured} | {floor_text} | {ratio} | {verdict} |"
        )
    return "\n".join(lines)


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small, short runs (a smoke test)")
    parser.add_argument("--only", nargs="+", choices=[r.name for r in ROWS], help="rows to run")
    parser.add_argument("--duration", type=float, help="seconds of load per run (row default)")
    parser.add_argument("--out", type=Path, default=Path("out/load"), help="PNG and JSON dir")
    parser.add_argument("--procs", type=int, default=1, help="bot processes (all on core 1)")
    args = parser.parse_args()
    soft, hard = raise_fd_limit(8192)
    if hasattr(os, "sched_setaffinity") and os.cpu_count() and os.cpu_count() > BOT_CORE:
        os.sched_setaffinity(0, {BOT_CORE})
    args.out.mkdir(parents=True, exist_ok=True)
    print(
        f"python {sys.version.split()[0]}, {os.cpu_count()} cores: server and relay on core "
        f"{SERVER_CORE}, bots on core {BOT_CORE}; RLIMIT_NOFILE {soft}/{hard}; "
        f"load average {os.getloadavg()[0]:.2f}\n"
    )
    done = []
    for row in ROWS:
        if args.only and row.name not in args.only:
            continue
        clients = QUICK[row.name] if args.quick else row.clients
        duration = args.duration or (min(row.duration, 8.0) if args.quick else row.duration)
        reports = await run_row(row, clients, duration, args.out, args.procs)
        done.append((row, reports))
        r = reports["server"]
        print(
            f"{row.name}: {clients} clients, {duration:g} s; server passed={r['passed']} "
            f"{r['failures'] or ''} loadavg {r['loadavg']} / relay loadavg "
            f"{reports['relay']['loadavg']}",
            flush=True,
        )
    print("\n## Measured (ms; CPU in % of one core)\n")
    print(
        "(waited: % of the load phase the process was runnable while other processes held its "
        "core; that delay is in every latency measured there)\n"
    )
    print(table(done))
    print("\n## Against the targets, and the relay floor\n")
    print(verdicts(done))
    print(f"\nHistograms and full JSON reports: {args.out}/")


if __name__ == "__main__":
    asyncio.run(main())
