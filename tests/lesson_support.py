"""The lesson scene in a live test server: the committed assets (scenes/assets/lesson*) stored
and the scene's ops sequenced as the server's own, as ``lattice demo --scene lesson`` does."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from scenes import lesson

ASSETS = Path(__file__).resolve().parents[1] / "scenes" / "assets"


class LocalStage:
    """The three calls :func:`scenes.lesson.build` makes, on a server in this process."""

    def __init__(self, server, session: str) -> None:
        self.server = server
        self.session = session

    async def model(self, name: str) -> str:
        data = (ASSETS / name).read_bytes()
        return (await asyncio.to_thread(self.server.models.put_lat, data)).sha256

    def json(self, name: str) -> dict:
        return json.loads((ASSETS / name).read_text())

    async def submit(self, *ops: dict) -> int:
        room = await self.server.room(self.session)
        last = 0
        for op in ops:
            last = room.submit_system(op)
        await room.wait_committed(last)
        return last


async def build_lesson(server, session: str = "s1") -> dict:
    """Build the lesson scene in ``session`` (which exists and is empty); returns lesson.json."""
    stage = LocalStage(server, session)
    await lesson.build(stage)
    return stage.json("lesson.json")
