"""What a scene module builds its session with: :class:`Stage`, and :func:`build_scene`.

The stage works in the server's own process (the scene is built right after the server
starts, before anyone joins): models go into the model store, volumes through the same parse
job as an upload (``session.volume_api.attach_volume``, with the readers' limits), and ops are
the server's own (author ``@server``), durable before :meth:`Stage.submit` returns.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
from pathlib import Path

from session.service import SessionServer
from session.store import SessionExists
from session.volumes import VolumeEntry

ASSETS = Path(__file__).resolve().parent / "assets"


class SceneError(RuntimeError):
    """A scene could not be built (a missing asset, a volume that does not parse)."""


class Stage:
    """The session a scene fills, and the means to fill it.

    Args:
        server: the running server's state.
        session: the scene's session id (exists, empty).
        name: the scene's name (for progress lines).
    """

    def __init__(self, server: SessionServer, session: str, name: str) -> None:
        self.server = server
        self.session = session
        self.name = name

    def say(self, line: str) -> None:
        """A progress line on stderr."""
        print(f"lattice demo: {self.name}: {line}", file=sys.stderr, flush=True)

    def asset(self, name: str) -> Path:
        """The path of ``scenes/assets/<name>``; SceneError naming the rebuild command when it
        is missing."""
        path = ASSETS / name
        if not path.is_file():
            raise SceneError(
                f"asset {name} is missing from {ASSETS}; rebuild the assets from ../shared/data "
                "with `python -m scenes.build_assets`"
            )
        return path

    def json(self, name: str) -> dict:
        """An asset read as JSON."""
        return json.loads(self.asset(name).read_text())

    async def model(self, name: str) -> str:
        """Store a ``.lat`` asset as a model of the server; returns its sha256."""
        data = await asyncio.to_thread(self.asset(name).read_bytes)
        entry = await asyncio.to_thread(self.server.models.put_lat, data)
        return entry.sha256

    async def volume(self, name: str, *, modality: str | None = None) -> VolumeEntry:
        """Parse a volume asset in a job (as an upload would be) and store it; returns its
        entry. SceneError with the reader's message when it does not parse."""
        from session.volume_api import attach_volume

        self.say(f"parsing {name}")
        job = attach_volume(self.server, self.session, self.asset(name), modality=modality)
        await self.server.jobs.wait(job)
        if job.state != "done" or job.result is None:
            raise SceneError(f"{name}: {job.error}")
        entry = self.server.volumes.entry(job.result["sha256"])
        assert entry is not None
        return entry

    async def submit(self, *ops: dict) -> int:
        """Sequence ``ops`` as the server's own, in order; returns the last seq once durable.
        Raises OpRejected (naming the field) for an op that does not fit."""
        room = await self.server.room(self.session)
        last = 0
        for op in ops:
            last = room.submit_system(op)
        await room.wait_committed(last)
        return last


async def build_scene(server: SessionServer, name: str) -> str:
    """Build scene ``name`` in its session (once: a session that already has content is left
    as it is); returns the session id. Raises SceneMissing, SceneError, OpRejected."""
    import scenes

    module = scenes.load(name)
    session = scenes.session_of(name)
    with contextlib.suppress(SessionExists):
        await server.create_session(session, name=module.TITLE, scene=name)
    room = await server.room(session)
    if room.scene.nodes or room.scene.parts:
        return session  # built by an earlier start
    await module.build(Stage(server, session, name))
    return session
