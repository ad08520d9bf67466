"""Web client timings in headless Chromium, beside the Python core's in the same run.

Prints three tables:

1. warm re-tessellation (new lattice positions -> control points -> positions and normals of
   every render vertex) of the demo model and of 1,000-face quad and triangle lattices at
   n = 4, 8, 16, in Chromium (clients/web/test/bench.html) and in the Python core
   (LatticeSurface.with_vertices + tessellate with the cached plan); median of 15 passes;
2. page open to first frame of the conference view on a live server (demo session), median of
   3 page loads;
3. the size of our own minified JavaScript (clients/web/dist/build.json; three.js excluded).

Targets (issue 6): warm n = 8 of the 1,000-face lattice under 10 ms; our code under 30 KB.

    .venv/bin/python bench/web.py            (needs chromium and a built clients/web)
"""

from __future__ import annotations

import asyncio
import gzip
import json
import statistics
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
from lattice_testkit.web import CHROMIUM, CHROMIUM_ARGS, WEB, static_server

LEVELS = (4, 8, 16)
REPEAT = 15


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


async def first_frame(browser) -> list[float]:
    """Seconds from page.goto to the first rendered frame with the model, on a live server."""
    from session.demo import setup_demo
    from session.server import ServerConfig, start_server

    running = await start_server(ServerConfig(Path(tempfile.mkdtemp()) / "data"))
    try:
        session = await setup_demo(running.server)
        signer = running.server.signer
        times = []
        for k in range(3):
            link = running.server.link(signer.mint(session, "viewer", name=f"bench {k}"))
            page = await browser.new_page(viewport={"width": 900, "height": 600})
            start = time.perf_counter()
            await page.goto(link)
            while not await page.evaluate(
                "!!window.latticeApp && window.latticeApp.state().shown.length > 0"
                " && window.latticeApp.state().frames > 1"
            ):
                await asyncio.sleep(0.01)
            times.append(time.perf_counter() - start)
            await page.close()
        return times
    finally:
        await running.stop()


async def main() -> int:
    from playwright.async_api import async_playwright

    if not (WEB / "dist" / "build.json").exists():
        print("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
        return 1
    meshes = models()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        names = {}
        for label, mesh in meshes.items():
            name = label.replace(" ", "_")
            (folder / f"{name}.lat").write_bytes(codec.encode(mesh, lossless=True))
            names[label] = name
        async with async_playwright() as playwright:
            browser = await playwright.chromium.launch(
                executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
            )
            try:
                async with static_server({"/models": folder, "/": WEB}) as base:
                    page = await browser.new_page()
                    rows = await browser_warm(page, base, list(names.values()))
                    await page.close()
                frames = await first_frame(browser)
            finally:
                await browser.close()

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
    print()
    print(
        f"page open to first frame (demo session, live server): median "
        f"{statistics.median(frames) * 1e3:.0f} ms of {', '.join(f'{t * 1e3:.0f}' for t in frames)}"
    )
    sizes = json.loads((WEB / "dist" / "build.json").read_text())
    bundle = (WEB / "dist" / "app.js").read_bytes()
    print(
        f"our minified JavaScript: {sizes['own_bytes'] / 1024:.1f} KB "
        f"(gzip -9 {sizes['own_gzip_bytes'] / 1024:.1f} KB) "
        f"(bundle {sizes['bundle_bytes'] / 1024:.1f} KB incl. three.js controls and msgpack "
        f"{sizes['vendor_bytes'] / 1024:.1f} KB; bundle gzip -9 "
        f"{len(gzip.compress(bundle, 9)) / 1024:.1f} KB); three.js itself is served apart"
    )
    for row in rows:
        if row["faces"] == 1000 and row["n"] == 8:
            ms, fastest = row["warm_ms_median"], row["warm_ms_min"]
            print(
                f"target warm n=8, {by_name[Path(row['model']).stem]} < 10 ms: median {ms:.2f} ms,"
                f" fastest {fastest:.2f} ms ({'met' if ms < 10 else 'MISSED'} on the median)"
            )
    print(f"target our code < 30 KB: {'met' if sizes['own_bytes'] < 30 * 1024 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    np.seterr(all="raise")
    sys.exit(asyncio.run(main()))
