"""lattice_core.atomic: the one atomic, durable file write."""

from __future__ import annotations

import os
import stat

import pytest

from lattice_core.atomic import TEMP_PREFIX, atomic_write, remove_stale_temporaries


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_writes_bytes_and_replaces_the_old_file(tmp_path):
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")
    assert atomic_write(target, b"new contents") == target
    assert target.read_bytes() == b"new contents"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_streaming_writer(tmp_path):
    target = tmp_path / "s.bin"
    atomic_write(target, lambda fh: [fh.write(bytes([i]) * 3) for i in range(3)])
    assert target.read_bytes() == b"\0\0\0\1\1\1\2\2\2"


def test_a_failing_writer_leaves_the_target_and_no_temporary(tmp_path):
    target = tmp_path / "keep.txt"
    target.write_bytes(b"intact")

    def broken(fh):
        fh.write(b"half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_write(target, broken)
    assert target.read_bytes() == b"intact"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_mode_follows_the_umask_unless_given(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "plain", b"x")
        os.umask(0o000)  # an operator's permissive umask must not widen patient data
        atomic_write(tmp_path / "private", b"x", mode=0o600)
    finally:
        os.umask(old)
    assert _mode(tmp_path / "plain") == 0o644
    assert _mode(tmp_path / "private") == 0o600


def test_stale_temporaries_are_removed(tmp_path):
    (tmp_path / "ab").mkdir()
    (tmp_path / "ab" / f"{TEMP_PREFIX}model.lat.1234").write_bytes(b"partial")
    (tmp_path / f"{TEMP_PREFIX}x").write_bytes(b"partial")
    (tmp_path / "ab" / "model.lat").write_bytes(b"whole")
    assert remove_stale_temporaries(tmp_path) == 2
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["model.lat"]
    assert remove_stale_temporaries(tmp_path / "missing") == 0
