"""Shared test set-up: offscreen VTK and the optional real-data folder."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# EGL renders without a display and skips VTK's X probe; must be set before VTK makes a window.
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

#: The real-data folder: $LATTICE_SHARED_DATA, else ../shared/data next to the repository.
SHARED_DATA = Path(
    os.environ.get("LATTICE_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data"
)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real-data folder (see PROVENANCE.md there); skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data not present (set LATTICE_SHARED_DATA to its location)")
    return SHARED_DATA


# The session-wide headless Chromium shared by every browser test (tests/web_support.py).
from tests.web_support import browser  # noqa: E402, F401
