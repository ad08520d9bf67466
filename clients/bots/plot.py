"""PNG histograms of a bot run (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clients.bots.metrics import Histogram, Recorder

PANELS = (
    ("fanout", "fan-out, ephemeral (drag) frames"),
    ("op_fanout", "fan-out, durable ops"),
    ("ack", "ack"),
    ("join", "join (to snapshot applied)"),
    ("resume", "resume after the cut"),
    ("slow_fanout", "fan-out at the slow reader"),
)


def plot_runs(runs: dict[str, Recorder], path: str | Path, title: str) -> Path:
    """One panel per latency that any run recorded (log-scaled ms on x, share of samples on
    y), every run overlaid, with its p50 and p99 marked. Returns the path written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        (name, label)
        for name, label in PANELS
        if any(
            r.histograms.get(name) is not None and r.histograms[name].count for r in runs.values()
        )
    ]
    if not panels:
        raise ValueError("nothing to plot: the run recorded no latency")
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.6 * len(panels)), squeeze=False)
    for ax, (name, label) in zip(axes[:, 0], panels, strict=True):
        for k, (run_label, rec) in enumerate(runs.items()):
            hist = rec.histograms.get(name)
            if hist is None or not hist.count:
                continue
            _draw(ax, hist, f"C{k}", run_label)
        ax.set_xscale("log")
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("ms")
        ax.set_ylabel("share of samples")
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw(ax, hist: Histogram, color: str, label: str) -> None:
    lows, counts = hist.buckets()
    # Regroup the fine buckets into ~60 log-spaced bins so the shape is readable.
    lo = max(lows.min(), 1e-3)
    hi = max(lows.max() * 1.01, lo * 1.1)
    edges = np.geomspace(lo, hi, 60)
    share, _ = np.histogram(np.clip(lows, lo, hi), bins=edges, weights=counts / hist.count)
    ax.stairs(share, edges, color=color, label=label)
    summary = hist.summary()
    for key, style in (("p50", ":"), ("p99", "--")):
        ax.axvline(summary[key], color=color, linestyle=style, linewidth=1)
    ax.text(
        summary["p99"],
        ax.get_ylim()[1] * 0.9,
        f" p99 {summary['p99']:.2f}",
        color=color,
        fontsize=7,
    )
