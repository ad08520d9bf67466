"""The WebSocket endpoint: one connection's reader loop, its hello, and its heartbeat.

Each connection runs three things: this module's reader loop (frames in, through the state
table of session.protocol), the connection's writer (session.connection), and a heartbeat.
The heartbeat does not trust a ping alone: a client on a slow link that is reading a backlog
receives the ping only after that backlog, so its pong is late although it is alive. A client is
dead when, for ``2 x heartbeat`` seconds, nothing arrived from it *and* it took none of the bytes
queued for it (:meth:`Connection.delivered`); a ping goes out after ``heartbeat`` seconds of
silence so that an idle client answers. The heartbeat also closes a connection whose token
expires (4001).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from typing import TYPE_CHECKING, Any

import msgpack
from aiohttp import WSMsgType, web

from session.auth import AuthError
from session.connection import Connection
from session.ops import OpRejected, read_id, read_int
from session.protocol import (
    CLOSE_FORBIDDEN,
    CLOSE_GOING_AWAY,
    CLOSE_HELLO_TIMEOUT,
    CLOSE_NO_SESSION,
    CLOSE_NORMAL,
    CLOSE_POLICY,
    CLOSE_PROTOCOL,
    CLOSE_UNAUTHORIZED,
    LEGAL_FRAMES,
    PROTOCOL_VERSION,
    ConnState,
    FrameError,
    Limits,
    TokenBucket,
    decode_frame,
    encode_frame,
    error_frame,
)
from session.room import Room, RoomClosed
from session.service import SERVER_KEY
from session.store import SessionNotFound, StoreError

if TYPE_CHECKING:
    from session.service import SessionServer

MAX_FRAME_ERRORS = 100  # bad frames tolerated on a live connection before it is closed
RATE_CLOSE_FACTOR = 10  # close after this many bursts' worth of frames over the rate
_CLOSED_TYPES = (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED, WSMsgType.ERROR)


async def ws_handler(request: web.Request) -> web.StreamResponse:
    server = request.app[SERVER_KEY]
    limits = server.config.limits
    # compress=False: permessage-deflate would re-encode the shared frame bytes per client.
    # max_msg_size + 1: aiohttp refuses a message of exactly max_msg_size, the protocol only
    # larger ones. autoping=False: pongs reach the reader loop, which feeds the heartbeat.
    ws = web.WebSocketResponse(
        max_msg_size=limits.max_frame + 1, heartbeat=None, autoping=False, compress=False
    )
    await ws.prepare(request)
    transport = request.transport
    if transport is not None and server.config.socket_send_buffer is not None:
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(
                    socket.SOL_SOCKET, socket.SO_SNDBUF, server.config.socket_send_buffer
                )
    conn = Connection(ws, limits, transport=transport, clock=server.clock)
    server.connections.add(conn)
    writer = asyncio.create_task(conn.run_writer(), name="ws-writer")
    heartbeat = asyncio.create_task(_heartbeat(server, conn), name="ws-heartbeat")
    room: Room | None = None
    try:
        room = await _read_loop(server, conn)
    finally:
        heartbeat.cancel()
        if room is not None:
            room.detach(conn)
        conn.close_soon(conn.close_code or CLOSE_NORMAL, conn.close_reason or "bye")
        try:
            await asyncio.wait_for(writer, timeout=5.0)
        except TimeoutError:
            writer.cancel()
            await ws.close()
        server.connections.discard(conn)
    return ws


async def _heartbeat(server: SessionServer, conn: Connection) -> None:
    """Ping a silent client, close a dead one or one whose token expired (module docstring)."""
    interval = server.config.heartbeat
    clock = server.clock
    delivered = conn.delivered()
    progress_at = clock.now()
    pinged_at = -float("inf")
    while conn.state is not ConnState.CLOSING:
        await asyncio.sleep(interval / 2)
        now = clock.now()
        if conn.expires is not None and now >= conn.expires:
            _fatal(conn, CLOSE_UNAUTHORIZED, "expired", "the token of this connection expired")
            return
        taken = conn.delivered()
        if taken > delivered:
            delivered, progress_at = taken, now
        silent = now - conn.last_heard
        if silent >= 2 * interval and now - progress_at >= 2 * interval:
            conn.abort("no answer to the heartbeat")  # a dead peer reads no close frame
            return
        if silent >= interval and now - pinged_at >= interval:
            conn.write_ping()
            pinged_at = now


def _fatal(conn: Connection, close: int, code: str, message: str, **context: Any) -> None:
    conn.send_control(error_frame(code, message, **context))
    conn.close_soon(close, code)


async def _receive(conn: Connection, limits: Limits):
    if conn.state is ConnState.AWAITING_HELLO:
        async with asyncio.timeout(limits.hello_timeout):
            return await conn.ws.receive()
    return await conn.ws.receive()


def _frame_type(data: bytes) -> str | None:
    """The ``t`` of a frame that failed to decode, if it can be read at all (for its error)."""
    with contextlib.suppress(Exception):  # any way the bytes are broken means "unknown"
        unpacker = msgpack.Unpacker(max_buffer_size=max(len(data), 1), max_str_len=64)
        unpacker.feed(data)
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            if key == "t":
                value = unpacker.unpack()
                return value if isinstance(value, str) else None
            unpacker.skip()
    return None


async def _read_loop(server: SessionServer, conn: Connection) -> Room | None:
    limits = server.config.limits
    bucket = TokenBucket(limits.rate, limits.burst, server.clock)
    room: Room | None = None
    bad_frames = 0
    while True:
        try:
            msg = await _receive(conn, limits)
        except TimeoutError:
            _fatal(
                conn,
                CLOSE_HELLO_TIMEOUT,
                "hello_timeout",
                f"no hello within {limits.hello_timeout} s",
            )
            return room
        conn.last_heard = server.clock.now()
        if msg.type in _CLOSED_TYPES:
            return room
        if msg.type is WSMsgType.PING:
            with contextlib.suppress(ConnectionResetError, RuntimeError):
                await conn.ws.pong(msg.data)
            continue
        if msg.type is WSMsgType.PONG or conn.state is ConnState.CLOSING:
            continue
        conn.frames_in += 1
        if room is not None and room.failed is not None:
            return room
        if msg.type != WSMsgType.BINARY:
            frame_error = FrameError(
                "bad_frame", "text frames are not accepted; send binary msgpack"
            )
        elif not bucket.allow():
            conn.rate_limited += 1
            if conn.rate_limited > RATE_CLOSE_FACTOR * limits.burst:
                _fatal(conn, CLOSE_POLICY, "rate_limited", "too many frames over the rate limit")
                return room
            _refuse_over_rate(conn, msg.data, limits)
            continue
        else:
            try:
                frame = decode_frame(msg.data, limits)
                frame_error = None
            except FrameError as exc:
                frame_error = exc
        if frame_error is not None:
            bad_frames += 1
            data = msg.data if isinstance(msg.data, bytes) else b""
            context = {"frame": _frame_type(data)}
            if conn.state is ConnState.AWAITING_HELLO:
                _fatal(conn, CLOSE_PROTOCOL, frame_error.code, frame_error.message, **context)
                return room
            conn.send_control(error_frame(frame_error.code, frame_error.message, **context))
            if bad_frames > MAX_FRAME_ERRORS:
                _fatal(conn, CLOSE_PROTOCOL, "too_many_errors", "too many malformed frames")
                return room
            continue
        kind = frame["t"]
        if kind not in LEGAL_FRAMES[conn.state]:
            legal = " or ".join(sorted(LEGAL_FRAMES[conn.state]))
            message = f"expected {legal}, got {kind} in {conn.state.value}"
            if conn.state is ConnState.AWAITING_HELLO:
                _fatal(conn, CLOSE_PROTOCOL, "illegal_frame", message, frame=kind)
                return room
            conn.send_control(error_frame("illegal_frame", message, frame=kind))
            continue
        if kind == "hello":
            room = await _hello(server, conn, frame)
            if room is None:
                return None
        elif kind == "op":
            assert room is not None
            room.submit(conn, frame.get("cseq"), frame.get("op"))
        elif kind == "eph":
            assert room is not None
            try:
                room.ephemeral(conn, frame)
            except OpRejected as exc:
                conn.send_control(error_frame(exc.code, exc.message, frame="eph"))
        elif kind == "ping":
            conn.send_control(
                encode_frame(
                    {
                        "t": "pong",
                        "id": frame.get("id") if isinstance(frame.get("id"), int) else None,
                        "ct": frame.get("ct") if isinstance(frame.get("ct"), float | int) else None,
                        "st": server.clock.now(),
                    }
                )
            )
        elif kind == "resync":
            conn.request_resync()
        else:  # bye
            conn.close_soon(CLOSE_NORMAL, "bye")
            return room


def _refuse_over_rate(conn: Connection, data: bytes, limits: Limits) -> None:
    """Tell the client a frame was dropped. A dropped op is named by its cseq (its sender waits
    for an answer); other frames are reported on the first and every burst-th drop."""
    message = f"more than {limits.rate:g} frames/s; frame dropped"
    try:
        frame = decode_frame(data, limits)
    except FrameError:
        frame = {}
    cseq = frame.get("cseq")
    if frame.get("t") == "op" and isinstance(cseq, int) and not isinstance(cseq, bool):
        conn.send_control(error_frame("rate_limited", message, cseq=cseq))
    elif conn.rate_limited == 1 or conn.rate_limited % limits.burst == 0:
        conn.send_control(error_frame("rate_limited", message, frame=frame.get("t")))


async def _hello(server: SessionServer, conn: Connection, frame: dict) -> Room | None:
    """Authenticate and attach; on failure queue the error, close, and return None."""
    try:
        if frame.get("v") != PROTOCOL_VERSION:
            raise OpRejected("bad_version", f"v={frame.get('v')!r}; this server speaks v=1")
        client = read_id(frame.get("client"), "client")
        resume = frame.get("resume")
        if resume is not None:
            if not isinstance(resume, list) or len(resume) != 2:
                raise OpRejected("wrong_type", "resume must be [epoch, seq] or nil")
            resume = (read_int(resume[0], "resume[0]", 0), read_int(resume[1], "resume[1]", 0))
        inline_models = frame.get("inline_models", False)
        if not isinstance(inline_models, bool):
            raise OpRejected("wrong_type", "inline_models must be a boolean")
    except OpRejected as exc:
        _fatal(conn, CLOSE_PROTOCOL, exc.code, exc.message, frame="hello")
        return None
    try:
        claims = server.signer.verify(frame.get("token"))
        if claims.is_admin:
            raise AuthError("bad_token", "an admin token cannot join a session")
    except AuthError as exc:
        _fatal(conn, CLOSE_UNAUTHORIZED, exc.code, exc.message, frame="hello")
        return None
    try:
        room = await server.room(claims.session)
    except SessionNotFound:
        _fatal(
            conn,
            CLOSE_NO_SESSION,
            "no_session",
            f"session {claims.session!r} does not exist",
            frame="hello",
        )
        return None
    except StoreError as exc:  # the store is unreachable: come back later
        _fatal(conn, CLOSE_GOING_AWAY, "unavailable", str(exc), frame="hello")
        return None
    try:  # reusable links and self-named guests (auth.Claims.join_identity)
        participant, name = claims.join_identity(frame.get("name"), frame.get("guest"), client)
    except OpRejected as exc:
        _fatal(conn, CLOSE_PROTOCOL, exc.code, exc.message, frame="hello")
        return None
    conn.session = claims.session
    conn.participant = participant
    conn.client_id = client
    conn.token_role = claims.role
    conn.expires = claims.expires
    conn.state = ConnState.LIVE
    try:
        await room.admit(conn, name, claims.role, resume)
    except OpRejected as exc:
        conn.state = ConnState.AWAITING_HELLO
        _fatal(conn, CLOSE_FORBIDDEN, exc.code, exc.message, frame="hello")
        return None
    except RoomClosed as exc:
        _fatal(conn, CLOSE_GOING_AWAY, "unavailable", str(exc), frame="hello")
        return None
    if inline_models:
        await server.send_inline_models(conn, room)
    room.send_presence(conn)  # after the models frame, which must follow the snapshot
    return room
