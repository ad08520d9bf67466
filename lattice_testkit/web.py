"""Browser-test settings and a static file server, shared by the web tests and bench/web.py."""

from __future__ import annotations

import mimetypes
import os
import shutil
from contextlib import asynccontextmanager
from pathlib import Path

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
    port = runner.addresses[0][1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        await runner.cleanup()
