"""The aiohttp application of the session server, and how to start it.

Routes (docs/protocol.md has the details):
    GET  /ws                          WebSocket, msgpack frames (session.ws)
    POST /api/models                  upload a .lat, or a dense STL/OBJ/PLY (converted in a job)
    GET  /api/models/{sha256}         the .lat bytes; immutable, ETag, cacheable
    GET  /api/models/{sha256}/info    counts
    GET  /api/jobs/{id}               progress of a conversion, volume or reconstruction job
    POST /api/volumes                 upload a CT/MR volume (parsed in a job; session.volume_api)
    GET  /api/volumes/{sha256}        its geometry
    GET  /api/volumes/{sha256}/slices/{axis}/{index}?window=&level=   a slice as a PNG
    POST /api/volumes/{sha256}/reconstruct   a structure as a model of the session (a job)
    POST /api/sessions                create a session (admin token)
    GET  /api/sessions                list sessions (admin token)
    GET  /api/sessions/{id}           head, epoch, scene hash, who is online
    POST /api/sessions/{id}/tokens    mint a join token (host of the session, or admin)
    GET  /api/health
    GET  /api/stats                   pid, CPU time, room and connection statistics (admin token)
    /, /join, /app/...                the browser client (session.web)

Other packages add routes through the ``lattice.routes`` entry-point group (pyproject.toml):
each entry is a function ``add_routes(app)``; replay's routes (``/api/replays``) come that way,
so the server does not import the packages above it.

Application resources are set up in a ``cleanup_ctx`` generator; on shutdown every room commits
what is queued and writes a snapshot, then sockets are closed with GOING_AWAY, then the store
is closed.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from importlib.metadata import entry_points

from aiohttp import web

from session.listener import GuardedSite
from session.rest import JSON_BODY_LIMIT, RedactingAccessLogger, add_api_routes
from session.service import SERVER_KEY, ServerConfig, ServerStatistics, SessionServer
from session.volume_api import add_volume_routes
from session.web import add_web_routes
from session.ws import ws_handler

__all__ = [
    "SERVER_KEY",
    "RunningServer",
    "ServerConfig",
    "ServerStatistics",
    "SessionServer",
    "create_app",
    "start_server",
]

ROUTES_GROUP = "lattice.routes"


def create_app(config: ServerConfig) -> web.Application:
    """The aiohttp application for ``config`` (the store opens when the app starts)."""
    app = web.Application(client_max_size=JSON_BODY_LIMIT)
    holder: dict[str, SessionServer] = {}

    async def lifecycle(app: web.Application):
        server = SessionServer(config)
        app[SERVER_KEY] = server
        holder["server"] = server
        await server.start()
        yield
        await server.store.close()

    async def on_shutdown(app: web.Application) -> None:
        server = holder.get("server")
        if server is not None:
            await server.close()

    app.cleanup_ctx.append(lifecycle)
    app.on_shutdown.append(on_shutdown)
    app.router.add_get("/ws", ws_handler)
    add_api_routes(app)
    add_volume_routes(app)
    for entry in sorted(entry_points(group=ROUTES_GROUP), key=lambda e: e.name):
        entry.load()(app)
    add_web_routes(app)  # the browser client at / and /join, and the CSP (session/web.py)
    return app


@dataclass
class RunningServer:
    """A started server: its runner, bound port, and shared state."""

    runner: web.AppRunner
    host: str
    port: int
    server: SessionServer

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.host}:{self.port}/ws"

    async def stop(self) -> None:
        with contextlib.suppress(RuntimeError):
            await self.runner.cleanup()


async def start_server(
    config: ServerConfig, host: str = "127.0.0.1", port: int = 0
) -> RunningServer:
    """Start serving ``config`` on host:port (0 = an ephemeral port); returns the bound port."""
    app = create_app(config)
    runner = web.AppRunner(
        app,
        handle_signals=False,
        shutdown_timeout=5.0,
        keepalive_timeout=config.keepalive_timeout,
        access_log_class=RedactingAccessLogger,
    )
    await runner.setup()
    site = GuardedSite(runner, host, port, config.connections)
    await site.start()
    bound = runner.addresses[0][1]
    server = app[SERVER_KEY]
    server.gate = site.gate
    if not server.base_url:
        server.base_url = f"http://{host}:{bound}"
    return RunningServer(runner, host, bound, server)
