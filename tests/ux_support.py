"""Shared pieces of the conference-interaction browser tests (tests/test_web_*.py of issue 24):
a live server with a two-model session (a faded "skin" sphere around the demo mandible), pages
opened from join links, polling, pixels of the view, and a loopback TCP proxy that can drop every
connection through it.

The scene: ``mandible`` is the generated demo mandible (in mm) with the jaw track, paused at 0
(where its pose is the identity); ``skin`` is a sphere around it at opacity 0.2, like the faded
skin of a real case, so that a click on the bone must pass through it. Both sit away from the
world origin (at OFFSET), as models in scanner coordinates do.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio
from PIL import Image

from lattice_core.demo import demo_model
from lattice_core.mesh import LatticeMesh
from lattice_testkit.shapes import icosphere
from lattice_testkit.web import WEB
from session.demo import GENERATED_HINGE, Hinge, jaw_track
from session.server import ServerConfig, start_server

SESSION = "ux"
BACKGROUND = np.array([0x20, 0x24, 0x2B])
IDENTITY = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
OFFSET = np.array([40.0, -30.0, 80.0])  # mm
VIEWPORT = {"width": 820, "height": 560}
#: Seconds a page may take to show what another one did. These are bounds on waiting, not
#: latency claims: software rendering on a loaded two-core machine draws one frame in seconds.
WAIT = 30.0


async def until(page, expression: str, timeout: float = WAIT):
    """Poll a JS expression until it is truthy; returns its value (the page's CSP forbids the
    eval behind wait_for_function; CDP evaluation is allowed)."""
    deadline = time.monotonic() + timeout
    while True:
        value = await page.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {expression}")
        await asyncio.sleep(0.03)


def skin_around(mesh: LatticeMesh, margin: float = 1.25, subdivisions: int = 2) -> LatticeMesh:
    """A sphere around a mesh: centred on its bounding box, ``margin`` times its farthest
    vertex away."""
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    centre = (lo + hi) / 2
    radius = margin * np.linalg.norm(mesh.vertices - centre, axis=1).max()
    sphere = icosphere(subdivisions)
    return sphere.with_vertices(centre + radius * sphere.vertices)


async def start_ux_server(data: Path):
    """A server with the two-model session; returns (running, session id)."""
    running = await start_server(ServerConfig(data))
    server = running.server
    await server.create_session(SESSION, name="Issue 24")
    room = await server.room(SESSION)
    demo = demo_model()
    mandible = demo.with_vertices(demo.vertices + OFFSET)
    parts = [
        ("skin", "Skin", skin_around(mandible), (0.96, 0.80, 0.69), 0.2),
        ("mandible", "Mandible", mandible, (0.93, 0.89, 0.80), 1.0),
    ]
    ops: list[dict] = []
    for node, name, mesh, color, opacity in parts:
        entry = await asyncio.to_thread(server.models.put_mesh, mesh)
        ops.append({"type": "node.add", "node": node, "model": entry.sha256, "name": name,
                    "color": list(color), "opacity": opacity})  # fmt: skip
    hinge = GENERATED_HINGE
    times, poses = jaw_track(
        Hinge(tuple(np.add(hinge.point, OFFSET)), hinge.opening_sign, hinge.forward)
    )
    ops.append({"type": "track.add", "track": "jaw", "node": "mandible", "times": times,
                "poses": poses})  # fmt: skip
    last = 0
    for op in ops:
        last = room.submit_system(op)
    await room.wait_committed(last)
    return running, SESSION


@dataclass
class Pages:
    """A server, its session and the pages opened on it (closed by :meth:`close`)."""

    running: object
    session: str
    browser: object
    errors: list = field(default_factory=list)
    pages: list = field(default_factory=list)

    def link(self, role: str, **claims) -> str:
        return self.running.server.link(
            self.running.server.signer.mint(self.session, role, **claims)
        )

    async def open(self, link: str, *, wait: str | None = "shown", viewport=None):
        """A page on ``link``; by default waits until both models are shown."""
        page = await self.browser.new_page(viewport=viewport or VIEWPORT)
        page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        await page.goto(link)
        if wait == "shown":
            await until(
                page, "window.latticeApp && window.latticeApp.state().shown.length === 2", 30
            )
            await until(
                page,
                "window.latticeApp.state().editable || window.latticeApp.state().role === 'viewer'",
                10,
            )
        self.pages.append(page)
        return page

    async def close(self) -> None:
        for page in self.pages:
            with contextlib.suppress(Exception):
                await page.close()
        await self.running.stop()


async def ux_pages(browser, tmp_path_factory, name: str) -> Pages:
    if not (WEB / "dist" / "index.html").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    running, session = await start_ux_server(tmp_path_factory.mktemp(name) / "data")
    return Pages(running, session, browser)


async def synced(pages, seq: int, timeout: float = WAIT) -> None:
    """Every page has applied ``seq``."""
    for page in pages:
        await until(page, f"window.latticeApp.state().seq >= {seq}", timeout)


async def settle(page) -> None:
    """Wait until a frame drawn after now is on screen (what the page shows is up to date)."""
    await page.evaluate("window.latticeApp.redraw()")


async def view_box(page) -> list[float]:
    return await page.evaluate(
        "(() => { const r = document.getElementById('view').getBoundingClientRect();"
        " return [r.left, r.top, r.width, r.height]; })()"
    )


async def screenshot(page, path: Path | None = None) -> np.ndarray:
    """The page's pixels (RGB, int) as shown: the canvas with the labels over it."""
    png = await page.screenshot()
    if path is not None:
        path.write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def near_colour(pixels: np.ndarray, rgb, tolerance: int = 40) -> np.ndarray:
    """Mask of pixels within ``tolerance`` (sum of channel differences) of a colour."""
    return np.abs(pixels - np.array(rgb)).sum(axis=2) <= tolerance


