"""What the conference view costs on the wire, counted as the browser receives it (CDP), and
what it reads from the welcome.

The demo session of these tests has the generated model (session/demo.py, ``anatomy=
"generated"``, instant); ``lattice serve --demo`` reconstructs three phantom models of about the
same size in all, which bench/web.py measures. Times are the bench's (rows, not tests).
"""

from __future__ import annotations

import msgpack
import pytest
import pytest_asyncio

from session.demo import setup_demo
from session.server import ServerConfig, start_server
from tests.web_support import COMPLETE_AT, PAGE_BUDGET_BYTES, WEB, measure_load

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

VIEWPORT = {"width": 900, "height": 600}


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def demo(tmp_path_factory):
    if not (WEB / "dist" / "build.json").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    running = await start_server(ServerConfig(tmp_path_factory.mktemp("web_delivery") / "data"))
    session = await setup_demo(running.server)
    try:
        yield running, session
    finally:
        await running.stop()


def _link(demo, role: str = "viewer") -> str:
    running, session = demo
    return running.server.link(running.server.signer.mint(session, role, name=f"a {role}"))


async def test_cold_page_stays_within_the_budget_and_gets_its_models_inline(browser, demo):
    context = await browser.new_context(viewport=VIEWPORT)
    page = await context.new_page()
    link = _link(demo)
    try:
        cold = await measure_load(page, lambda: page.goto(link, wait_until="commit"), COMPLETE_AT)
    finally:
        await context.close()
    assert cold.bytes <= PAGE_BUDGET_BYTES, cold.by_url
    assert cold.complete_ms > 0
    # Everything of the build arrived, the worker's script included, and no model over HTTP.
    assert any(p.startswith("app/main-") for p in cold.fetched), cold.fetched
    assert any(p.startswith("app/worker-") for p in cold.fetched), cold.fetched
    assert not any(p.startswith("api/models") for p in cold.fetched), cold.fetched
    assert cold.fetched.count("ws") == 1  # boot.js's socket is the page's


async def test_warm_reload_fetches_only_the_page_and_the_session(browser, demo):
    context = await browser.new_context(viewport=VIEWPORT)
    page = await context.new_page()
    link = _link(demo)
    try:
        cold = await measure_load(page, lambda: page.goto(link, wait_until="commit"), COMPLETE_AT)
        warm = await measure_load(
            page, lambda: page.reload(wait_until="commit"), COMPLETE_AT, cold=False
        )
    finally:
        await context.close()
    # Immutable files come from the cache; the page is revalidated (304), the socket opens.
    assert not any(p.startswith("app/") for p in warm.fetched), warm.fetched
    assert warm.fetched[0] == link.split("/", 3)[3].split("#")[0]
    assert warm.bytes < cold.bytes / 10, (warm.by_url, cold.bytes)


async def test_controls_follow_the_welcome_permissions(browser, demo):
    """A welcome whose table lets viewers set opacity (rewritten on its way to the page)
    enables the viewer's opacity sliders and nothing else the table does not allow."""
    context = await browser.new_context(viewport=VIEWPORT)
    page = await context.new_page()

    def rewrite(message):
        if not isinstance(message, bytes):
            return message
        frame = msgpack.unpackb(message, raw=False)
        if frame.get("t") == "welcome":
            frame["permissions"]["ops"]["node.opacity"].append("viewer")
        return msgpack.packb(frame, use_bin_type=True)

    def route(ws):
        server = ws.connect_to_server()
        ws.on_message(server.send)
        server.on_message(lambda message: ws.send(rewrite(message)))

    await page.route_web_socket("**/ws", route)
    try:
        await measure_load(page, lambda: page.goto(_link(demo), wait_until="commit"), COMPLETE_AT)
        enabled = await page.evaluate(
            "[...document.querySelectorAll('[data-op]')].filter((e) => !e.disabled)"
            ".map((e) => e.dataset.op).sort()"
        )
    finally:
        await context.close()
    assert enabled == ["chat.post", "chat.post", "node.opacity"]
