"""Bad states and small screens (issue 24): a link that cannot join shows its message and no
controls; a dropped connection (a loopback proxy aborting the page's TCP connections, not the
page closing its own socket) shows "reconnecting", disables edits until the page has resynced
(including what changed meanwhile), then enables them again; narrow windows collapse the side
panel; every control has an accessible name (Chromium's accessibility tree), values are shown,
keyboard focus is visible. Pages on a live server (tests/ux_support.py)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import pytest_asyncio

from clients.client import SessionClient
from tests.ux_support import LoopbackProxy, screenshot, until, ux_pages

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

APP = "window.latticeApp"
EDIT_CONTROLS = "[...document.querySelectorAll('[data-op]')]"


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def conf(browser, tmp_path_factory):
    pages = await ux_pages(browser, tmp_path_factory, "states")
    try:
        yield pages
    finally:
        await pages.close()


def forged(token: str) -> str:
    body, _, signature = token.partition(".")
    return f"{body}.{'A' if signature[0] != 'A' else 'B'}{signature[1:]}"


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (
            lambda c: forged(c.running.server.signer.mint(c.session, "presenter", name="P")),
            "not valid",
        ),
        (
            lambda c: c.running.server.signer.mint(c.session, "presenter", name="P", ttl=1e-3),
            "expired",
        ),
        (lambda c: c.running.server.signer.mint("gone", "presenter", name="P"), "does not exist"),
        (lambda c: "", "needs a join link"),
    ],
    ids=["forged", "expired", "no-session", "no-token"],
)
async def test_a_link_that_cannot_join_shows_its_message_and_no_controls(conf, make, words):
    token = make(conf)
    page = await conf.open(
        f"{conf.running.url}/join#token={token}" if token else f"{conf.running.url}/join", wait=None
    )
    try:
        await until(page, f"{APP} && {APP}.state().fatal")
        message = await page.evaluate("document.getElementById('fatal').textContent")
        assert words in message
        assert await page.is_visible("#fatal")
        # No control is there to use: the view, the panel and its buttons are hidden.
        assert not await page.is_visible("#view") and not await page.is_visible("aside")
        visible = await page.evaluate(
            "[...document.querySelectorAll('button, input, select')]"
            ".filter((e) => e.checkVisibility()).length"
        )
        assert visible == 0
        assert await page.evaluate(f"{APP}.state().status") == "closed" or not token
    finally:
        await page.close()
        conf.pages.remove(page)


async def test_a_dropped_connection_reconnects_with_edits_disabled_until_resynced(conf, tmp_path):
    server = conf.running
    proxy = await LoopbackProxy(server.port).start()
    base = f"http://127.0.0.1:{proxy.port}"
    signer = server.server.signer
    presenter = await conf.open(
        f"{base}/join#token={signer.mint(conf.session, 'presenter', name='P')}"
    )
    viewer = await conf.open(f"{base}/join#token={signer.mint(conf.session, 'viewer', name='V')}")
    try:
        assert await presenter.evaluate(f"{EDIT_CONTROLS}.filter((e) => !e.disabled).length") > 5
        seq0 = await presenter.evaluate(f"{APP}.state().seq")
        # The network goes: every TCP connection through the proxy is aborted, no new ones.
        proxy.down = True
        assert proxy.drop() >= 2
        for page in (presenter, viewer):
            await until(page, f"{APP}.state().status === 'reconnecting'")
        badge = await presenter.evaluate("document.getElementById('status').textContent")
        assert "reconnecting" in badge
        await until(presenter, f"{EDIT_CONTROLS}.every((e) => e.disabled)")
        assert await presenter.evaluate(f"{APP}.state().editable") is False
        assert await presenter.evaluate("document.getElementById('undo').disabled")
        await screenshot(presenter, tmp_path / "reconnecting.png")
        # Meanwhile someone else changes the scene (straight to the server).
        client = SessionClient(server.server.link(signer.mint(conf.session, "host", name="H")))
        await client.connect()
        await client.submit({"type": "node.opacity", "node": "mandible", "opacity": 0.45})
        await client.submit({"type": "chat.post", "text": "said while you were away"})
        await client.close()
        await asyncio.sleep(0.5)
        assert await presenter.evaluate(f"{APP}.state().status") == "reconnecting"
        # The network is back: the pages reconnect, resync, and only then allow edits.
        proxy.down = False
        for page in (presenter, viewer):
            await until(page, f"{APP}.state().status === 'live' && {APP}.state().synced", 60)
            state = await page.evaluate(f"{APP}.state()")
            assert state["nodes"]["mandible"]["opacity"] == 0.45
            assert state["chat"][-1]["text"] == "said while you were away"
            assert state["seq"] > seq0
        await until(presenter, f"{EDIT_CONTROLS}.filter((e) => !e.disabled).length > 5")
        assert await presenter.evaluate(f"{APP}.state().editable") is True
        assert "live" in await presenter.evaluate("document.getElementById('status').textContent")
        seq = await presenter.evaluate(f"{APP}.setOpacity('mandible', 1)")
        await until(viewer, f"{APP}.state().seq >= {seq}")
        hashes = {await page.evaluate(f"{APP}.sceneHash()") for page in (presenter, viewer)}
        assert len(hashes) == 1
    finally:
        for page in (presenter, viewer):
            await page.close()
            conf.pages.remove(page)
        await proxy.stop()


async def test_small_screens_names_values_and_focus(conf, tmp_path):
    page = await conf.open(
        conf.link("presenter", name="Dr. Narrow"), viewport={"width": 600, "height": 820}
    )
    try:
        # The side panel collapses: the view keeps the window's width; the Panel button opens it.
        width = await page.evaluate("document.getElementById('view').getBoundingClientRect().width")
        assert width >= 590
        assert not await page.is_visible("aside")
        await page.click("#panel-toggle")
        await until(
            page, "getComputedStyle(document.querySelector('aside')).visibility === 'visible'"
        )
        assert (
            await page.evaluate(
                "document.getElementById('panel-toggle').getAttribute('aria-expanded')"
            )
            == "true"
        )
        await page.wait_for_timeout(300)  # the drawer's slide
        assert await page.is_visible("#reset-view")
        # Every control has an accessible name, as Chromium's accessibility tree computes it.
        cdp = await page.context.new_cdp_session(page)
        tree = (await cdp.send("Accessibility.getFullAXTree"))["nodes"]
        roles = {"button", "checkbox", "slider", "combobox", "textbox", "radio", "spinbutton"}
        controls = [
            n for n in tree if n.get("role", {}).get("value") in roles and not n.get("ignored")
        ]
        assert len(controls) > 20
        unnamed = [
            n["role"]["value"] for n in controls if not n.get("name", {}).get("value", "").strip()
        ]
        assert unnamed == []
        named = {n["name"]["value"] for n in controls}
        assert {"Opacity of Mandible", "Opacity of Skin", "Speed", "n"} <= named
        # Values are shown: n beside its slider, each opacity, the speed.
        n = await page.evaluate(f"{APP}.state().n")
        assert await page.evaluate("document.getElementById('lod-value').textContent") == str(n)
        outputs = await page.evaluate(
            "[...document.querySelectorAll('#nodes output')].map((o) => o.textContent)"
        )
        assert sorted(outputs) == ["0.20", "1.00"]
        assert (
            await page.evaluate("document.getElementById('rate').selectedOptions[0].textContent")
            == "1x"
        )
        # Keyboard focus is visible: a focused button gets a 3 px outline in the focus colour.
        await page.focus("#reset-view")
        await page.keyboard.press("Shift+Tab")
        await page.keyboard.press("Tab")
        style = await page.evaluate(
            "(s => [s.outlineStyle, s.outlineWidth])(getComputedStyle(document.activeElement))"
        )
        assert style[0] == "solid" and style[1] == "3px"
        box = await page.evaluate(
            "(r => [r.left, r.top, r.right, r.bottom])"
            "(document.activeElement.getBoundingClientRect())"
        )
        pixels = await screenshot(page, tmp_path / "focus.png")
        ring = pixels[int(box[1]) - 4 : int(box[3]) + 5, int(box[0]) - 4 : int(box[2]) + 5]
        focus = np.abs(ring - np.array([0x4C, 0xC9, 0xF0])).sum(axis=2) < 60
        assert focus.sum() > 2 * (box[2] - box[0]), "no focus ring drawn"
    finally:
        await page.close()
        conf.pages.remove(page)
