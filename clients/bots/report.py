"""The report of a bot run: one JSON-ready dict built from the merged measurements."""

from __future__ import annotations

from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from clients.bots.metrics import CLIENT_TOTALS, Histogram, Recorder

if TYPE_CHECKING:
    from clients.bots.config import RunConfig
    from clients.bots.watch import Watch

HEADLINE = ("fanout", "op_fanout", "ack", "join", "resume", "loop_lag")


def build_report(
    config: RunConfig,
    metrics: Recorder,
    results: list[dict],
    stats: dict | None,
    watch: Watch,
    server_pid: int | None,
    wall: float,
) -> dict:
    """The run's report: one JSON-ready dict.

    Latencies (``*_ms``: count, p50, p90, p99, p999, max, min, mean, in ms): ``fanout_ms``
    (ephemeral frames, sender's send to each other bot's receive), ``op_fanout_ms`` (durable
    ops, the same), ``ack_ms``, ``join_ms``, ``resume_ms``, ``loop_lag_ms`` (how late the
    bots' event loop ran; high values mean the bots, not the server, added latency), and any
    other recorded histogram (``slow_fanout_ms``, the slices scenario's ``slice_image_ms``:
    a plane's move to its image at each bot, with ``slices``: moves, images, largest image).
    ``bot_timeline`` has, per bot process, the worst loop lag of each second of the load phase
    and its collector pauses (``[s, generation, ms]``), and ``bot_cpu_timeline`` the bot
    processes' CPU over the load phase (``[s, %]``), to place an outlier in time. ``phases``
    holds the histograms recorded per scenario phase. ``converged`` is True when every bot's
    scene hash equals the server's (None against a relay); ``passed`` is False when it is
    not, or when a bot saw a gap, a duplicate or an unexpected error, when a reconnect-storm
    bot did not resume, or when an abuse probe got the wrong answer; ``failures`` says which.
    """
    total = {
        key: sum(r[key] for r in results)
        for key in ("bots", "duplicates", "ops_computed", *CLIENT_TOTALS)
    }
    report: dict[str, Any] = {
        "scenario": config.scenario,
        "target": config.target,
        "url": config.url,
        "clients": config.clients,
        "sessions": config.sessions,
        "bots_joined": total["bots"],
        "duration_s": config.duration,
        "wall_s": round(wall, 2),
        "procs": config.procs,
        "seed": config.seed,
        "options": asdict(config.options),
    }
    phases: dict[str, dict] = {}
    for name, hist in sorted(metrics.histograms.items()):
        base, _, phase = name.partition("@")
        if phase:
            phases.setdefault(phase, {})[f"{base}_ms"] = hist.summary()
        else:
            report[f"{name}_ms"] = hist.summary()
    for name in HEADLINE:
        report.setdefault(f"{name}_ms", Histogram().summary())
    report["phases"] = phases
    report["errors"] = sum(metrics.errors.values())
    report["errors_by_code"] = dict(sorted(metrics.errors.items()))
    report["gaps"] = total["gaps"]
    report["duplicates"] = total["duplicates"]
    report["messages"] = {
        "eph_sent": metrics.counters.get("eph_sent", 0),
        "eph_skipped": metrics.counters.get("eph_skipped", 0),
        "ops_sent": metrics.counters.get("ops_sent", 0),
        "drag_frames_late": metrics.counters.get("drag_frames_late", 0),
        "frames_in": total["frames_in"],
        "eph_received": total["eph_received"],
        "ops_applied": total["ops_applied"],
        "ops_computed": total["ops_computed"],
        "snapshots": total["snapshots"],
        "reconnects": total["reconnects"],
    }
    connections = (stats or {}).get("connections", [])
    report["bytes"] = {
        "bots_in": total["bytes_in"],
        "server_out": sum(c["bytes_out"] for c in connections) if stats else None,
    }
    # One timeline per bot process: the worst loop lag of each second, the collector's pauses;
    # and the bot processes' CPU (% of a core) over each sampling interval of the load phase.
    report["bot_timeline"] = [r["timeline"] for r in results]
    report["bot_cpu_timeline"] = _cpu_timeline(watch)
    report["server_pid"] = server_pid
    server = watch.server.summary(watch.load_start, watch.load_end) if watch.server else None
    bots = watch.bots.summary(watch.load_start, watch.load_end)
    report["server_cpu"] = server.to_dict() if server else None
    report["bot_cpu"] = bots.to_dict() if bots else None
    lag = metrics.histograms.get("loop_lag")
    lag_p99 = lag.percentile(99.0) if lag is not None and lag.count else None
    report["bots_saturated"] = bool(
        (bots is not None and bots.mean >= 90.0) or (lag_p99 is not None and lag_p99 > 20.0)
    )
    failures: list[str] = []
    sessions: dict[str, dict] = {}
    for r in results:
        sessions.update(r["sessions"])
    if config.target == "server":
        converged = {}
        for r in results:
            converged.update(r["converged"])
        report["converged"] = bool(converged) and all(c["converged"] for c in converged.values())
        for session, c in sorted(converged.items()):
            if not c["converged"]:
                failures.append(
                    f"session {session}: diverged {c['diverged'][:5]}, lagging {c['lagging'][:5]}"
                )
    else:
        report["converged"] = None
    if total["bots"] < config.clients:
        failures.append(f"only {total['bots']} of {config.clients} bots joined")
    offline = [p for r in results for p in r["offline"]]
    if offline:
        failures.append(f"{len(offline)} bots were not connected at the end: {offline[:5]}")
    if total["gaps"]:
        failures.append(f"bots saw {total['gaps']} gaps in the op stream")
    if total["duplicates"]:
        failures.append(f"bots applied {total['duplicates']} ops twice (exactly-once broken)")
    if report["errors"]:
        failures.append(f"{report['errors']} unexpected errors: {report['errors_by_code']}")
    _scenario_sections(report, sessions, connections, converged_seconds(results), failures)
    report["failures"] = failures
    report["passed"] = not failures
    return report


