"""A minimal aiohttp broadcast relay: the floor that bench/load.py compares the server with.

    .venv/bin/python bench/relay.py [--port 0] [--nodes 1]

It speaks just enough of docs/protocol.md for an unmodified SessionClient (and so the same
bots) to join and send the same frames: ``hello`` -> ``welcome`` + ``snapshot`` (or, with
``resume``, the relayed records after the client's seq, kept in memory); ``eph`` is
stamped (``by``, ``ts``) and sent to every other member of the session; ``op`` is stamped
(``seq``, ``ts``, ``by``, ``client``, ``cseq``; ``at`` for playback) and sent in an ``ops``
frame to every member, then acked (a resend of a relayed (client, cseq) is only acked, so the
reconnect storm does not apply ops twice); ``ping`` -> ``pong``; ``resync`` -> the snapshot.

What it leaves out is what the server costs: no token check (the token's payload is read, not
verified), no validation, no roles, no scene (the snapshot is the fixed scene the bots start
from, built once by the same setup ops), no op log and no fsync, no send queues (each frame
is written to each socket in turn, so one slow reader holds up the sender's whole fan-out), no
heartbeat, no rate limit. Every frame is still encoded once and the same bytes go to every
receiver, as the server does.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import hashlib
import json
import signal
import sys
import time
from pathlib import Path

import msgpack
from aiohttp import WSMsgType, web

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.bots.scenarios import setup_ops  # noqa: E402
from session.protocol import PROTOCOL_VERSION, Limits, encode_frame, ops_frame  # noqa: E402


class _Room:
    __slots__ = ("members", "records", "seen")

    def __init__(self) -> None:
        self.members: set[web.WebSocketResponse] = set()
        self.records: list[bytes] = []  # every relayed record, for resumes (memory only)
        self.seen: dict[tuple[str, int], int] = {}  # (client, cseq) -> seq: resends once

    @property
    def seq(self) -> int:
        return len(self.records)


def _claims(token: object) -> dict:
    body = str(token).partition(".")[0]
    return json.loads(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)))


async def build_scene(nodes: int) -> bytes:
    """The canonical bytes of the scene every session starts from: the bots' setup ops,
    sequenced by a real Room over an in-memory log (so the relay needs no scene code)."""
    from lattice_core.codec import encode
    from lattice_core.demo import demo_model
    from session.clock import MonotonicClock
    from session.models import model_entry
    from session.room import Room
    from session.scene import encode_scene
    from session.store import MemoryOpLog

    mesh = demo_model()
    data = encode(mesh)
    sha = hashlib.sha256(data).hexdigest()
    info = model_entry(mesh, sha, len(data)).counts()
    store = MemoryOpLog()
    await store.create_session("relay", created=0.0)
    room = await Room.open("relay", store, MonotonicClock(), lambda _kind, _sha: info)
    last = 0
    for op in setup_ops(sha, nodes):
        last = room.submit_system(op)
    await room.wait_committed(last)
    scene = encode_scene(room.committed_scene)
    await room.close()
    return scene


def create_relay_app(scene: bytes) -> web.Application:
    rooms: dict[str, _Room] = {}
    limits = Limits().to_wire()
    clock = time.monotonic
    wall0 = time.time() - clock()

    def snapshot(seq: int) -> bytes:
        return encode_frame(
            {"t": "snapshot", "epoch": 1, "seq": seq, "scene": msgpack.unpackb(scene)}
        )

    async def handler(request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(max_msg_size=limits["max_frame"], compress=False)
        await ws.prepare(request)
        room: _Room | None = None
        who = ("", "")
        try:
            async for msg in ws:
                if msg.type != WSMsgType.BINARY:
                    continue
                frame = msgpack.unpackb(msg.data, raw=False)
                kind = frame.pop("t", None)
                now = wall0 + clock()
                if kind == "eph" and room is not None:
                    data = encode_frame({"t": "eph", "by": who[0], "ts": now, **frame})
                    for other in list(room.members):
                        if other is not ws:
                            with contextlib.suppress(ConnectionError, RuntimeError):
                                await other.send_bytes(data)
                elif kind == "op" and room is not None:
                    seq = room.seen.get((who[1], frame["cseq"]))
                    if seq is not None:  # a resend after a reconnect: ack it, do not relay it
                        ack = {"t": "ack", "cseq": frame["cseq"], "seq": seq, "dup": True}
                        await ws.send_bytes(encode_frame(ack))
                        continue
                    room.seen[(who[1], frame["cseq"])] = room.seq + 1
                    record = dict(frame["op"])
                    if record["type"].startswith("playback."):
                        record.setdefault("at", now)
                    record.update(
                        seq=room.seq + 1, ts=now, by=who[0], client=who[1], cseq=frame["cseq"]
                    )
                    room.records.append(msgpack.packb(record))
                    data = ops_frame(room.records[-1:])
                    for other in list(room.members):
                        with contextlib.suppress(ConnectionError, RuntimeError):
                            await other.send_bytes(data)
                    await ws.send_bytes(
                        encode_frame({"t": "ack", "cseq": frame["cseq"], "seq": room.seq})
                    )
                elif kind == "hello":
                    claims = _claims(frame.get("token"))
                    room = rooms.setdefault(claims["s"], _Room())
                    who = (claims["p"], frame.get("client"))
                    resume = frame.get("resume")
                    tail = resume is not None and 0 <= resume[1] <= room.seq
                    welcome = {
                        "t": "welcome",
                        "v": PROTOCOL_VERSION,
                        "session": claims["s"],
                        "participant": claims["p"],
                        "role": claims["r"],
                        "epoch": 1,
                        "head": room.seq,
                        "server_time": now,
                        "mode": "resume" if tail else "snapshot",
                        "limits": limits,
                    }
                    await ws.send_bytes(encode_frame(welcome))
                    if tail:
                        if resume[1] < room.seq:
                            await ws.send_bytes(ops_frame(room.records[resume[1] :]))
                    else:
                        await ws.send_bytes(snapshot(room.seq))
                    room.members.add(ws)
                elif kind == "ping":
                    pong = {"t": "pong", "id": frame.get("id"), "ct": frame.get("ct"), "st": now}
                    await ws.send_bytes(encode_frame(pong))
                elif kind == "resync" and room is not None:
                    await ws.send_bytes(snapshot(room.seq))
                elif kind == "bye":
                    break
        finally:
            if room is not None:
                room.members.discard(ws)
        return ws

    async def health(request: web.Request) -> web.Response:
        return web.json_response({"ok": True, "rooms": len(rooms)})

    app = web.Application()
    app.router.add_get("/ws", handler)
    app.router.add_get("/api/health", health)
    return app


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (0: any)")
    parser.add_argument("--nodes", type=int, default=1, help="nodes in the start scene (draggers)")
    args = parser.parse_args()
    app = create_relay_app(await build_scene(args.nodes))
    runner = web.AppRunner(app, handle_signals=False)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", args.port)
    await site.start()
    port = runner.addresses[0][1]
    print(f"relay: listening on http://127.0.0.1:{port}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await runner.cleanup()


if __name__ == "__main__":
    asyncio.run(main())
