"""The demo scenes: one session per clinical application, built from real anatomy.

A scene is a module ``scenes/<name>.py`` listed in :data:`SCENES`, with three attributes:

- ``TITLE``: one line, what a surgeon sees (the session's name);
- ``ABOUT``: a few sentences for the join page and the start-up output;
- ``async def build(stage: scenes.stage.Stage) -> None``: fills the empty session through the
  stage (models and volumes from ``scenes/assets/``, then ops), on a running server.

``lattice demo --scene NAME`` (and ``lattice serve --demo``) starts the server and builds the
scene in a session of its own, ``demo-<name>``, once: a later start finds it built and only
prints its links. ``--scene all`` builds every scene whose module exists, so a scene that is
listed but not written yet is skipped, and named when asked for alone. Assets are rebuilt from
``../shared/data`` by ``python -m scenes.build_assets`` (see scenes/assets/NOTICE.md).
"""

from __future__ import annotations

import importlib
from types import ModuleType

#: The scenes, in the order ``all`` builds them; a new scene is a module and a name here.
SCENES = ("ct", "jaw", "lesson")


class SceneMissing(LookupError):
    """A listed scene whose module has not been written yet."""


def load(name: str) -> ModuleType:
    """The module of scene ``name``. Raises SceneMissing when it does not exist (an import
    error inside an existing module propagates as it is)."""
    if name not in SCENES:
        raise KeyError(f"scene {name!r} is not one of {', '.join(SCENES)}")
    try:
        return importlib.import_module(f"scenes.{name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"scenes.{name}":
            raise
        missing = f"scene {name!r} is not built yet (scenes/{name}.py is missing)"
        raise SceneMissing(missing) from None


def available() -> list[str]:
    """The listed scenes whose module exists, in :data:`SCENES` order."""
    out = []
    for name in SCENES:
        try:
            load(name)
        except SceneMissing:
            continue
        out.append(name)
    return out


def session_of(name: str) -> str:
    """The session id a scene is built in."""
    return f"demo-{name}"
