"""Static routes of the browser client (clients/web), response compression and the CSP.

:func:`add_web_routes` serves the built conference view (``clients/web/dist``, written by
``npm run build``): the page at ``/`` and ``/join`` (the link ``lattice token`` prints), revalidated
on every load (``Cache-Control: no-cache``; a warm reload gets 304), and its content-hashed files
under ``/app/`` with ``Cache-Control: immutable`` (a warm reload does not ask for them). The build
writes gzip and brotli siblings of every file, which aiohttp's FileResponse sends as they are when
the browser accepts them. JSON responses of the API are gzipped per request when they are large
enough to gain. Every response of the application, API and WebSocket included, carries a policy
that allows only the server's own origin: no inline script, no other host, no framing.
"""

from __future__ import annotations

import mimetypes
import re
from pathlib import Path

from aiohttp import hdrs, web
from aiohttp.typedefs import Handler

WEB_ROOT = Path(__file__).resolve().parents[1] / "clients" / "web"

#: Only our own origin, for everything; user text is rendered with textContent, never as HTML.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'"
)
#: The build's file names: NAME-HASH.js or .css, the hash esbuild's (base32 of the content).
BUILT_FILE = re.compile(r"[A-Za-z0-9_]+-[A-Z0-9]{8}\.(?:js|css)")
IMMUTABLE = "public, max-age=31536000, immutable"
#: JSON bodies shorter than this go as they are: gzip's 18-byte frame and the time outweigh it.
COMPRESS_MIN_BYTES = 512


async def _security_headers(request: web.Request, response: web.StreamResponse) -> None:
    response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "no-referrer"


@web.middleware
async def compress_json(request: web.Request, handler: Handler) -> web.StreamResponse:
    """Gzip JSON responses of at least COMPRESS_MIN_BYTES for browsers that accept gzip."""
    response = await handler(request)
    if (
        type(response) is web.Response
        and response.content_type == "application/json"
        and isinstance(response.body, bytes)
        and len(response.body) >= COMPRESS_MIN_BYTES
        and "gzip" in request.headers.get(hdrs.ACCEPT_ENCODING, "").lower()
        and hdrs.CONTENT_ENCODING not in response.headers
    ):
        response.enable_compression(web.ContentCoding.gzip)
    return response


def add_web_routes(app: web.Application, root: Path = WEB_ROOT) -> None:
    """Serve the web client from ``root`` (a clients/web folder), gzip large JSON responses and
    add the security headers to every response.

    Without a build (``root/dist/index.html`` missing, e.g. npm not installed) the page routes
    answer 503 naming the build command; the API keeps working either way. Only names of the
    build's form are served under ``/app/`` (no paths, no other files of the folder).
    """
    # Module scripts need a JavaScript MIME type whatever /etc/mime.types says.
    mimetypes.add_type("text/javascript", ".js")
    mimetypes.add_type("text/css", ".css")
    app.on_response_prepare.append(_security_headers)
    app.middlewares.append(compress_json)
    dist = root / "dist"
    index = dist / "index.html"

    async def page(request: web.Request) -> web.StreamResponse:
        if not index.is_file():
            return web.Response(
                status=503,
                text="the web client is not built: run `npm ci && npm run build` in clients/web\n",
            )
        return web.FileResponse(index, headers={"Cache-Control": "no-cache"})

    async def built(request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        path = dist / "app" / name
        # Checked here, so that a 404 never goes out marked immutable.
        if not BUILT_FILE.fullmatch(name) or not path.is_file():
            raise web.HTTPNotFound(text=f"{name!r} is not a file of the build\n")
        return web.FileResponse(path, headers={"Cache-Control": IMMUTABLE})

    app.router.add_get("/", page)
    app.router.add_get("/join", page)
    app.router.add_get("/app/{name}", built)
