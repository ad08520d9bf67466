"""Wire protocol: frame types, limits, the connection state machine and msgpack framing.

Every WebSocket message is one binary msgpack map with a string field ``t`` naming the frame
type (docs/protocol.md lists every frame and field). :func:`decode_frame` is the only way bytes
from a client become Python objects: it checks the size before unpacking, unpacks with explicit
length limits, rejects extension types and nesting deeper than ``max_depth``, and raises only
:class:`FrameError`.

Server frames that carry ops are assembled from pre-encoded records (:func:`ops_frame`), so each
op is encoded once and the same bytes go to every client.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import msgpack

from session.clock import Clock

PROTOCOL_VERSION = 1

# Close codes (RFC 6455 range 4000-4999 is ours).
CLOSE_NORMAL = 1000
CLOSE_GOING_AWAY = 1001
CLOSE_POLICY = 1008  # rate limit exceeded persistently
CLOSE_TOO_BIG = 1009
CLOSE_UNAUTHORIZED = 4001  # bad, forged or expired token
CLOSE_PROTOCOL = 4002  # frame not legal in the connection's state
CLOSE_FORBIDDEN = 4003  # kicked
CLOSE_NO_SESSION = 4004
CLOSE_HELLO_TIMEOUT = 4008

#: Close codes after which a client must not reconnect by itself (docs/protocol.md section 9);
#: the server sends them in ``welcome``, so clients need no copy of their own.
FATAL_CLOSE_CODES = (
    CLOSE_NORMAL,
    CLOSE_TOO_BIG,
    CLOSE_UNAUTHORIZED,
    CLOSE_PROTOCOL,
    CLOSE_FORBIDDEN,
    CLOSE_NO_SESSION,
)


@dataclass(frozen=True)
class Limits:
    """Per-connection limits. The server announces them in ``welcome``.

    max_frame: bytes per WebSocket message (aiohttp ``max_msg_size``); 256 KB as in Fluid's
        and Colyseus's practice, enough for a 2,000-keyframe track.
    max_str / max_bin / max_array / max_map: msgpack length caps per object.
    max_depth: nesting depth of containers (a frame map is depth 1).
    rate / burst: token bucket of frames per second per connection.
    send_queue_bytes: durable bytes queued for one client before it is moved to resync.
    eph_queue: ephemeral frames queued for one client; the oldest is dropped past it.
    hello_timeout: seconds a new connection may take to send ``hello``.
    resync_interval: seconds between two snapshots a client asks for with ``resync``; asks in
        between are coalesced into one snapshot at the end of the interval.
    """

    max_frame: int = 256 * 1024
    max_str: int = 16 * 1024
    max_bin: int = 1024
    max_array: int = 20_000
    max_map: int = 64
    max_depth: int = 16
    rate: float = 120.0
    burst: int = 240
    send_queue_bytes: int = 1 << 20
    eph_queue: int = 256
    hello_timeout: float = 10.0
    resync_interval: float = 2.0

    def to_wire(self) -> dict:
        return asdict(self)


class ConnState(enum.Enum):
    AWAITING_HELLO = "AWAITING_HELLO"
    LIVE = "LIVE"
    CLOSING = "CLOSING"


CLIENT_FRAMES = ("hello", "op", "eph", "ping", "resync", "bye")
SERVER_FRAMES = ("welcome", "snapshot", "ops", "models", "ack", "error", "eph", "pong")

# Frames a client may send in each state; anything else is answered with an error and, before
# hello, closes the connection (CLOSE_PROTOCOL).
LEGAL_FRAMES: dict[ConnState, frozenset[str]] = {
    ConnState.AWAITING_HELLO: frozenset({"hello"}),
    ConnState.LIVE: frozenset({"op", "eph", "ping", "resync", "bye"}),
    ConnState.CLOSING: frozenset(),
}


class FrameError(ValueError):
    """A frame could not be decoded or is not acceptable; ``code`` as in docs/protocol.md."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def _no_ext(code: int, data: bytes) -> Any:
    raise FrameError("malformed", f"msgpack extension type {code} is not allowed")


