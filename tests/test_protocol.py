"""Frame decoding limits, spliced frame encoding, the state table, the token bucket, tokens."""

from __future__ import annotations

import os
import stat

import msgpack
import pytest

from session.auth import AuthError, TokenSigner, load_secret
from session.clock import ManualClock
from session.protocol import (
    CLIENT_FRAMES,
    LEGAL_FRAMES,
    ConnState,
    FrameError,
    Limits,
    TokenBucket,
    decode_frame,
    encode_frame,
    encode_record,
    ops_frame,
    snapshot_frame,
)
from session.scene import EMPTY_SCENE, encode_scene

LIMITS = Limits()
VALID = encode_frame(
    {
        "t": "op",
        "cseq": 7,
        "op": {
            "type": "node.transform",
            "node": "n1",
            "transform": [1.0, 0.0, 0.0, 2.5] + [0.0] * 11 + [1.0],
        },
    }
)


def test_valid_frame_decodes():
    frame = decode_frame(VALID, LIMITS)
    assert frame["t"] == "op" and frame["cseq"] == 7


def test_every_strict_prefix_fails_and_extra_bytes_fail():
    for end in range(len(VALID)):
        with pytest.raises(FrameError) as info:
            decode_frame(VALID[:end], LIMITS)
        assert info.value.code in ("malformed", "bad_frame")
    with pytest.raises(FrameError, match="trailing bytes"):
        decode_frame(VALID + b"\x00", LIMITS)


def nest(depth: int):
    obj: object = 1
    for _ in range(depth):
        obj = [obj]
    return obj


BAD_FRAMES = [
    ("too-big", b"\x80" * (LIMITS.max_frame + 1), "too_big"),
    ("not-msgpack", b"\xc1", "malformed"),
    ("not-a-map", encode_frame([1, 2]), "bad_frame"),
    ("no-type", encode_frame({"x": 1}), "bad_frame"),
    ("unknown-type", encode_frame({"t": "explode"}), "bad_frame"),
    ("server-type", encode_frame({"t": "ack"}), "bad_frame"),
    ("ext-type", msgpack.packb({"t": "op", "x": msgpack.ExtType(5, b"abcd")}), "malformed"),
    ("timestamp-ext", msgpack.packb({"t": "op", "x": msgpack.Timestamp(1, 0)}), "malformed"),
    ("int-key", msgpack.packb({"t": "op", 1: 2}), "malformed"),
    ("long-string", encode_frame({"t": "op", "x": "a" * (LIMITS.max_str + 1)}), "malformed"),
    ("long-bin", encode_frame({"t": "op", "x": b"a" * (LIMITS.max_bin + 1)}), "malformed"),
    ("long-array", encode_frame({"t": "op", "x": [0] * (LIMITS.max_array + 1)}), "malformed"),
    (
        "big-map",
        encode_frame({"t": "op", **{f"k{i}": i for i in range(LIMITS.max_map)}}),
        "malformed",
    ),
    ("too-deep", encode_frame({"t": "op", "x": nest(LIMITS.max_depth)}), "too_deep"),
]


@pytest.mark.parametrize(
    ("data", "code"), [b[1:] for b in BAD_FRAMES], ids=[b[0] for b in BAD_FRAMES]
)
def test_bad_frames(data, code):
    with pytest.raises(FrameError) as info:
        decode_frame(data, LIMITS)
    assert info.value.code == code


def test_depth_limit_is_exact():
    decode_frame(encode_frame({"t": "op", "x": nest(LIMITS.max_depth - 2)}), LIMITS)
    with pytest.raises(FrameError, match="deeper than 16"):
        decode_frame(encode_frame({"t": "op", "x": nest(LIMITS.max_depth)}), LIMITS)


def test_spliced_frames_equal_plain_encoding():
    records = [{"type": "chat.post", "text": f"m{i}", "seq": i + 1} for i in range(20)]
    encoded = [encode_record(r) for r in records]
    frame = ops_frame(encoded)
    assert frame == encode_frame({"t": "ops", "ops": records})
    assert ops_frame(encoded) == frame  # encoding twice gives identical bytes
    scene_bytes = encode_scene(EMPTY_SCENE)
    snap = snapshot_frame(3, 42, scene_bytes)
    assert msgpack.unpackb(snap, raw=False) == {
        "t": "snapshot",
        "epoch": 3,
        "seq": 42,
        "scene": msgpack.unpackb(scene_bytes, raw=False),
    }


def test_state_table():
    assert LEGAL_FRAMES[ConnState.AWAITING_HELLO] == {"hello"}
    assert LEGAL_FRAMES[ConnState.LIVE] == set(CLIENT_FRAMES) - {"hello"}
    assert LEGAL_FRAMES[ConnState.CLOSING] == set()


def test_token_bucket():
    clock = ManualClock()
    bucket = TokenBucket(rate=10.0, burst=5, clock=clock)
    assert [bucket.allow() for _ in range(6)] == [True] * 5 + [False]
    clock.advance(0.15)  # 1.5 tokens
    assert bucket.allow() and not bucket.allow()
    clock.advance(100.0)
    assert sum(bucket.allow() for _ in range(10)) == 5  # never more than the burst


def test_tokens_sign_verify_expire():
    clock = ManualClock(1_000.0)
    signer = TokenSigner(b"k" * 32, clock)
    token = signer.mint("s1", "editor", name="Dr B", ttl=60)
    claims = signer.verify(token, session="s1")
    assert (claims.session, claims.role, claims.name) == ("s1", "editor", "Dr B")
    with pytest.raises(AuthError) as info:
        signer.verify(token, session="s2")
    assert info.value.code == "wrong_session"
    with pytest.raises(AuthError) as info:
        TokenSigner(b"x" * 32, clock).verify(token)
    assert info.value.code == "forged"
    body, _, sig = token.partition(".")
    tampered = body[:-2] + ("A" if body[-2] != "A" else "B") + body[-1] + "." + sig
    with pytest.raises(AuthError) as info:
        signer.verify(tampered)
    assert info.value.code in ("forged", "bad_token")
    for junk in ("", "abc", "a.b", 5, None, "x" * 3000):
        with pytest.raises(AuthError) as info:
            signer.verify(junk)
        assert info.value.code == "bad_token"
    clock.advance(61)
    with pytest.raises(AuthError) as info:
        signer.verify(token)
    assert info.value.code == "expired"
    with pytest.raises(ValueError, match="role='god'"):
        signer.mint("s1", "god")


def test_secret_file_is_private(tmp_path):
    secret = load_secret(tmp_path)
    path = tmp_path / "secret.key"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_secret(tmp_path) == secret and len(secret) == 32
    os.chmod(path, 0o644)
    with pytest.raises(PermissionError, match="readable by its owner only"):
        load_secret(tmp_path)
