"""Provisioning a bot run: the sessions, the demo model and each session's scene (one node per
dragging bot, the jaw track), before any bot joins."""

from __future__ import annotations

import asyncio
import secrets
from typing import Any

import aiohttp

from clients.bots.config import RunConfig, RunError
from clients.bots.metrics import CLOCK
from clients.bots.scenarios import setup_ops
from clients.client import ClientRejected, SessionClient

SETUP_CONCURRENCY = 10  # sessions set up at once before the run


def split_clients(clients: int, sessions: int) -> list[int]:
    base, extra = divmod(clients, sessions)
    return [base + (1 if k < extra else 0) for k in range(sessions)]


async def _upload_model(url: str, token: str) -> str:
    from lattice_core.codec import encode
    from lattice_core.demo import demo_model

    data = await asyncio.to_thread(lambda: encode(demo_model()))
    headers = {"Authorization": f"Bearer {token}"}
    async with (
        aiohttp.ClientSession() as http,
        http.post(url.rstrip("/") + "/api/models", data=data, headers=headers) as resp,
    ):
        body = await resp.json()
        if resp.status not in (200, 201):
            raise RunError(f"uploading the demo model: {resp.status} {body}")
        return body["sha256"]


async def _set_up_scene(url: str, token: str, ops: list[dict]) -> None:
    """Apply the setup ops a session does not have yet (by node and track id), as its host."""
    client = SessionClient(url, token, client_id=f"setup.{secrets.token_hex(4)}", clock=CLOCK)
    try:
        await client.connect(timeout=30.0)
        for op in ops:
            scene = client.scene
            if op.get("node") in scene.nodes and op["type"] == "node.add":
                continue
            if op.get("track") in scene.tracks and op["type"] == "track.add":
                continue
            await client.submit(op)
    finally:
        await client.close()


async def provision(config: RunConfig, minter: Any, sessions: list[str]) -> None:
    """Create the sessions and, on a real server, their scenes."""
    for session in sessions:
        await minter.create_session(session)
    if config.target != "server":
        return
    upload_token = minter.admin_token() or await minter.token(sessions[0], "host", "setup", "setup")
    sha = await _upload_model(config.url, upload_token)
    ops = setup_ops(sha, config.options.draggers)
    gate = asyncio.Semaphore(SETUP_CONCURRENCY)

    async def set_up(session: str) -> None:
        async with gate:
            token = await minter.token(session, "host", "setup", "setup")
            try:
                await _set_up_scene(config.url, token, ops)
            except ClientRejected as exc:
                raise RunError(f"setting up session {session!r}: {exc}") from exc

    await asyncio.gather(*(set_up(s) for s in sessions))
