"""The abusive client of the ``abuse`` scenario: probes the server's defences over raw frames.

Each probe sends what a buggy or hostile client might (malformed msgpack, frames over the
limits, frames in the wrong state, a flood over the rate limit) and compares the server's answer
with what docs/protocol.md (sections 2, 8 and 9) promises: an ``error`` frame with a given code,
or a close with a given close code. Sizes and rates come from the limits the server announces
in ``welcome``, so the probes hold for any configuration.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
from typing import Any

import aiohttp
import msgpack

from session.ops import IDENTITY
from session.protocol import (
    CLOSE_POLICY,
    CLOSE_PROTOCOL,
    CLOSE_TOO_BIG,
    PROTOCOL_VERSION,
    encode_frame,
)

TIMEOUT = 10.0  # seconds to wait for any one answer
_ids = itertools.count(1)


class _Raw:
    """One raw WebSocket connection of the abuser."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.limits: dict[str, Any] = {}

    async def answer(self) -> tuple[str, Any]:
        """The next error frame as ("error", frame) or the close as ("close", code), skipping
        the session's traffic (ops, ephemeral frames, snapshots)."""
        async with asyncio.timeout(TIMEOUT):
            while True:
                msg = await self.ws.receive()
                if msg.type == aiohttp.WSMsgType.CLOSE:
                    return "close", msg.data
                if msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
                    return "close", self.ws.close_code
                if msg.type == aiohttp.WSMsgType.ERROR:
                    return "close", self.ws.close_code
                if msg.type != aiohttp.WSMsgType.BINARY:
                    continue
                frame = msgpack.unpackb(msg.data, raw=False)
                if frame.get("t") == "error":
                    return "error", frame

    async def close_code(self) -> int | None:
        """Read until the server closes; its close code."""
        while True:
            kind, value = await self.answer()
            if kind == "close":
                return value


async def _open(http: aiohttp.ClientSession, ws_url: str, token: str | None) -> _Raw:
    ws = await http.ws_connect(ws_url, max_msg_size=0, autoclose=True)
    raw = _Raw(ws)
    if token is not None:
        hello = {
            "t": "hello",
            "v": PROTOCOL_VERSION,
            "token": token,
            "client": f"abuser.{next(_ids)}",
        }
        await ws.send_bytes(encode_frame(hello))
        async with asyncio.timeout(TIMEOUT):
            while True:
                msg = await ws.receive()
                if msg.type != aiohttp.WSMsgType.BINARY:
                    raise ConnectionError(f"no welcome: {msg.type} {msg.data!r}")
                frame = msgpack.unpackb(msg.data, raw=False)
                if frame.get("t") == "welcome":
                    raw.limits = frame["limits"]
                    break
                if frame.get("t") == "error":
                    raise ConnectionError(f"hello refused: {frame}")
    return raw


def _nested(depth: int) -> Any:
    value: Any = 1
    for _ in range(depth):
        value = [value]
    return value


def _malformed_cases(limits: dict) -> list[tuple[str, bytes | str, dict]]:
    """(probe name, frame bytes or text, expected fields of the error frame)."""
    nan_pose = [*IDENTITY[:3], float("nan"), *IDENTITY[4:]]
    return [
        ("not msgpack", b"\xc1\x00", {"code": "malformed"}),
        ("trailing bytes", encode_frame({"t": "ping"}) + b"\x00", {"code": "malformed"}),
        (
            "extension type",
            msgpack.packb({"t": "ping", "x": msgpack.ExtType(1, b"zz")}),
            {"code": "malformed"},
        ),
        (
            "string over max_str",
            encode_frame({"t": "ping", "x": "a" * (limits["max_str"] + 1)}),
            {"code": "malformed"},
        ),
        ("not a map", encode_frame([1, 2, 3]), {"code": "bad_frame"}),  # type: ignore[arg-type]
        ("unknown frame type", encode_frame({"t": "launch"}), {"code": "bad_frame"}),
        ("text frame", "hello as text", {"code": "bad_frame"}),
        (
            "nesting over max_depth",
            encode_frame({"t": "ping", "x": _nested(limits["max_depth"] + 1)}),
            {"code": "too_deep"},
        ),
        ("hello when live", encode_frame({"t": "hello", "v": 1}), {"code": "illegal_frame"}),
        (
            "unknown op type",
            encode_frame({"t": "op", "cseq": 1, "op": {"type": "node.nuke"}}),
            {"code": "unknown_type", "cseq": 1},
        ),
        (
            "NaN in a transform",
            encode_frame(
                {
                    "t": "op",
                    "cseq": 2,
                    "op": {"type": "node.transform", "node": "n0", "transform": nan_pose},
                }
            ),
            {"code": "not_finite", "cseq": 2},
        ),
        (
            "viewer edits a node",
            encode_frame(
                {
                    "t": "op",
                    "cseq": 3,
                    "op": {"type": "node.transform", "node": "n0", "transform": list(IDENTITY)},
                }
            ),
            {"code": "forbidden", "cseq": 3},
        ),
        (
            "viewer drags",
            encode_frame({"t": "eph", "kind": "drag", "node": "n0", "transform": list(IDENTITY)}),
            {"code": "forbidden", "frame": "eph"},
        ),
        (
            "unknown ephemeral kind",
            encode_frame({"t": "eph", "kind": "laser"}),
            {"code": "unknown_type"},
        ),
    ]


