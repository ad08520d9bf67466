"""Slice-image benchmark: bytes and milliseconds per slice request, against the targets.

A server runs in this process on 127.0.0.1 with a temporary data dir; each volume is uploaded
over HTTP and parsed in its job, then slice images are requested as a client does:

- cold: a name (axis, index, window, level) nobody asked for yet: the server renders it (the
  window applied to the mapped samples, 8-bit grey PNG) and answers;
- cached: the same name again, answered from the server's memory;
- 304: a client that holds it revalidates with If-None-Match.

Milliseconds are wall time per request on loopback (median and worst of the rows' requests),
and ``render`` is the server's own work for a cold image, timed in the same process. The named
peer is Pillow's PNG encoder at its default level (adaptive filters, zlib 6) on the same
windowed pixels, measured in the same run; ``raw`` is what sending the samples would cost.

Volumes: the TCIA MR series in ../shared/data (3 slices of 512 x 512, skipped without it), the
CT head phantom at 512 x 512 x 64 (always), and the CT scene's headsq (64 x 64 x 93).
Targets: a 512 x 512 slice under 60 KB and under 30 ms on the server, cached under 2 ms.

    .venv/bin/python bench/slices.py [--repeat 10]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import aiohttp
import numpy as np

TARGET_BYTES = 60_000
TARGET_COLD_MS = 30.0
TARGET_CACHED_MS = 2.0
SHARED = Path(
    os.environ.get("LATTICE_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data"
)
ASSETS = Path(__file__).resolve().parents[1] / "scenes" / "assets"


def _volumes(folder: Path) -> list[tuple[str, Path, str, str]]:
    """(label, file, upload query, axis) of each volume the bench measures."""
    from lattice_core.volume import head_phantom, write_nrrd

    out = []
    tcia = SHARED / "volumes" / "tcia_cptac_sar_mr_3slices.zip"
    if tcia.is_file():
        out.append(("TCIA MR 512x512 (axial)", tcia, "format=zip", "axial"))
    else:
        print(f"(no {tcia}: the TCIA rows are skipped)", file=sys.stderr)
    phantom, _ = head_phantom((512, 512, 64), field_of_view=(240.0, 240.0, 240.0), seed=1)
    write_nrrd(folder / "phantom.nrrd", phantom)
    out.append(("CT phantom 512x512 (axial)", folder / "phantom.nrrd", "format=nrrd", "axial"))
    out.append(("headsq 64x93 (coronal)", ASSETS / "headsq.nrrd", "format=nrrd", "coronal"))
    return out


async def _get(http, url: str, headers: dict) -> tuple[float, int, bytes, dict]:
    started = time.perf_counter()
    async with http.get(url, headers=headers) as resp:
        body = await resp.read()
        return (time.perf_counter() - started) * 1e3, resp.status, body, resp.headers.copy()


def _pillow_png(pixels: np.ndarray) -> tuple[int, float]:
    from PIL import Image

    image = Image.fromarray(pixels)
    started = time.perf_counter()
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return len(buffer.getvalue()), (time.perf_counter() - started) * 1e3


async def measure(repeat: int) -> list[dict]:
    from lattice_core.volume.png import encode_grey_png
    from lattice_core.volume.slices import extract_slice
    from session.server import ServerConfig, start_server

    rows = []
    with tempfile.TemporaryDirectory() as folder:
        running = await start_server(ServerConfig(Path(folder) / "data"))
        server = running.server
        await server.create_session("bench")
        token = server.signer.mint("bench", "host")
        auth = {"Authorization": f"Bearer {token}"}
        async with aiohttp.ClientSession() as http:
            for label, path, query, axis in _volumes(Path(folder)):
                url = f"{running.url}/api/volumes?{query}&wait=1"
                async with http.post(url, data=io.BytesIO(path.read_bytes()), headers=auth) as resp:
                    info = await resp.json()
                    assert resp.status == 201, info
                sha = info["sha256"]
                count = info["shape"][
                    info["index_axes"][("axial", "coronal", "sagittal").index(axis)]
                ]
                window, level = info["window"]
                names = [(i % count, window * (1 + 0.01 * i), level) for i in range(repeat)]
                cold, cached, revalidated, renders, sizes, peers = [], [], [], [], [], []
                volume = server.volumes.open(sha)
                entry = server.volumes.entry(sha)
                index_axis = entry.index_axes[("axial", "coronal", "sagittal").index(axis)]
                for index, w, lv in names:
                    target = f"{running.url}/api/volumes/{sha}/slices/{axis}/{index}"
                    target += f"?window={w}&level={lv}"
                    ms, status, body, headers = await _get(http, target, auth)
                    assert status == 200
                    cold.append(ms)
                    sizes.append(len(body))
                    ms, _, _, _ = await _get(http, target, auth)
                    cached.append(ms)
                    ms, status, _, _ = await _get(
                        http, target, {**auth, "If-None-Match": headers["ETag"]}
                    )
                    assert status == 304
                    revalidated.append(ms)
                    started = time.perf_counter()
                    image = extract_slice(volume, axis=index_axis, index=index, window=(lv, w))
                    ours = encode_grey_png(image.pixels)
                    renders.append((time.perf_counter() - started) * 1e3)
                    assert len(ours) == len(body)
                    peers.append(_pillow_png(image.pixels))
                h, w_px = image.pixels.shape
                rows.append(
                    {
                        "volume": label,
                        "pixels": f"{w_px}x{h}",
                        "bytes": round(statistics.median(sizes)),
                        "peer_bytes": round(statistics.median(b for b, _ in peers)),
                        "raw8": w_px * h,
                        "raw_samples": w_px * h * np.dtype(entry.dtype).itemsize,
                        "render_ms": statistics.median(renders),
                        "peer_ms": statistics.median(ms for _, ms in peers),
                        "cold_ms": statistics.median(cold),
                        "cold_worst_ms": max(cold),
                        "cached_ms": statistics.median(cached),
                        "cached_worst_ms": max(cached),
                        "revalidate_ms": statistics.median(revalidated),
                    }
                )
        await running.stop()
    return rows


def table(rows: list[dict]) -> str:
    header = (
        f"{'volume':28s} {'image':>8s} {'bytes':>7s} {'Pillow':>7s} {'raw':>8s} "
        f"{'render':>7s} {'Pillow':>7s} {'cold':>13s} {'cached':>13s} {'304':>6s}"
    )
    units = (
        f"{'':28s} {'':>8s} {'':>7s} {'bytes':>7s} {'samples':>8s} {'ms':>7s} {'ms':>7s} "
        f"{'med/worst ms':>13s} {'med/worst ms':>13s} {'ms':>6s}"
    )
    lines = [header, units]
    for r in rows:
        lines.append(
            f"{r['volume']:28s} {r['pixels']:>8s} {r['bytes']:7d} {r['peer_bytes']:7d} "
            f"{r['raw_samples']:8d} {r['render_ms']:7.1f} {r['peer_ms']:7.1f} "
            f"{r['cold_ms']:6.1f}/{r['cold_worst_ms']:<6.1f} "
            f"{r['cached_ms']:6.2f}/{r['cached_worst_ms']:<6.2f} {r['revalidate_ms']:6.2f}"
        )
    return "\n".join(lines)


def verdicts(rows: list[dict]) -> list[str]:
    out = []
    for r in rows:
        if not r["pixels"].startswith("512x512"):
            continue
        cold, cached = r["cold_ms"], r["cached_ms"]
        checks = [
            (r["bytes"] <= TARGET_BYTES, f"{r['bytes']} B (target {TARGET_BYTES})"),
            (cold <= TARGET_COLD_MS, f"cold {cold:.1f} ms (target {TARGET_COLD_MS:g})"),
            (cached <= TARGET_CACHED_MS, f"cached {cached:.2f} ms (target {TARGET_CACHED_MS:g})"),
        ]
        smaller, faster = r["peer_bytes"] / r["bytes"], r["peer_ms"] / r["render_ms"]
        ratio = f"Pillow's PNG is {smaller:.2f}x our bytes and takes {faster:.1f}x our time"
        marks = "; ".join(("ok " if ok else "MISSED ") + text for ok, text in checks)
        out.append(f"{r['volume']}: {marks}; {ratio}")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=10, help="names per volume (default 10)")
    args = parser.parse_args()
    rows = asyncio.run(measure(args.repeat))
    print(table(rows))
    for line in verdicts(rows):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
