"""Shared pieces of the web-client tests and bench/web.py: the chromium fixture, and what a page
load costs on an emulated link (:func:`measure_load`); the browser settings, node and the
static server are in lattice_testkit.web.

The golden vectors the JavaScript port is checked against are frozen in tests/golden/v1
(written once by tests/golden/make_golden.py).
"""

from __future__ import annotations

import asyncio
import base64
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import pytest_asyncio

from lattice_testkit.web import CHROMIUM, CHROMIUM_ARGS


# -- browser ---------------------------------------------------------------------------------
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


# -- delivery: what a page load costs on an emulated link ---------------------------------------
#: The cold conference view's budget on the wire (issue 20): KB of 1000 bytes.
PAGE_BUDGET_BYTES = 250_000
#: Links of the delivery table: name, throughput (bit/s), latency (ms; CDP adds it per request).
LINKS = (
    ("2 Mbit/s, 150 ms", 2_000_000, 150),
    ("10 Mbit/s, 40 ms", 10_000_000, 40),
    ("500 kbit/s, 300 ms", 500_000, 300),
)
#: The conference view's own time of its first frame that shows every model, or null.
COMPLETE_AT = "window.latticeApp?.state().completeAt ?? null"


@dataclass
class Delivery:
    """One page load as the browser saw it.

    bytes: received on the wire: every HTTP response as transferred (headers, compressed body;
        CDP ``Network.loadingFinished.encodedDataLength``; for a worker's script, which the page
        target does not see, Resource Timing's ``transferSize``), plus WebSocket handshake
        headers and frames (payload and frame header); requests: that reached the network
        (HTTP requests not served from the browser cache, and WebSocket handshakes);
        complete_ms: the page's ``ready`` value (ms since its navigation started); network_ms:
        when the last HTTP response that ended before it ended (Resource Timing, same clock),
        so complete_ms - network_ms is what the page computed after its bytes were in; by_url:
        bytes per URL path; fetched: the URL paths that reached the network, in order.
    """

    bytes: int
    requests: int
    complete_ms: float
    network_ms: float
    by_url: dict[str, int] = field(default_factory=dict)
    fetched: list[str] = field(default_factory=list)


def _frame_header(n: int) -> int:
    """Bytes of a server-to-client WebSocket frame header (unmasked) for an n-byte payload."""
    return 2 if n < 126 else 4 if n < 65536 else 10