async def find_pick(page, node: str, fractions=None) -> tuple[float, float, dict]:
    """A page pixel where a click lands on ``node``, and the hit."""
    box = await view_box(page)
    grid = fractions or [(fx / 10, fy / 10) for fy in range(3, 8) for fx in range(2, 9)]
    for fx, fy in grid:
        x, y = box[0] + fx * box[2], box[1] + fy * box[3]
        hit = await page.evaluate(f"window.latticeApp.pickAt({x}, {y})")
        if hit and hit["node"] == node:
            return x, y, hit
    raise AssertionError(f"no pixel of the view picks {node}")


async def reset_scene(page) -> int:
    """The session's scene as the tests start from: skin faded and unlocked, everything
    visible and unmoved, no marks, the timeline paused at 0, look tool."""
    return await page.evaluate(
        """(async () => {
          const a = window.latticeApp;
          a.setTool('orbit');
          a.setClickThrough(0.35);
          a.setPivot(null, null);
          const s = a.state();
          for (const m of s.annotations) await a.removeAnnotation(m.id);
          for (const i of s.incisions) await a.removeIncision(i.id);
          if (s.locked.length) for (const n of s.locked) await a.setLock(n, false);
          await a.setOpacity('skin', 0.2); await a.setVisible('skin', true);
          await a.setOpacity('mandible', 1); await a.setVisible('mandible', true);
          await a.setTransform('skin', IDENTITY); await a.setTransform('mandible', IDENTITY);
          await a.pause();
          return a.seek(0);
        })()""".replace("IDENTITY", json.dumps(IDENTITY))
    )


class LoopbackProxy:
    """A TCP proxy on 127.0.0.1 in front of the server: pages connect through it, and
    :meth:`drop` aborts every connection through it as a network failure would (no close
    frame), while ``down`` refuses new ones until it is cleared."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.down = False
        self.links: set[asyncio.Transport] = set()
        self.server: asyncio.Server | None = None
        self.port = 0

    async def start(self) -> LoopbackProxy:
        self.server = await asyncio.start_server(self._accept, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]
        return self

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.down:
            writer.transport.abort()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.transport.abort()
            return
        self.links.update({writer.transport, up_writer.transport})

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            with contextlib.suppress(OSError, asyncio.CancelledError):
                while data := await src.read(65536):
                    dst.write(data)
                    await dst.drain()
            dst.transport.abort()

        await asyncio.gather(pipe(reader, up_writer), pipe(up_reader, writer))
        self.links.difference_update({writer.transport, up_writer.transport})

    def drop(self) -> int:
        """Abort every connection through the proxy; returns how many there were."""
        count = len(self.links)
        for transport in list(self.links):
            transport.abort()
        self.links.clear()
        return count

    async def stop(self) -> None:
        self.drop()
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()


def conference_fixtures(name: str):
    """The fixtures of a module of two-page tests: ``conf``, the module's conference (a
    presenter page and a viewer page on a server of its own, the pages' links kept as
    ``presenter_link`` and ``viewer_link``), and ``fresh``, the same with the scene reset
    before each test and no page error after it. A module takes them as
    ``conf, fresh = conference_fixtures("name")``."""

    @pytest_asyncio.fixture(scope="module", loop_scope="session")
    async def conf(browser, tmp_path_factory):
        pages = await ux_pages(browser, tmp_path_factory, name)
        pages.presenter_link = pages.link("presenter", name="Dr. Presenter")
        pages.viewer_link = pages.link("viewer", name="Dr. Viewer")
        pages.presenter = await pages.open(pages.presenter_link)
        pages.viewer = await pages.open(pages.viewer_link)
        try:
            yield pages
        finally:
            await pages.close()

    @pytest_asyncio.fixture(loop_scope="session")
    async def fresh(conf):
        seq = await reset_scene(conf.presenter)
        await synced([conf.presenter, conf.viewer], seq)
        yield conf
        assert conf.errors == [], conf.errors

    return conf, fresh
