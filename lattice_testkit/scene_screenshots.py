"""Screenshots of the demo scenes for docs/scenes.md, taken as a surgeon sees them.

    .venv/bin/python -m lattice_testkit.scene_screenshots [--scene NAME ...] [--out docs/scenes]

For each scene: a server of its own (a temporary data dir), the scene built as ``lattice demo``
builds it, the viewer's join link opened in headless Chromium (software WebGL, 1200 x 760),
and once every model is shown and every shown slice image has loaded, the page is written to
``OUT/<name>.png``, at tessellation n = 3 (software rendering makes the automatic level of
detail pick less). A scene module may name the first view with ``VIEW = (eye, target)`` (world
mm); without it the page's own framing (every model, from the front) is used. A scene with
a timeline is shot paused at ``SHOT_AT`` seconds (default 0); a scene with a lesson may name
the step to shoot instead (``SHOT_STEP``: its camera, nodes, marks and timeline).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import scenes
from lattice_testkit.web import CHROMIUM, CHROMIUM_ARGS

READY = (
    "(() => { const s = window.latticeApp && window.latticeApp.state();"
    " if (!s || s.status !== 'live' || s.building) return false;"
    " if (s.shown.length !== Object.keys(s.nodes).length) return false;"
    " return s.volumes.every((v) =>"
    " Object.values(v.slices).every((c) => !c.shown || c.loaded)); })()"
)


async def _until(page, expression: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not await page.evaluate(expression):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the page was not ready within {timeout} s")
        await asyncio.sleep(0.1)


async def shoot(name: str, out: Path, browser) -> Path:
    """Build scene ``name`` on a fresh server and write its screenshot; returns the path."""
    from scenes.stage import build_scene
    from session.server import ServerConfig, start_server

    module = scenes.load(name)
    with tempfile.TemporaryDirectory() as data:
        running = await start_server(ServerConfig(Path(data)))
        try:
            session = await build_scene(running.server, name)
            signer = running.server.signer
            seq = (await running.server.room(session)).committed
            page = await browser.new_page(viewport={"width": 1200, "height": 760})
            await page.goto(running.server.link(signer.mint(session, "host", name="Surgeon")))
            await _until(page, f"window.latticeApp && window.latticeApp.state().seq >= {seq}", 60)
            await _until(page, READY, 120)
            step = getattr(module, "SHOT_STEP", None)
            if step is not None:
                await page.evaluate(
                    f"(async () => {{ const a = window.latticeApp; a.setTessellation(3);"
                    f" await a.lessonGo({json.dumps(step)}); }})()"
                )
                await _until(page, f"window.latticeApp.lesson().current === {json.dumps(step)}", 30)
                await _until(page, READY, 120)
            else:
                at = getattr(module, "SHOT_AT", 0.0)
                await page.evaluate(
                    f"(async () => {{ const a = window.latticeApp; a.setTessellation(3);"
                    " if (a.state().playback.duration)"
                    f" {{ await a.pause(); await a.seek({at}); }} }})()"
                )
            view = getattr(module, "VIEW", None)
            if view is not None:
                await page.evaluate(f"window.latticeApp.lookAt({list(view[0])}, {list(view[1])})")
            await asyncio.sleep(1.0)  # the frames of the pause and the camera
            path = out / f"{name}.png"
            await page.screenshot(path=str(path))
            await page.close()
            return path
        finally:
            await running.stop()


async def main_async(names: list[str], out: Path) -> None:
    from playwright.async_api import async_playwright

    out.mkdir(parents=True, exist_ok=True)
    async with async_playwright() as playwright:
        browser = await playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
        )
        try:
            for name in names:
                print(f"wrote {await shoot(name, out, browser)}", flush=True)
        finally:
            await browser.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", action="append", choices=list(scenes.SCENES))
    parser.add_argument("--out", type=Path, default=Path("docs/scenes"))
    args = parser.parse_args(argv)
    names = args.scene or scenes.available()
    asyncio.run(main_async(names, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