async def measure_load(
    page,
    navigate: Callable[[], Awaitable[object]],
    ready: str,
    *,
    link: tuple[int, int] | None = None,
    cold: bool = True,
    settle: float = 0.5,
    timeout: float = 90.0,
) -> Delivery:
    """Load a page with ``navigate()`` and count what it costs until it is ready and quiet.

    Args:
        page: a playwright page (its context's cache is what a warm load uses).
        navigate: starts the load (``page.goto``/``page.reload`` with ``wait_until="commit"``).
        ready: JS expression, null until the page is ready, then its own time of it (ms).
        link: (throughput bit/s, latency ms) emulated through CDP
            ``Network.emulateNetworkConditions``, or None for the plain loopback.
        cold: disable the cache (``Network.setCacheDisabled``) for this load.
        settle: seconds without HTTP activity after ``ready`` before counting ends (what the
            page loads after its first frame counts too).
        timeout: seconds before AssertionError.
    """
    cdp = await page.context.new_cdp_session(page)
    await cdp.send("Network.enable")
    await cdp.send("Network.setCacheDisabled", {"cacheDisabled": cold})
    if link is not None:
        bits, latency = link
        await cdp.send(
            "Network.emulateNetworkConditions",
            {
                "offline": False,
                "latency": latency,
                "downloadThroughput": bits / 8,
                "uploadThroughput": bits / 8,
            },
        )
    urls: dict[str, str] = {}
    cached: set[str] = set()
    activity = [time.monotonic()]
    by_url: dict[str, int] = {}
    fetched: list[str] = []
    counts = {"requests": 0, "bytes": 0}

    def path_of(url: str) -> str:
        return url.split("//", 1)[-1].split("/", 1)[-1].split("#")[0][:80]

    def sent(event: dict) -> None:
        url = event["request"]["url"]
        if url.startswith(("data:", "blob:")):
            return
        urls[event["requestId"]] = url
        activity[0] = time.monotonic()

    def from_cache(event: dict) -> None:
        cached.add(event["requestId"])

    def response(event: dict) -> None:
        if event["response"].get("fromDiskCache") or event["response"].get("fromPrefetchCache"):
            cached.add(event["requestId"])

    def finished(event: dict) -> None:
        rid = event["requestId"]
        activity[0] = time.monotonic()
        if rid not in urls:
            return
        if rid not in cached:
            counts["requests"] += 1
            fetched.append(path_of(urls[rid]))
        n = int(event.get("encodedDataLength", 0))
        counts["bytes"] += n
        key = path_of(urls[rid])
        by_url[key] = by_url.get(key, 0) + n

    def failed(event: dict) -> None:
        activity[0] = time.monotonic()

    def ws_created(event: dict) -> None:
        counts["requests"] += 1
        fetched.append(path_of(event["url"]))

    def ws_handshake(event: dict) -> None:
        text = event["response"].get("headersText")
        headers = event["response"].get("headers", {})
        n = len(text) if text else sum(len(k) + len(v) + 4 for k, v in headers.items()) + 34
        counts["bytes"] += n
        by_url["ws"] = by_url.get("ws", 0) + n

    def ws_frame(event: dict) -> None:
        frame = event["response"]
        data = frame["payloadData"]
        n = len(base64.b64decode(data)) if frame["opcode"] == 2 else len(data.encode())
        counts["bytes"] += n + _frame_header(n)
        by_url["ws"] = by_url.get("ws", 0) + n + _frame_header(n)

    for name, handler in (
        ("Network.requestWillBeSent", sent),
        ("Network.requestServedFromCache", from_cache),
        ("Network.responseReceived", response),
        ("Network.loadingFinished", finished),
        ("Network.loadingFailed", failed),
        ("Network.webSocketCreated", ws_created),
        ("Network.webSocketHandshakeResponseReceived", ws_handshake),
        ("Network.webSocketFrameReceived", ws_frame),
    ):
        cdp.on(name, handler)
    deadline = time.monotonic() + timeout
    await navigate()
    complete = None
    while complete is None:
        if time.monotonic() > deadline:
            raise AssertionError(f"not ready within {timeout} s: {ready}")
        await asyncio.sleep(0.02)
        complete = await page.evaluate(ready)
    # Quiet: no HTTP request started or ended for `settle` seconds (a worker's script ends out
    # of sight, so requests in flight cannot be told apart from those never seen to end).
    while time.monotonic() - activity[0] < settle and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    # A dedicated worker's script is fetched for the worker, out of the page target's sight:
    # what the page's Resource Timing knows of such requests is added (transferSize: body as
    # transferred plus an estimate of the headers; 0 when it came from the cache).
    seen = set(by_url)
    resources = await page.evaluate(_RESOURCES)
    ends = [end for _, _, end in resources if end <= complete]
    network = max([*ends, await page.evaluate(_PAGE_END)])
    for name, size, _ in resources:
        key = path_of(name)
        if key not in seen and size > 0:
            counts["requests"] += 1
            fetched.append(key)
            counts["bytes"] += size
            by_url[key] = by_url.get(key, 0) + size
    await cdp.detach()
    return Delivery(
        counts["bytes"], counts["requests"], float(complete), float(network), by_url, fetched
    )


_RESOURCES = (
    "performance.getEntriesByType('resource').map((e) => [e.name, e.transferSize, e.responseEnd])"
)
_PAGE_END = "performance.getEntriesByType('navigation')[0]?.responseEnd ?? 0"