def _cpu_timeline(watch: Watch) -> list[list]:
    """[[s into the load phase, CPU % of one core, minor faults, major faults], ...] of the bot
    processes, one per sampling interval (faults None when unknown). A saturated interval with
    an unchanged load points at the host or the kernel (e.g. page reclaim), not the server."""
    if watch.load_start is None:
        return []
    end = watch.load_end if watch.load_end is not None else float("inf")
    samples, faults = watch.bots.samples, watch.bots.faults
    out = []
    for i in range(1, len(samples)):
        (t0, c0), (t1, c1) = samples[i - 1], samples[i]
        if t0 >= watch.load_start and t1 <= end and t1 > t0:
            f0, f1 = faults[i - 1], faults[i]
            minor, major = (
                (None, None) if f0 is None or f1 is None else (f1[0] - f0[0], f1[1] - f0[1])
            )
            out.append(
                [
                    round(t1 - watch.load_start, 1),
                    round(100 * (c1 - c0) / (t1 - t0), 1),
                    minor,
                    major,
                ]
            )
    return out


def converged_seconds(results: list[dict]) -> dict[str, float]:
    """participant -> seconds it took to converge at the end (keys are session/participant)."""
    out: dict[str, float] = {}
    for r in results:
        for session, c in r["converged"].items():
            for participant, seconds in (c.get("seconds") or {}).items():
                out[f"{session}/{participant}"] = seconds
    return out


def _scenario_sections(
    report: dict, sessions: dict[str, dict], connections: list[dict], seconds: dict, failures: list
) -> None:
    storms = [s["storm"] for s in sessions.values() if "storm" in s]
    if storms:
        storm = {k: sum(s[k] for s in storms) for k in storms[0]}
        report["storm"] = storm
        if storm["resumed"] < storm["bots"]:
            failures.append(f"only {storm['resumed']} of {storm['bots']} bots resumed")
    sliced = [s["slices"] for s in sessions.values() if "slices" in s]
    if sliced:
        total = {k: sum(s[k] for s in sliced) for k in ("moves", "images")}
        total["image_bytes"] = max(s["image_bytes"] for s in sliced)
        report["slices"] = total
        if total["moves"] and not total["images"]:
            failures.append(f"{total['moves']} slice moves, and no image arrived")
    taught = [s["lesson"] for s in sessions.values() if "lesson" in s]
    if taught:
        report["lesson"] = {"steps": sum(s["steps"] for s in taught), "sessions": len(taught)}
        if not report["lesson"]["steps"]:
            failures.append("the lesson scenario's presenter took no step")
    moved = [s["motion"] for s in sessions.values() if "motion" in s]
    if moved:
        counts = ("seeks", "pauses", "plays", "rates", "poses")
        report["motion"] = {k: sum(s[k] for s in moved) for k in counts}
        report["motion"].update(duration=max(s["duration"] for s in moved), sessions=len(moved))
        if not report["motion"]["seeks"]:
            failures.append("the motion scenario's presenter made no seek")
    for session, s in sorted(sessions.items()):
        if "abuse" in s:
            report["abuse"] = s["abuse"]
            failures.extend(
                f"abuse probe {p['probe']!r}: expected {p['expected']}, got {p['got']}"
                for p in s["abuse"]["probes"]
                if not p["ok"]
            )
        if "slow_reader" in s:
            info = dict(s["slow_reader"])
            client = info.pop("client", None)
            conn = next((c for c in connections if c.get("client") == client), None)
            if conn is not None:  # the connection's whole life, at the end of the run
                info["queue_peak"] = max(info.get("queue_peak", 0), conn["peak_queued_bytes"])
                info["resyncs"] = conn["resyncs"]
                info["eph_dropped"] = conn["eph_dropped"]
            participant = client.partition(".")[0] if client else None
            info["catchup_s"] = seconds.get(f"{session}/{participant}")
            phases = report["phases"]
            for metric in ("fanout", "op_fanout"):
                clear = phases.get("clear", {}).get(f"{metric}_ms", {}).get("p99")
                slow = phases.get("slow", {}).get(f"{metric}_ms", {}).get("p99")
                info[f"others_{metric}_p99_ms"] = [clear, slow]
                if clear and slow:
                    info[f"others_{metric}_p99_change_pct"] = round(100 * (slow / clear - 1), 1)
            report["slow_reader"] = info
        for name in ("behaviour_failures",):
            if name in s:
                failures.extend(f"session {session}: {x}" for x in s[name][:5])
