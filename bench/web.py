"""Web client figures in headless Chromium, beside their peers measured in the same run.

Prints three tables (and writes bench/out/web_delivery.png):

1. warm re-tessellation (new lattice positions -> control points -> positions and normals of
   every render vertex) of the demo model and of 1,000-face quad and triangle lattices at
   n = 4, 8, 16, in Chromium (clients/web/test/bench.html) and in the Python core
   (LatticeSurface.with_vertices + tessellate with the cached plan); median of 15 passes;
2. delivery (issue 20): the conference view of a demo scene (``--anatomy``, by default the jaw
   scene of ``lattice demo``: mandible, maxilla and upper teeth of real anatomy) loaded over
   links emulated through the DevTools protocol (``Network.emulateNetworkConditions``), cold
   (cache disabled) and warm (a reload), beside the peer: the same models exported by ``lattice
   export`` as glTF, Draco-compressed with DracoPy, in a minimal three.js page (GLTFLoader,
   DRACOLoader with the decoder of the three package, built and precompressed as the view is;
   clients/web/test/peer.js). Bytes as the browser receives them (HTTP as transferred,
   WebSocket frames), requests that reached the network, and time to the first frame that shows
   every model (the page's own clock from its navigation start), median of ``--repeat`` loads;
3. the built files (clients/web/dist/build.json): bytes, gzip and brotli.

Targets (issue 6, issue 20): warm n = 8 of the 1,000-face lattice under 10 ms; at 2 Mbit/s and
150 ms, cold: every demo model shown within 2.5 s and under 250 KB on the wire; warm: within 1 s.

    .venv/bin/python bench/web.py [--data DIR] [--repeat 3]
                                  [--anatomy jaw|ct|lesson|phantom|generated]
                                  [--delivery-only]

``--data`` keeps the demo session (the phantom's models take a minute or two to reconstruct
the first time); without it a temporary folder is used. Needs chromium and a built clients/web.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import lattice_core as lc
from lattice_core import codec
from lattice_core.demo import demo_model
from lattice_testkit import shapes
from lattice_testkit.delivery import COMPLETE_AT, LINKS, PAGE_BUDGET_BYTES, Delivery, measure_load
from lattice_testkit.web import CHROMIUM, CHROMIUM_ARGS, WEB, static_server

ROOT = Path(__file__).resolve().parents[1]
LEVELS = (4, 8, 16)
REPEAT = 15
VIEWPORT = {"width": 900, "height": 600}
#: Draco settings of the peer (those of gltf-transform's defaults): position and normal bits.
DRACO_POSITION_BITS = 14
DRACO_NORMAL_BITS = 10
DRACO_LEVEL = 7
PEER_COMPLETE_AT = "window.peerCompleteAt ?? null"
#: The tessellation number of the view's first frame (clients/web/src/app/prepare.js FIRST_N):
#: the peer shows the models at it.
FIRST_N = 4


# -- 1. warm re-tessellation --------------------------------------------------------------------
def models() -> dict[str, lc.LatticeMesh]:
    quads = shapes.torus(25, 20)
    # Converted anatomy is mostly triangles: every sub-patch is a full Gregory patch there.
    triangles = lc.LatticeMesh(
        quads.vertices,
        [t for f in quads.faces for t in ([f[0], f[1], f[2]], [f[0], f[2], f[3]])],
    )
    return {
        "demo": demo_model(),
        "quad lattice 1000": shapes.torus(40, 25),
        "tri lattice 1000": triangles,
    }


def python_warm(mesh: lc.LatticeMesh, n: int) -> tuple[float, float]:
    """Median and fastest ms of a warm re-tessellation in the Python core (stencil and plan
    cached)."""
    surface = lc.round_mesh(mesh)
    surface.tessellate(n)  # builds and caches the plan
    times = []
    moved = mesh.vertices.copy()
    for _ in range(REPEAT):
        moved[0, 0] += 1e-3
        t = time.perf_counter()
        surface.with_vertices(moved).tessellate(n)
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times), min(times)


async def browser_warm(page, base: str, names: list[str]) -> list[dict]:
    urls = ",".join(f"/models/{name}.lat" for name in names)
    levels = ",".join(map(str, LEVELS))
    await page.goto(f"{base}/test/bench.html?models={urls}&n={levels}&repeat={REPEAT}")
    for _ in range(1200):
        result = await page.evaluate("window.benchResult")
        if result:
            return result
        await asyncio.sleep(0.1)
    raise RuntimeError("bench page did not finish")


async def tessellation_table(browser) -> None:
    meshes = models()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        names = {}
        for label, mesh in meshes.items():
            name = label.replace(" ", "_")
            (folder / f"{name}.lat").write_bytes(codec.encode(mesh, lossless=True))
            names[label] = name
        async with static_server({"/models": folder, "/": WEB}) as base:
            page = await browser.new_page()
            rows = await browser_warm(page, base, list(names.values()))
            await page.close()
    # This machine's speed drifts by up to 1.6x between runs of a fixed loop, so the fastest
    # pass is printed beside the median: it is the better estimate of what the code costs.
    print("warm re-tessellation over", REPEAT, "passes (ms): median and fastest")
    header = (
        f"{'model':<18} {'faces':>5} {'n':>3} {'triangles':>9} {'chromium':>9} {'(min)':>7} "
        f"{'python':>8} {'(min)':>7}"
    )
    print(header)
    print("-" * len(header))
    by_name = {v: k for k, v in names.items()}
    for row in rows:
        label = by_name[Path(row["model"]).stem]
        py, py_min = python_warm(meshes[label], row["n"])
        print(
            f"{label:<18} {row['faces']:>5} {row['n']:>3} {row['triangles']:>9} "
            f"{row['warm_ms_median']:>9.2f} {row['warm_ms_min']:>7.2f} {py:>8.2f} {py_min:>7.2f}"
        )
    print()
    print("cold path in chromium (ms): decode, stencil, plan per n")
    for row in rows:
        label = by_name[Path(row["model"]).stem]
        print(
            f"  {label:<18} n={row['n']:<2} decode {row['decode_ms']:.1f}"
            f"  stencil {row['stencil_ms']:.1f}  plan {row['plan_ms']:.1f}"
        )
    for row in rows:
        if row["faces"] == 1000 and row["n"] == 8:
            ms, fastest = row["warm_ms_median"], row["warm_ms_min"]
            print(
                f"target warm n=8, {by_name[Path(row['model']).stem]} < 10 ms: median {ms:.2f} ms,"
                f" fastest {fastest:.2f} ms ({'met' if ms < 10 else 'MISSED'} on the median)"
            )
    print()


# -- 2. delivery ----------------------------------------------------------------------------------
def draco_glb(glb: bytes) -> bytes:
    """A .glb of one indexed primitive (POSITION, NORMAL; as ``lattice export`` writes it)
    rewritten with its geometry in KHR_draco_mesh_compression."""
    import DracoPy

    json_length = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20 : 20 + json_length])
    binary = glb[20 + json_length + 8 :]
    primitive = doc["meshes"][0]["primitives"][0]

    def read(accessor: int, dtype: str, width: int) -> np.ndarray:
        spec = doc["accessors"][accessor]
        view = doc["bufferViews"][spec["bufferView"]]
        start = view.get("byteOffset", 0) + spec.get("byteOffset", 0)
        data = np.frombuffer(binary, dtype, spec["count"] * width, start)
        return data.reshape(-1, width) if width > 1 else data

    points = read(primitive["attributes"]["POSITION"], "<f4", 3).astype(np.float64)
    normals = read(primitive["attributes"]["NORMAL"], "<f4", 3).astype(np.float64)
    component = doc["accessors"][primitive["indices"]]["componentType"]
    faces = read(primitive["indices"], "<u2" if component == 5123 else "<u4", 1).reshape(-1, 3)
    encoded = DracoPy.encode(
        points,
        faces.astype(np.uint32),
        quantization_bits=DRACO_POSITION_BITS,
        compression_level=DRACO_LEVEL,
        normals=normals,
        normal_quantization_bits=DRACO_NORMAL_BITS,
    )
    decoded = DracoPy.decode(encoded)
    ids = {a["attribute_type"]: a["unique_id"] for a in decoded.attributes}  # 0 pos, 1 normal
    count = len(decoded.points)
    padded = encoded + b"\0" * (-len(encoded) % 4)
    doc["buffers"] = [{"byteLength": len(padded)}]
    doc["bufferViews"] = [{"buffer": 0, "byteOffset": 0, "byteLength": len(encoded)}]
    lo, hi = points.min(axis=0).tolist(), points.max(axis=0).tolist()
    doc["accessors"] = [
        {"componentType": 5126, "count": count, "type": "VEC3", "min": lo, "max": hi},
        {"componentType": 5126, "count": count, "type": "VEC3"},
        {"componentType": 5125, "count": len(decoded.faces) * 3, "type": "SCALAR"},
    ]
    primitive["attributes"] = {"POSITION": 0, "NORMAL": 1}
    primitive["indices"] = 2
    primitive["extensions"] = {
        "KHR_draco_mesh_compression": {
            "bufferView": 0,
            "attributes": {"POSITION": ids[0], "NORMAL": ids[1]},
        }
    }
    doc["extensionsUsed"] = doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<I4s", len(text), b"JSON") + text
    chunks += struct.pack("<I4s", len(padded), b"BIN\0") + padded
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def peer_folder(out: Path, lat_files: list[Path], n: int) -> list[str]:
    """Build the peer page into ``out`` and the Draco .glb of every model; returns their names."""
    run = subprocess.run(
        ["node", "test/build-peer.mjs", str(out)], cwd=WEB, capture_output=True, text=True
    )
    if run.returncode:
        raise RuntimeError(f"peer build failed: {run.stderr[-2000:]}")
    names = []
    lattice = Path(sys.executable).parent / "lattice"
    for lat in lat_files:
        glb = out / f"{lat.stem}.glb"
        subprocess.run(
            [str(lattice), "export", str(lat), "-o", str(glb), "-n", str(n)],
            check=True,
            capture_output=True,
        )
        glb.write_bytes(draco_glb(glb.read_bytes()))
        names.append(glb.name)
    return names


async def serve_peer(folder: Path):
    """The peer folder over HTTP with the view's caching: the page revalidated (no-cache), the
    rest immutable; precompressed siblings through FileResponse. Returns (base URL, runner)."""
    from aiohttp import web

    async def handler(request: web.Request) -> web.StreamResponse:
        path = (folder / request.match_info["path"]).resolve()
        if folder.resolve() not in path.parents or not path.is_file():
            raise web.HTTPNotFound()
        cache = "no-cache" if path.suffix == ".html" else "public, max-age=31536000, immutable"
        return web.FileResponse(path, headers={"Cache-Control": cache})

    import mimetypes

    mimetypes.add_type("application/wasm", ".wasm")
    mimetypes.add_type("model/gltf-binary", ".glb")
    app = web.Application()
    app.router.add_get("/{path:.+}", handler)
    runner = web.AppRunner(app)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    return f"http://127.0.0.1:{runner.addresses[0][1]}", runner


async def load_runs(browser, url, ready: str, link, cold: bool, repeat: int) -> list[Delivery]:
    """``repeat`` loads of ``url()``, each in a fresh browser context (a cold cache); a warm
    load is a reload after one untimed load on the plain loopback."""
    out = []
    for _ in range(repeat):
        context = await browser.new_context(viewport=VIEWPORT)
        page = await context.new_page()

        def goto(page=page):
            return page.goto(url(), wait_until="commit")

        def reload(page=page):
            return page.reload(wait_until="commit")

        try:
            if cold:
                out.append(await measure_load(page, goto, ready, link=link))
            else:
                await measure_load(page, goto, ready)
                out.append(await measure_load(page, reload, ready, link=link, cold=False))
        finally:
            await context.close()
    return out


def summary(runs: list[Delivery]) -> tuple[int, int, float, float, list[float]]:
    times = [d.complete_ms for d in runs]
    return (
        int(statistics.median(d.bytes for d in runs)),
        int(statistics.median(d.requests for d in runs)),
        statistics.median(times),
        statistics.median(d.network_ms for d in runs),
        times,
    )


async def delivery_table(browser, data: Path, anatomy: str, repeat: int, out: Path) -> None:
    from scenes.stage import build_scene
    from session.demo import setup_demo
    from session.server import ServerConfig, start_server

    running = await start_server(ServerConfig(data))
    peer_runner = None
    try:
        if anatomy in ("phantom", "generated"):
            session = await setup_demo(running.server, anatomy=anatomy)
        else:
            session = await build_scene(running.server, anatomy)
        room = await running.server.room(session)
        shas = sorted({node.model for node in room.scene.nodes.values()})
        work = Path(tempfile.mkdtemp())
        lat_files = []
        for sha in shas:
            lat = work / f"{sha[:12]}.lat"
            lat.write_bytes(await running.server.model_bytes(sha))
            lat_files.append(lat)
        signer = running.server.signer

        def ours() -> str:  # a new viewer per load, as a new participant would open the link
            return running.server.link(signer.mint(session, "viewer", name="bench"))

        glbs = peer_folder(work / "peer", lat_files, FIRST_N)
        peer_base, peer_runner = await serve_peer(work / "peer")

        def peer() -> str:
            return f"{peer_base}/peer.html?models={','.join('/' + g for g in glbs)}"

        model_bytes = sum(p.stat().st_size for p in lat_files)
        glb_bytes = sum((work / "peer" / g).stat().st_size for g in glbs)
        print(
            f"delivery of the demo session ({len(shas)} models, {anatomy}): .lat {model_bytes} B"
            f" in all; the peer's Draco .glb at n = {FIRST_N} (the view's first frame) "
            f"{glb_bytes} B; median of {repeat} loads"
        )
        print(
            "(bytes in ms: the last HTTP response before the first complete frame; the rest is"
            " what the page computed)"
        )
        header = (
            f"{'link':<20} {'cache':<5} {'page':<5} {'KB on wire':>10} {'requests':>8} "
            f"{'bytes in (ms)':>13} {'all shown (ms)':>14}  loads (ms)"
        )
        print(header)
        print("-" * len(header))
        results = {}
        for name, bits, latency in LINKS:
            for cold in (True, False):
                for label, url, ready in (
                    ("view", ours, COMPLETE_AT),
                    ("peer", peer, PEER_COMPLETE_AT),
                ):
                    runs = await load_runs(browser, url, ready, (bits, latency), cold, repeat)
                    nbytes, requests, ms, network, times = summary(runs)
                    results[name, cold, label] = (nbytes, requests, ms, runs)
                    print(
                        f"{name:<20} {'cold' if cold else 'warm':<5} {label:<5} "
                        f"{nbytes / 1000:>10.1f} {requests:>8} {network:>13.0f} {ms:>14.0f}  "
                        + ", ".join(f"{t:.0f}" for t in times)
                    )
        print()
        print("view / peer (bytes, time)")
        for name, _, _ in LINKS:
            for cold in (True, False):
                ours_, peer_ = results[name, cold, "view"], results[name, cold, "peer"]
                print(
                    f"  {name:<20} {'cold' if cold else 'warm':<5} bytes "
                    f"{ours_[0] / max(peer_[0], 1):.2f}  time {ours_[2] / peer_[2]:.2f}"
                )
        cold_view = results[LINKS[0][0], True, "view"]
        warm_view = results[LINKS[0][0], False, "view"]

        def verdict(ok: bool) -> str:
            return "met" if ok else "MISSED"

        print(
            f"target 2 Mbit/s cold < 2500 ms: {cold_view[2]:.0f} ms "
            f"({verdict(cold_view[2] < 2500)}); < {PAGE_BUDGET_BYTES // 1000} KB: "
            f"{cold_view[0] / 1000:.1f} KB ({verdict(cold_view[0] < PAGE_BUDGET_BYTES)}); "
            f"warm < 1000 ms: {warm_view[2]:.0f} ms ({verdict(warm_view[2] < 1000)})"
        )
        for label, runs in (("cold", cold_view[3]), ("warm", warm_view[3])):
            worst = max(runs, key=lambda d: d.bytes)
            print(
                f"  bytes of the largest {label} load at 2 Mbit/s: "
                + ", ".join(
                    f"{k} {v}" for k, v in sorted(worst.by_url.items(), key=lambda kv: -kv[1])
                )
            )
        plot(results, out / "web_delivery.png")
        print(f"wrote {out / 'web_delivery.png'}")
        print()
    finally:
        if peer_runner is not None:
            await peer_runner.cleanup()
        await running.stop()


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    # "2 Mbit/s" for "2 Mbit/s, 150 ms": each link has one latency (the table says which).
    labels = [
        f"{name.split(',')[0]}\n{'cold' if cold else 'warm'}"
        for name, _, _ in LINKS
        for cold in (True, False)
    ]
    x = np.arange(len(labels))
    for ax, index, unit, scale, title in (
        (axes[0], 2, "ms", 1, "first frame with every model"),
        (axes[1], 0, "KB", 1000, "bytes on the wire"),
    ):
        for k, page in enumerate(("view", "peer")):
            values = [
                results[name, cold, page][index] / scale
                for name, _, _ in LINKS
                for cold in (True, False)
            ]
            ax.bar(x + (k - 0.5) * 0.38, values, 0.38, label=page)
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_ylabel(unit)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].axhline(2500, color="0.5", lw=0.8, ls="--")
    axes[1].axhline(PAGE_BUDGET_BYTES / 1000, color="0.5", lw=0.8, ls="--")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# -- 3. the built files ---------------------------------------------------------------------------
def build_table() -> None:
    build = json.loads((WEB / "dist" / "build.json").read_text())
    print("built files (clients/web/dist): bytes, gzip -9, brotli 11; ours / bundled libraries")
    for name, f in sorted(build["files"].items(), key=lambda kv: -kv[1]["bytes"]):
        print(
            f"  {name:<34} {f['bytes']:>8} {f['gzip']:>8} {f['brotli']:>8}   "
            f"{f['own']:>7} / {f['vendor']}"
        )
    page = build["page"]
    print(f"  {'index.html':<34} {page['bytes']:>8} {page['gzip']:>8} {page['brotli']:>8}")


async def main() -> int:
    from playwright.async_api import async_playwright

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="data folder kept for the demo session")
    parser.add_argument("--repeat", type=int, default=3, help="loads per delivery row")
    parser.add_argument(
        "--anatomy",
        choices=("jaw", "ct", "lesson", "phantom", "generated"),
        default="jaw",
        help="the session loaded: a demo scene (real anatomy, scenes/), or the tests' generated "
        "session (the head phantom's models or the generated jaw)",
    )
    parser.add_argument("--delivery-only", action="store_true", help="skip the other tables")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out", help="PNG folder")
    args = parser.parse_args()
    if not (WEB / "dist" / "build.json").exists():
        print("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
        return 1
    data = args.data or Path(tempfile.mkdtemp()) / "data"
    async with async_playwright() as playwright:
        browser = await playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
        )
        try:
            if not args.delivery_only:
                await tessellation_table(browser)
            await delivery_table(browser, data, args.anatomy, args.repeat, args.out)
        finally:
            await browser.close()
    build_table()
    return 0


if __name__ == "__main__":
    np.seterr(all="raise")
    sys.exit(asyncio.run(main()))
