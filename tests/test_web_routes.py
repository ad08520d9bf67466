"""session/web.py over HTTP: caching, precompressed files, JSON compression, the security
headers, and what is not served.

A fake build (index.html and two hashed files with gzip and brotli siblings whose contents say
which one was sent) lets every rule be checked without npm; one test reads the real build.
"""

from __future__ import annotations

import gzip
import json
import re

import pytest
import pytest_asyncio
from aiohttp import web
from aiohttp.test_utils import TestClient, TestServer

from session.web import CONTENT_SECURITY_POLICY, IMMUTABLE, add_web_routes
from tests.web_support import WEB

MAIN = "main-ABCDEFGH.js"


def _fake_build(root) -> None:
    app = root / "dist" / "app"
    app.mkdir(parents=True)
    (root / "dist" / "index.html").write_text("<!doctype html><title>plain</title>")
    (root / "dist" / "index.html.br").write_bytes(b"brotli page")
    (root / "dist" / "index.html.gz").write_bytes(gzip.compress(b"gzip page"))
    (app / MAIN).write_text("plain script")
    (app / f"{MAIN}.br").write_bytes(b"brotli script")
    (app / f"{MAIN}.gz").write_bytes(gzip.compress(b"gzip script"))
    (app / "app-ABCDEFGH.css").write_text("body{}")
    (app / "notes.txt").write_text("not part of the build")


@pytest_asyncio.fixture
async def client(tmp_path):
    _fake_build(tmp_path)
    app = web.Application()

    async def big(request: web.Request) -> web.Response:
        return web.json_response({"items": list(range(400))})

    async def small(request: web.Request) -> web.Response:
        return web.json_response({"ok": True})

    app.router.add_get("/api/big", big)
    app.router.add_get("/api/small", small)
    add_web_routes(app, root=tmp_path)
    async with TestClient(TestServer(app, host="127.0.0.1", port=0)) as c:
        yield c


async def _get(client, path: str, encoding: str | None, **headers):
    """(status, headers, raw body as sent) of a GET, with aiohttp's decompression off."""
    skip = ["Accept-Encoding"] if encoding is None else []
    if encoding is not None:
        headers["Accept-Encoding"] = encoding
    async with client.get(
        path, headers=headers, auto_decompress=False, skip_auto_headers=skip
    ) as r:
        return r.status, r.headers, await r.read()


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("accept", "sent", "coding"),
    [
        ("gzip, deflate, br, zstd", b"brotli script", "br"),
        ("gzip, deflate", None, "gzip"),
        ("identity", b"plain script", None),
        (None, b"plain script", None),
    ],
    ids=["brotli", "gzip", "identity", "no-header"],
)
async def test_built_files_go_precompressed_and_immutable(client, accept, sent, coding):
    status, headers, body = await _get(client, f"/app/{MAIN}", accept)
    assert status == 200
    assert headers["Cache-Control"] == IMMUTABLE
    assert headers.get("Content-Encoding") == coding
    assert headers["Content-Type"].startswith("text/javascript")
    assert body == sent if sent is not None else gzip.decompress(body) == b"gzip script"
    if coding:
        assert headers["Vary"] == "Accept-Encoding"


@pytest.mark.asyncio
@pytest.mark.parametrize(
    "name",
    [
        "main-NOTTHERE.js",
        "notes.txt",
        "main.js",
        "main-abcdefgh.js",
        f"{MAIN}.br",
        "..%2Findex.html",
    ],
    ids=["missing", "not-of-the-build", "unhashed", "lowercase-hash", "sibling", "traversal"],
)
async def test_other_names_are_not_found_and_not_cached(client, name):
    status, headers, _ = await _get(client, f"/app/{name}", "br")
    assert status == 404
    assert "immutable" not in headers.get("Cache-Control", "")


@pytest.mark.asyncio
async def test_the_page_is_revalidated_compressed_and_answers_304(client):
    for path in ("/", "/join"):
        status, headers, body = await _get(client, path, "gzip, deflate, br")
        assert status == 200 and body == b"brotli page"
        assert headers["Cache-Control"] == "no-cache"
        assert headers["Content-Security-Policy"] == CONTENT_SECURITY_POLICY
        etag = headers["ETag"]
        status, headers, body = await _get(
            client, path, "gzip, deflate, br", **{"If-None-Match": etag}
        )
        assert status == 304 and body == b""


@pytest.mark.asyncio
async def test_large_json_is_gzipped_when_accepted(client):
    status, headers, body = await _get(client, "/api/big", "gzip, deflate, br")
    assert status == 200 and headers["Content-Encoding"] == "gzip"
    assert json.loads(gzip.decompress(body))["items"][-1] == 399
    assert headers["Content-Security-Policy"] == CONTENT_SECURITY_POLICY
    for path, accept in (("/api/big", "identity"), ("/api/big", None), ("/api/small", "gzip")):
        status, headers, body = await _get(client, path, accept)
        assert status == 200 and "Content-Encoding" not in headers, (path, accept)
        json.loads(body)


@pytest.mark.asyncio
async def test_without_a_build_the_page_names_the_build_command(tmp_path):
    app = web.Application()
    add_web_routes(app, root=tmp_path)
    async with TestClient(TestServer(app, host="127.0.0.1", port=0)) as c:
        status, headers, body = await _get(c, "/", "br")
        assert status == 503 and b"npm run build" in body
        assert headers["Content-Security-Policy"] == CONTENT_SECURITY_POLICY


@pytest.mark.asyncio
async def test_the_real_build_names_only_files_it_serves_with_no_inline_script():
    if not (WEB / "dist" / "build.json").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    build = json.loads((WEB / "dist" / "build.json").read_text())
    app = web.Application()
    add_web_routes(app)
    async with TestClient(TestServer(app, host="127.0.0.1", port=0)) as c:
        status, _, page = await _get(c, "/", None)
        assert status == 200
        named = re.findall(rb'(?:src|href)="(/app/[^"]+)"', page)
        assert {n.decode() for n in named} >= {
            "/app/" + build["entries"][k] for k in ("boot", "main", "app")
        }
        assert b"<script>" not in page and b'<script type="module">' not in page
        for name in build["files"]:
            status, headers, _ = await _get(c, f"/app/{name}", "br")
            assert status == 200 and headers["Content-Encoding"] == "br", name
            assert headers["Cache-Control"] == IMMUTABLE