def _result(probe: str, expected: str, got: str) -> dict:
    return {"probe": probe, "expected": expected, "got": got, "ok": expected == got}


def _describe(kind: str, value: Any) -> str:
    if kind == "close":
        return f"close {value}"
    return f"error {value.get('code')}" + (f" cseq={value['cseq']}" if "cseq" in value else "")


async def run_probes(url: str, token: str) -> dict:
    """Run every probe against the server at ``url`` with a viewer ``token`` of a session whose
    scene has node ``n0``. Returns ``{"ok": bool, "probes": [{probe, expected, got, ok}]}``."""
    ws_url = url.replace("http", "ws", 1).rstrip("/") + "/ws"
    results: list[dict] = []
    async with aiohttp.ClientSession() as http:
        raw = await _open(http, ws_url, token)
        limits = raw.limits
        # 1. Malformed and refused frames: one error each, and the connection stays up.
        for name, data, expected in _malformed_cases(limits):
            if isinstance(data, str):
                await raw.ws.send_str(data)
            else:
                await raw.ws.send_bytes(data)
            kind, value = await raw.answer()
            want = (
                "error "
                + expected["code"]
                + (f" cseq={expected['cseq']}" if "cseq" in expected else "")
            )
            results.append(_result(name, want, _describe(kind, value)))
        await raw.ws.send_bytes(encode_frame({"t": "ping", "id": 7}))
        results.append(_result("still served after bad frames", "pong", await _pong(raw)))
        await raw.ws.close()

        # 2. More than 100 bad frames on one connection: too_many_errors, close 4002.
        raw = await _open(http, ws_url, token)
        for _ in range(101):
            await raw.ws.send_bytes(b"\xc1")
        results.append(
            _result("101 bad frames", f"close {CLOSE_PROTOCOL}", f"close {await raw.close_code()}")
        )

        # 3. A frame over max_frame: the WebSocket layer closes with 1009.
        raw = await _open(http, ws_url, token)
        await raw.ws.send_bytes(b"\x00" * (limits["max_frame"] + 1))
        results.append(
            _result(
                "frame over max_frame", f"close {CLOSE_TOO_BIG}", f"close {await raw.close_code()}"
            )
        )

        # 4. A frame before hello: illegal_frame, close 4002.
        raw = await _open(http, ws_url, None)
        await raw.ws.send_bytes(encode_frame({"t": "ping"}))
        kind, value = await raw.answer()
        results.append(_result("ping before hello", "error illegal_frame", _describe(kind, value)))
        results.append(
            _result(
                "ping before hello closes",
                f"close {CLOSE_PROTOCOL}",
                f"close {await raw.close_code()}",
            )
        )

        # 5. A flood far over the rate: rate_limited, then close 1008 past 10 x burst drops.
        raw = await _open(http, ws_url, token)
        flood = int(11 * limits["burst"] + 2 * limits["rate"]) + 100
        frame = encode_frame({"t": "eph", "kind": "pointer", "anchor": None})
        with contextlib.suppress(ConnectionError, RuntimeError, aiohttp.ClientError):
            for _ in range(flood):
                await raw.ws.send_bytes(frame)
        kind, value = await raw.answer()
        results.append(
            _result(f"{flood} frames at once", "error rate_limited", _describe(kind, value))
        )
        results.append(
            _result("flood closes", f"close {CLOSE_POLICY}", f"close {await raw.close_code()}")
        )
    return {"ok": all(r["ok"] for r in results), "probes": results}


async def _pong(raw: _Raw) -> str:
    async with asyncio.timeout(TIMEOUT):
        while True:
            msg = await raw.ws.receive()
            if msg.type != aiohttp.WSMsgType.BINARY:
                return f"{msg.type.name}"
            frame = msgpack.unpackb(msg.data, raw=False)
            if frame.get("t") in ("pong", "error"):
                return frame["t"] if frame["t"] == "pong" else _describe("error", frame)
