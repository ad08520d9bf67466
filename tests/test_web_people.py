"""Participants (issue 24): a reusable link makes one participant per page, each asked for a
name when the link has none; the people list shows role, colour, who presents, who follows and
who is speaking; a host hands the presenter role over, takes it back and removes someone from
the list; chat messages show their time. Pages on a live server (tests/ux_support.py)."""

from __future__ import annotations

import datetime
import json
import re

import pytest
import pytest_asyncio

from tests.ux_support import until, ux_pages

pytestmark = [pytest.mark.browser, pytest.mark.asyncio(loop_scope="session")]

APP = "window.latticeApp"


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def conf(browser, tmp_path_factory):
    pages = await ux_pages(browser, tmp_path_factory, "people")
    pages.host = await pages.open(pages.link("host", name="Dr. Host"))
    try:
        yield pages
    finally:
        await pages.close()


async def join_as_guest(conf, link: str, name: str):
    """Open a nameless link: the join dialog asks the name, then the page joins."""
    page = await conf.open(link, wait=None)
    await until(page, "!document.getElementById('join').hidden")
    assert await page.evaluate(f"{APP}.state().status") == "connecting"  # not joined before
    await page.fill("#join-name", name)
    await page.press("#join-name", "Enter")
    await until(page, f"{APP}.state().synced && {APP}.state().shown.length === 2", 60)
    return page


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def guests(conf):
    """Two pages opened with one reusable viewer link without a name."""
    link = conf.link("viewer", reusable=True)
    first = await join_as_guest(conf, link, "Dr. Ana")
    second = await join_as_guest(conf, link, "Dr. Ben")
    ids = [await page.evaluate(f"{APP}.state().participant") for page in (first, second)]
    return first, second, ids


def row(participant: str) -> str:
    return f"#people [data-participant={json.dumps(participant)}]"


async def test_a_reusable_link_is_one_participant_per_page_each_named(conf, guests):
    host = conf.host
    first, second, ids = guests
    assert ids[0] != ids[1]
    people = await until(
        host, f"(p => Object.keys(p).length >= 3 && p)({APP}.state().participants)"
    )
    assert (people[ids[0]]["name"], people[ids[1]]["name"]) == ("Dr. Ana", "Dr. Ben")
    listed = await host.evaluate("document.getElementById('people').textContent")
    assert "Dr. Ana" in listed and "Dr. Ben" in listed
    # A reload of a tab is the same person, who is not asked again.
    await first.reload(wait_until="domcontentloaded")
    await until(first, f"{APP} && {APP}.state().synced", 60)
    assert await first.evaluate("document.getElementById('join').hidden")
    assert await first.evaluate(f"{APP}.state().participant") == ids[0]
    # The people list: role, colour, following, presenting and speaking.
    seq = await second.evaluate(f"{APP}.chat('Can we see the left condyle?')")
    await until(host, f"{APP}.state().seq >= {seq}")
    await until(host, f"document.querySelector({json.dumps(row(ids[1]) + ' .speaking')})")
    text = await host.evaluate(f"document.querySelector({json.dumps(row(ids[1]))}).textContent")
    assert "viewer" in text and "following" in text and "speaking" in text
    assert await host.evaluate(f"!document.querySelector({json.dumps(row(ids[0]) + ' .speaking')})")
    me = await host.evaluate(f"{APP}.state().participant")
    assert "leads the view" in await host.evaluate(
        f"document.querySelector({json.dumps(row(me))}).textContent"
    )
    swatches = await host.evaluate(
        "[...document.querySelectorAll('#people .swatch')].map((s) => s.style.background)"
    )
    assert len(set(swatches)) == len(swatches)  # one colour each


async def test_the_host_hands_the_presenter_role_over_takes_it_back_and_removes(conf, guests):
    host = conf.host
    first, second, (ana, ben) = guests
    # Hand over: Ana presents (she leads the view; Ben now follows her camera).
    await host.click(f"{row(ana)} >> text=Make presenter")
    await until(first, f"{APP}.state().role === 'presenter'")
    await until(first, f"{APP}.state().follow === false")
    assert not await first.is_visible("#follow")
    await until(second, f"{APP}.state().leader === {json.dumps(ana)}")
    await first.evaluate(f"{APP}.lookAt([-250, -150, 160], [40, -25, 95])")
    await until(second, f"(c => Math.abs(c.eye[0] + 250) < 1e-6)({APP}.state().camera)")
    # Ana may now drive playback; her controls say so.
    await until(first, "!document.getElementById('play').disabled")
    # Take it back: Ana is a viewer again, and follows.
    await host.click(f"{row(ana)} >> text=Take back")
    await until(first, f"{APP}.state().role === 'viewer'")
    await until(first, f"{APP}.state().follow === true")
    assert await first.evaluate("document.getElementById('play').disabled")
    # Remove Ben: two clicks (the first asks to confirm), and his page shows why.
    await host.click(f"{row(ben)} >> text=Remove")
    assert await second.evaluate(f"{APP}.state().status") == "live"
    await host.click(f"{row(ben)} >> text=Confirm remove")
    await until(second, f"{APP}.state().fatal === 'kicked'")
    assert await second.is_visible("#fatal")
    assert "removed you" in await second.evaluate("document.getElementById('fatal').textContent")
    assert not await second.is_visible("#view")
    await until(host, f"!document.querySelector({json.dumps(row(ben))})")
    # The host cannot act on itself, and a viewer sees no host actions at all.
    me = await host.evaluate(f"{APP}.state().participant")
    assert (
        await host.evaluate(f"document.querySelectorAll({json.dumps(row(me) + ' button')}).length")
        == 0
    )
    assert await first.evaluate("document.querySelectorAll('#people button').length") == 0


async def test_chat_messages_show_their_time(conf):
    host = conf.host
    seq = await host.evaluate(f"{APP}.chat('Starting with the mandible')")
    await until(host, f"{APP}.state().seq >= {seq}")
    item = await host.evaluate(
        "(li => [li.querySelector('time').textContent, li.querySelector('time').dateTime,"
        " li.textContent])(document.querySelector('#chat li:last-child'))"
    )
    shown, stamp, text = item
    assert re.fullmatch(r"\d\d:\d\d", shown) and "Starting with the mandible" in text
    when = datetime.datetime.fromisoformat(stamp.replace("Z", "+00:00"))
    assert abs((datetime.datetime.now(datetime.UTC) - when).total_seconds()) < 120
    local = when.astimezone()
    assert shown == f"{local.hour:02d}:{local.minute:02d}"
