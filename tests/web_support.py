"""Shared pieces of the web-client tests and bench/web.py: node, chromium, static serving.

The golden vectors the JavaScript port is checked against are frozen in tests/golden/v1
(written once by tests/golden/make_golden.py).
"""

from __future__ import annotations

import mimetypes
import os
import shutil
from contextlib import asynccontextmanager
from pathlib import Path

import pytest
import pytest_asyncio
from aiohttp import web

REPO = Path(__file__).resolve().parents[1]
WEB = REPO / "clients" / "web"
CHROMIUM = os.environ.get("CHROMIUM_PATH", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def node_executable() -> str | None:
    return shutil.which("node")


# -- browser and static serving --------------------------------------------------------------
@pytest_asyncio.fixture(scope="session", loop_scope="session")
async def browser():
    """One headless Debian Chromium for every browser test of the run (see environment.md)."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"chromium not found at {CHROMIUM} (set CHROMIUM_PATH)")
    from playwright.async_api import async_playwright

    async with async_playwright() as playwright:
        instance = await playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield instance
        finally:
            await instance.close()


@asynccontextmanager
async def static_server(folders: dict[str, Path]):
    """Serve folders (URL prefix -> directory) on 127.0.0.1:0; yields the base URL."""
    mimetypes.add_type("text/javascript", ".js")
    mimetypes.add_type("text/javascript", ".mjs")
    app = web.Application()
    for prefix, folder in folders.items():
        app.router.add_static(prefix, folder, follow_symlinks=True)
    runner = web.AppRunner(app)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    port = site._server.sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        await runner.cleanup()
