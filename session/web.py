"""Static routes of the browser client (clients/web) and the Content-Security-Policy.

:func:`add_web_routes` serves the built conference view (``clients/web/dist``, written by
``npm run build``) at ``/`` and ``/join`` (the link ``lattice token`` prints), and three.js,
which it imports from ``clients/web/node_modules``, under ``/vendor/three``. Every response
of the application, API and WebSocket included, carries a policy that allows only the server's
own origin: no inline script, no other host, no framing.
"""

from __future__ import annotations

import logging
import mimetypes
from pathlib import Path

from aiohttp import web

WEB_ROOT = Path(__file__).resolve().parents[1] / "clients" / "web"

#: Only our own origin, for everything; user text is rendered with textContent, never as HTML.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'"
)

_log = logging.getLogger(__name__)


async def _security_headers(request: web.Request, response: web.StreamResponse) -> None:
    response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "no-referrer"


def add_web_routes(app: web.Application, root: Path = WEB_ROOT) -> None:
    """Serve the web client from ``root`` (a clients/web folder) and add the security headers.

    Without a build (``root/dist/index.html`` missing, e.g. npm not installed) the page routes
    answer 503 naming the build command; the API keeps working either way.
    """
    # Module scripts need a JavaScript MIME type whatever /etc/mime.types says.
    mimetypes.add_type("text/javascript", ".js")
    mimetypes.add_type("text/javascript", ".mjs")
    app.on_response_prepare.append(_security_headers)
    dist = root / "dist"
    index = dist / "index.html"

    async def page(request: web.Request) -> web.StreamResponse:
        if not index.is_file():
            return web.Response(
                status=503,
                text="the web client is not built: run `npm ci && npm run build` in clients/web\n",
            )
        return web.FileResponse(index, headers={"Cache-Control": "no-cache"})

    app.router.add_get("/", page)
    app.router.add_get("/join", page)
    folders = {
        "/app": dist,
        "/vendor/three": root / "node_modules" / "three" / "build",
    }
    for prefix, folder in folders.items():
        if folder.is_dir():
            app.router.add_static(prefix, folder, follow_symlinks=False)
        else:
            _log.warning("web client: %s is missing; %s/ is not served", folder, prefix)
