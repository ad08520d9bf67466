"""Replay in the web client: the JavaScript .lrec reader and player against the Python ones, and
a replay session in Chromium (host and viewer pages) driven through the timeline scrubber.

The Python reader and Player are the reference. :func:`write_replay_golden` writes recordings
made by the Python Recorder (one from the empty scene, one starting at a later seq, damaged
copies) with what the Python side makes of them: the scene hash and seq at a walk of positions,
and the damage report. ``clients/web/test/recording.test.js`` checks the port against it; run
without ``LATTICE_WEB_REPLAY`` it calls this module (``python -m tests.test_web_replay OUT``).
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import aiohttp
import msgpack
import pytest
import pytest_asyncio

from lattice_testkit.synthetic import SESSION, synthetic_log, synthetic_recording
from lattice_testkit.web import WEB, node_executable
from replay.format import Recording, RecordingError
from replay.player import Player
from replay.recorder import Recorder
from session.clock import ManualClock
from session.scene import EMPTY_SCENE, apply
from session.server import ServerConfig, start_server

N_OPS = 600
SECONDS = 120.0
KEYFRAME_OPS = 100


def _walk(duration: float, rel: list[float]) -> list[float]:
    """Positions that take every path of the player: small steps forward (op by op), jumps back
    and forward through keyframes, exact op times (ops take effect at their own ts), the ends
    and past the end (clamped)."""
    return [
        0.0,
        rel[0],
        rel[5],
        rel[5] + 1e-6,
        duration * 0.3,
        duration * 0.31,
        duration * 0.1,
        duration * 0.9,
        rel[len(rel) // 2],
        duration * 0.5 + 0.25,
        duration,
        duration + 50.0,
        0.0,
        duration * 0.75,
    ]


def _expected(recording: Recording) -> dict:
    player = Player(recording, clock=ManualClock())
    rel = [float(t - recording.t0) for t in recording.op_ts]
    steps = []
    for position in _walk(recording.duration, rel) if rel else [0.0]:
        player.seek(position)
        steps.append(
            {
                "position": position,
                "index": player.index,
                "seq": player.seq,
                "hash": player.scene_hash(),
            }
        )
    damage = recording.damage
    return {
        "n_ops": recording.n_ops,
        "start_seq": recording.start_seq,
        "t0": recording.t0,
        "duration": recording.duration,
        "keyframes": [[k.seq, k.offset] for k in recording.keyframes],
        "models": sorted(recording.models),
        "meta": dict(recording.header.meta),
        "steps": steps,
        "damage": None
        if damage is None
        else {
            "offset": damage.offset,
            "ops": damage.ops,
            "last_seq": damage.last_seq,
            "message": str(damage),
        },
    }


async def _later_start(n_ops: int, start: int) -> bytes:
    """A recording of the synthetic session from seq ``start`` on (it opens with a keyframe)."""
    store, models = await synthetic_log(n_ops, SECONDS, seed=7)
    records = await store.read(SESSION, 0)
    scene = EMPTY_SCENE
    for record in records[:start]:
        scene = apply(scene, msgpack.unpackb(record.data, raw=False))
    out = io.BytesIO()
    recorder = Recorder(
        out, session=SESSION, created=0.0, models=models.get, keyframe_ops=KEYFRAME_OPS
    )
    recorder.start(records[start].ts, scene, start)
    for record in records[start:]:
        recorder.add(record.seq, record.ts, record.data)
    recorder.close()
    return out.getvalue()


def _damaged(data: bytes) -> dict[str, bytes]:
    """Copies of a recording cut or corrupted at the places a reader must stop."""
    recording = Recording.from_bytes(data)
    mid = int(recording._op_starts[recording.n_ops // 2]) - 9  # an op frame's first byte
    index_at = int(recording._op_ends[-1])
    while data[index_at] != 0x58:  # after the last op: the last keyframe, then the index
        index_at += 9 + int.from_bytes(data[index_at + 1 : index_at + 5], "little")
    flipped = bytearray(data)
    flipped[mid + 20] ^= 0x40
    return {
        "cut_in_index": data[:-40],
        "cut_in_op": data[: mid + 30],
        "cut_in_frame_header": data[: mid + 4],
        "no_index": data[:index_at],
        "bad_checksum": bytes(flipped),
        "trailing_bytes": data + b"\0\0\0",
    }


def write_replay_golden(out: Path) -> dict:
    """Write the recordings and the Python reader's and Player's results into ``out``
    (``manifest.json`` names every case); returns the manifest."""
    out.mkdir(parents=True, exist_ok=True)
    base = asyncio.run(synthetic_recording(N_OPS, SECONDS, seed=3, keyframe_ops=KEYFRAME_OPS))
    files = {"talk": base, "later_start": asyncio.run(_later_start(400, 150))}
    files.update(_damaged(base))
    cases = []
    for name, data in files.items():
        (out / f"{name}.lrec").write_bytes(data)
        cases.append(
            {"name": name, "file": f"{name}.lrec", **_expected(Recording.from_bytes(data))}
        )
    unusable = {"junk": b"LREC junk", "short": b"LRE", "header_cut": base[:20]}
    errors = []
    for name, data in unusable.items():
        (out / f"{name}.lrec").write_bytes(data)
        try:
            Recording.from_bytes(data)
        except RecordingError as exc:
            errors.append({"name": name, "file": f"{name}.lrec", "error": str(exc)})
    manifest = {"cases": cases, "unusable": errors}
    (out / "manifest.json").write_text(json.dumps(manifest))
    return manifest


# -- Node: the reader and player port -----------------------------------------------------------
@pytest.fixture(scope="module")
def replay_golden(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("web_replay")
    write_replay_golden(out)
    return out


def test_golden_covers_damage_and_a_later_start(replay_golden):
    manifest = json.loads((replay_golden / "manifest.json").read_text())
    cases = {c["name"]: c for c in manifest["cases"]}
    assert cases["talk"]["damage"] is None and len(cases["talk"]["keyframes"]) >= 6
    assert cases["later_start"]["start_seq"] == 150
    for name in ("cut_in_index", "cut_in_op", "no_index", "bad_checksum", "trailing_bytes"):
        assert "recording stops at byte" in cases[name]["damage"]["message"], name
    assert len(manifest["unusable"]) == 3


def test_node_reader_and_player_match_python(replay_golden):
    node = node_executable()
    if node is None:
        pytest.skip("node is not installed: the JavaScript port cannot run")
    run = subprocess.run(
        [node, "--test", "test/recording.test.js"],
        cwd=WEB,
        env={**os.environ, "LATTICE_WEB_REPLAY": str(replay_golden)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "# fail 0" in run.stdout and "# skipped 0" in run.stdout, run.stdout[-2000:]


# -- Chromium: a replay session with a host and a viewer page ------------------------------------
async def until(page, expression: str, timeout: float = 5.0):
    """Poll a JS expression until it is truthy (the CSP forbids eval-based waiting)."""
    deadline = time.monotonic() + timeout
    while True:
        value = await page.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {expression}")
        await asyncio.sleep(0.03)


@pytest_asyncio.fixture(scope="module", loop_scope="session")
async def replay_session(browser, tmp_path_factory):
    """A server with a replay session of a synthetic recording; yields (recording bytes, host
    page, viewer page, page errors)."""
    if not (WEB / "dist" / "index.html").exists():
        pytest.skip("clients/web/dist is not built: run `npm ci && npm run build` in clients/web")
    data = tmp_path_factory.mktemp("web_replay_app") / "data"
    lrec = await synthetic_recording(N_OPS, SECONDS, seed=3, keyframe_ops=KEYFRAME_OPS)
    running = await start_server(ServerConfig(data))
    signer = running.server.signer
    errors: list[str] = []
    pages = []
    try:
        async with (
            aiohttp.ClientSession() as http,
            http.post(
                running.url + "/api/replays",
                data=lrec,
                params={"session": "talk", "name": "Lecture"},
                headers={"Authorization": f"Bearer {signer.mint('*', 'host')}"},
            ) as resp,
        ):
            assert resp.status == 201, await resp.text()
        for role in ("host", "viewer"):
            page = await browser.new_page(viewport={"width": 800, "height": 520})
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            await page.goto(running.server.link(signer.mint("talk", role, name=role.title())))
            pages.append(page)
        for page in pages:
            await until(page, "window.latticeApp?.state().replay?.loaded", 20)
            await until(page, SETTLED, 20)
        yield lrec, pages[0], pages[1], errors
    finally:
        for page in pages:
            await page.close()
        await running.stop()


REPLAY = "window.latticeApp.state().replay"
# Every node of the replayed scene is shown with its current geometry.
SETTLED = (
    "(s => s.building === 0 && s.shown.length === Object.keys(s.nodes).length)"
    "(window.latticeApp.state())"
)


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.asyncio(loop_scope="session")
async def test_host_scrubs_and_both_pages_show_the_recorded_moment(replay_session):
    lrec, host, viewer, errors = replay_session
    recording = Recording.from_bytes(lrec)
    reference = Player(recording, clock=ManualClock())
    reference.seek(0.0)  # the first op is at t0: it is in effect at position 0
    for page in (host, viewer):
        state = await page.evaluate(REPLAY)
        assert state["duration"] == pytest.approx(recording.duration)
        assert state["position"] == 0.0 and state["playing"] is False
        assert state["hash"] == reference.scene_hash() and state["seq"] == reference.seq == 1
        assert state["name"] == "Lecture" and state["damage"] is None
    # The scrubber: enabled for the host, disabled for the viewer.
    assert await host.evaluate("document.getElementById('seek').disabled") is False
    assert await viewer.evaluate("document.getElementById('seek').disabled") is True

    for position in (73.25, 12.5, 101.0):
        sent = await host.evaluate("window.latticeApp.serverTime()")
        await host.fill("#seek", str(position))  # sets the value, fires input and change
        reference.seek(position)
        expected = reference.scene_hash()
        # Polls wait while a page renders (seconds per rebuilt model under software GL), so
        # the latency is read from the page: the server time its replayed scene moved.
        for page in (host, viewer):
            await until(page, f"{REPLAY}.hash === {json.dumps(expected)}", 10.0)
            assert (await page.evaluate(REPLAY))["changedAt"] - sent < 1.0
        for page in (host, viewer):  # new geometry where the weights changed: a few stencils
            await until(page, SETTLED, 10.0)
        for page in (host, viewer):
            state = await page.evaluate(REPLAY)
            assert state["position"] == pytest.approx(position)
            assert state["seq"] == reference.seq
            label = await page.evaluate("document.getElementById('time').textContent")
            assert label.startswith(f"{int(position // 60)}:")
        assert await viewer.evaluate("window.latticeApp.state().shown.length") > 0

    # The replayed scene is shown; the audience's own scene holds no nodes.
    state = await viewer.evaluate("window.latticeApp.state()")
    assert set(state["nodes"]) == set(reference.scene.nodes)
    assert set(state["shown"]) <= set(reference.scene.nodes) and state["shown"]
    # Viewers may not drive the transport; chat stays live for everyone.
    code = await viewer.evaluate("window.latticeApp.seek(1).then(() => 'ok', (e) => e.code)")
    assert code == "forbidden"
    seq = await viewer.evaluate("window.latticeApp.chat('a question about the replay')")
    await until(host, f"window.latticeApp.state().seq >= {seq}", 1.0)
    chat = await host.evaluate("window.latticeApp.state().chat")
    assert chat[-1]["text"] == "a question about the replay"

    # Play at 4x: both pages move with the shared transport and land on the same moments.
    await host.evaluate("window.latticeApp.setRate(4)")
    await host.evaluate("window.latticeApp.play()")
    await asyncio.sleep(0.6)
    await host.evaluate("window.latticeApp.pause()")
    await asyncio.sleep(0.2)
    moments = [await page.evaluate(REPLAY) for page in (host, viewer)]
    assert moments[0]["position"] > 101.0 and moments[0]["playing"] is False
    assert moments[0]["position"] == pytest.approx(moments[1]["position"], abs=1e-9)
    reference.seek(moments[0]["position"])
    await until(viewer, f"{REPLAY}.hash === {json.dumps(reference.scene_hash())}", 1.0)
    assert await host.evaluate(f"{REPLAY}.hash") == reference.scene_hash()
    assert errors == []


if __name__ == "__main__":  # used by clients/web/test/recording.test.js
    write_replay_golden(Path(sys.argv[1]))
