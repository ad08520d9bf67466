"""Shared pieces of the web-client tests: the chromium fixture (the browser settings, node and
the static server are in lattice_testkit.web, which bench/web.py uses too).

The golden vectors the JavaScript port is checked against are frozen in tests/golden/v1
(written once by tests/golden/make_golden.py).
"""

from __future__ import annotations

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