def _check_depth(obj: Any, max_depth: int) -> None:
    stack = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            if depth > max_depth:
                raise FrameError("too_deep", f"frame nests deeper than {max_depth} levels")
            stack.extend((v, depth + 1) for v in item.values())
        elif isinstance(item, list):
            if depth > max_depth:
                raise FrameError("too_deep", f"frame nests deeper than {max_depth} levels")
            stack.extend((v, depth + 1) for v in item if isinstance(v, dict | list))


def decode_frame(data: bytes, limits: Limits) -> dict:
    """Decode one client frame. Accepts untrusted input.

    Returns a dict with a str ``t`` among :data:`CLIENT_FRAMES`.

    Raises:
        FrameError: ``too_big`` (checked before unpacking), ``malformed`` (not msgpack, trailing
        bytes, a length over a limit, an extension type, a non-string map key), ``too_deep``, or
        ``bad_frame`` (not a map, no or unknown ``t``).
    """
    if len(data) > limits.max_frame:
        raise FrameError("too_big", f"frame is {len(data)} bytes; the limit is {limits.max_frame}")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=limits.max_str,
            max_bin_len=limits.max_bin,
            max_array_len=limits.max_array,
            max_map_len=limits.max_map,
            max_ext_len=0,
            ext_hook=_no_ext,
        )
    except FrameError:
        raise
    except msgpack.ExtraData as exc:
        raise FrameError(
            "malformed", f"frame has trailing bytes after the msgpack object: {exc}"
        ) from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise FrameError("malformed", f"frame is not valid msgpack within limits: {exc}") from exc
    if not isinstance(obj, dict):
        raise FrameError("bad_frame", f"frame is a {type(obj).__name__}, not a map")
    _check_depth(obj, limits.max_depth)
    kind = obj.get("t")
    if kind not in CLIENT_FRAMES:
        raise FrameError("bad_frame", f"frame type t={kind!r} is not one of {CLIENT_FRAMES}")
    return obj


def encode_frame(frame: dict) -> bytes:
    """Encode a frame map (server or client side)."""
    return msgpack.packb(frame, use_bin_type=True)


def decode_server_frame(data: bytes) -> dict:
    """Decode a frame from the server (client side; the server is trusted for size)."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_no_ext)
    except FrameError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise FrameError("malformed", f"server frame is not valid msgpack: {exc}") from exc
    if not isinstance(obj, dict) or obj.get("t") not in SERVER_FRAMES:
        raise FrameError("bad_frame", "server frame is not a map with a known 't'")
    return obj


_PACKER = msgpack.Packer(use_bin_type=True)
_OPS_PREFIX = b"\x82" + _PACKER.pack("t") + _PACKER.pack("ops") + _PACKER.pack("ops")


def encode_record(record: dict) -> bytes:
    """Bytes of one sequenced op record; stored in the log and spliced into ``ops`` frames."""
    return msgpack.packb(record, use_bin_type=True)


def ops_frame(records: Iterable[bytes]) -> bytes:
    """``{"t": "ops", "ops": [record, ...]}`` from pre-encoded records, without re-encoding."""
    items = list(records)
    return _OPS_PREFIX + _PACKER.pack_array_header(len(items)) + b"".join(items)


def snapshot_frame(epoch: int, seq: int, scene_bytes: bytes) -> bytes:
    """``{"t": "snapshot", "epoch", "seq", "scene"}`` around the canonical scene bytes."""
    return (
        b"\x84"
        + _PACKER.pack("t")
        + _PACKER.pack("snapshot")
        + _PACKER.pack("epoch")
        + _PACKER.pack(epoch)
        + _PACKER.pack("seq")
        + _PACKER.pack(seq)
        + _PACKER.pack("scene")
        + scene_bytes
    )


def error_frame(code: str, message: str, **context: Any) -> bytes:
    """``{"t": "error", "code", "message", ...}``; context is e.g. ``cseq`` or ``frame``."""
    return encode_frame({"t": "error", "code": code, "message": message, **context})


class TokenBucket:
    """Frames-per-second limiter: ``rate`` tokens per second, at most ``burst`` saved up."""

    def __init__(self, rate: float, burst: int, clock: Clock) -> None:
        self.rate = rate
        self.burst = burst
        self._clock = clock
        self._tokens = float(burst)
        self._last = clock.now()

    def allow(self) -> bool:
        now = self._clock.now()
        self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False
