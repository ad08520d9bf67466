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


#: Test files that only compute (conversion, rounding, reconstruction, readers, asset rebuilds,
#: bounded decoders in measured child processes): no latency, no deadline, no server a client
#: times. `make test` runs them on every core (pytest-xdist, ``-m compute -n auto``), then the
#: rest on a quiet machine, where the latency and failover assertions hold their margins.
COMPUTE_FILES = frozenset(
    {
        "test_cli.py",
        "test_closest.py",
        "test_codec.py",
        "test_codec_limits.py",
        "test_convert.py",
        "test_dense.py",
        "test_jaw_scene.py",
        "test_layering.py",
        "test_lesson_scene.py",
        "test_motion_import.py",
        "test_replay_limits.py",
        "test_rounding.py",
        "test_scenes.py",
        "test_simplify.py",
        "test_volume_alignment.py",
        "test_volume_limits.py",
        "test_volume_readers.py",
        "test_volume_realdata.py",
        "test_volume_surface.py",
        "test_x3d.py",
    }
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.name in COMPUTE_FILES:
            item.add_marker(pytest.mark.compute)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real-data folder (see PROVENANCE.md there); skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data not present (set LATTICE_SHARED_DATA to its location)")
    return SHARED_DATA


# The session-wide headless Chromium shared by every browser test (tests/web_support.py), and
# the server fixtures many modules use (tests/server_support.py; a module may define its own).
from tests.server_support import demo_lat, http, running  # noqa: E402, F401
from tests.web_support import browser  # noqa: E402, F401
