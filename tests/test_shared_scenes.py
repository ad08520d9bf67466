"""SharedScenes: mirrors of one session share the work of applying an op, never its outcome
for a scene that is not theirs."""

from __future__ import annotations

import pytest

from clients.shared_scenes import SharedScenes
from session.ops import OpRejected
from session.scene import apply, scene_from_wire, scene_hash, scene_to_wire
from tests.test_scene import base_log


def chat(log, text: str) -> dict:
    return log.stamp({"type": "chat.post", "text": text})


def test_one_computation_per_scene_and_record():
    log = base_log()
    shared = SharedScenes()
    record = chat(log, "hello")
    first = shared.apply(log.scene, record)
    # A second mirror, same scene object and an equal (separately decoded) record: shared.
    again = shared.apply(log.scene, dict(record))
    assert again is first and (shared.hits, shared.misses) == (1, 1)
    assert scene_hash(first) == scene_hash(apply(log.scene, record))


def test_a_different_record_or_scene_is_computed_on_its_own():
    log = base_log()
    shared = SharedScenes()
    record = chat(log, "hello")
    shared.apply(log.scene, record)
    # The same seq with other content (a forged or diverged stream) is not served the memo.
    forged = shared.apply(log.scene, dict(record, text="forged"))
    assert forged.chat[-1].text == "forged"
    # An equal scene that is another object (a mirror with its own history) computes too.
    twin = scene_from_wire(scene_to_wire(log.scene))
    assert twin == log.scene and twin is not log.scene
    own = shared.apply(twin, record)
    assert own.chat[-1].text == "hello" and shared.misses == 3 and shared.hits == 0


def test_rejected_ops_raise_every_time_and_are_not_remembered():
    log = base_log()
    shared = SharedScenes()
    record = log.stamp({"type": "node.remove", "node": "missing"})
    for _ in range(2):
        with pytest.raises(OpRejected, match="missing"):
            shared.apply(log.scene, record)
    assert shared.misses == 2 and shared.hits == 0


def test_snapshots_equal_to_a_held_scene_join_its_chain():
    log = base_log()
    shared = SharedScenes()
    record = chat(log, "hello")
    after = shared.apply(log.scene, record)
    # A mirror joining at that seq decodes its own snapshot, equal to the scene reached there.
    snapshot = scene_from_wire(scene_to_wire(after))
    assert shared.intern(snapshot, record["seq"]) is after
    # ...so the next op is computed once for both mirrors.
    log.scene, log.seq = after, record["seq"]
    following = chat(log, "next")
    assert shared.apply(after, following) is shared.apply(after, dict(following))
    # A snapshot that differs from the held scene (another epoch's history) keeps its own.
    other = scene_from_wire(scene_to_wire(apply(log.scene, chat(log, "elsewhere"))))
    assert shared.intern(other, record["seq"] + 1) is other


def test_tables_are_bounded():
    log = base_log()
    shared = SharedScenes(capacity=4)
    scene = log.scene
    for k in range(20):
        record = log.stamp({"type": "chat.post", "text": f"m{k}"})
        scene = shared.apply(scene, record)
        log.scene, log.seq = scene, record["seq"]
    assert len(shared._applied) == 4 and len(shared._at_seq) == 4
    with pytest.raises(ValueError, match="capacity"):
        SharedScenes(capacity=0)
