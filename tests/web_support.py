"""The chromium fixture of the web-client tests (the browser settings, the static server and what
a page load costs are in lattice_testkit, which bench/web.py uses too). The golden vectors the
JavaScript port is checked against are frozen in tests/golden/v1 (tests/golden/make_golden.py).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio
from PIL import Image

from lattice_testkit.web import CHROMIUM, CHROMIUM_ARGS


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


async def canvas_pixels(page) -> np.ndarray:
    """(H, W, 3) uint8 of the conference view's canvas as the page shows it."""
    return np.asarray(Image.open(io.BytesIO(await page.locator("#view").screenshot())))[..., :3]
