"""The bot tool (clients/bots) against a real server: every scenario briefly, convergence and
sane metrics; the histogram, the CPU sampler, the throttled link, the stats endpoint, the
report's failure rules, the CLI, the relay floor and the multi-process runner."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import math
import os
import random
import threading
import time
from pathlib import Path

import aiohttp
import numpy as np
import pytest
import pytest_asyncio

from clients.bots import Histogram, Recorder, RunConfig, RunError, options_for, run
from clients.bots.metrics import (
    CLOCK,
    N_BUCKETS,
    CpuSampler,
    OpDeliveries,
    bucket_bounds,
    bucket_index,
    process_cpu_seconds,
    process_page_faults,
)
from clients.bots.part import LocalBarrier, converge
from clients.bots.throttle import ThrottledProxy
from clients.bots.tokens import DataDirMinter
from session.protocol import Limits
from session.server import ServerConfig, start_server

ROOT = Path(__file__).resolve().parents[1]


def test_op_deliveries_count_repeats_and_skip_server_ops():
    seen = OpDeliveries()
    op = {"client": "c1", "cseq": 4, "seq": 10}
    assert seen.first(op) == ("c1", 4)
    assert seen.first({"client": "c2", "cseq": 4, "seq": 11}) == ("c2", 4)
    assert seen.first(dict(op, seq=12)) is None and seen.duplicates == 1
    assert seen.first({"client": None, "seq": 13}) is None and seen.duplicates == 1


@pytest_asyncio.fixture
async def server(tmp_path):
    running = await start_server(ServerConfig(tmp_path / "data"), port=0)
    yield running
    await running.stop()


def config(running, scenario: str, clients: int, duration: float, **kw) -> RunConfig:
    options = options_for(scenario, **kw.pop("options", {}))
    return RunConfig(
        url=running.url,
        scenario=scenario,
        clients=clients,
        duration=duration,
        data_dir=running.server.data_dir,
        options=options,
        **kw,
    )


def assert_sane(report: dict, clients: int) -> None:
    assert report["passed"], report["failures"]
    assert report["converged"] is True
    assert report["bots_joined"] == clients
    assert report["errors"] == 0 and report["gaps"] == 0 and report["duplicates"] == 0
    assert report["join_ms"]["count"] == clients
    for key in ("fanout_ms", "op_fanout_ms", "ack_ms"):
        h = report[key]
        assert h["count"] > 0, key
        assert 0 <= h["min"] <= h["p50"] <= h["p90"] <= h["p99"] <= h["p999"] <= h["max"], key
        assert h["max"] < 5_000, (key, h)  # loopback: seconds would mean something is broken
    assert report["messages"]["eph_sent"] > 0 and report["messages"]["ops_sent"] > 0
    assert report["bytes"]["bots_in"] > 0 and report["server_pid"] == os.getpid()


# -- scenarios against a real server ------------------------------------------------------------


@pytest.mark.asyncio
async def test_conference_converges_with_sane_metrics(server):
    outcome = await run(config(server, "conference", 5, 1.5, options={"draggers": 2}))
    report = outcome.report
    assert_sane(report, 5)
    # 2 draggers at 30 Hz for 1.5 s, each frame seen by the 4 other bots.
    assert 200 <= report["fanout_ms"]["count"] <= 2 * 30 * 2.0 * 4
    assert report["server_cpu"]["cpu_s"] > 0 and report["bot_cpu"] is not None
    assert outcome.metrics.histograms["fanout"].count == report["fanout_ms"]["count"]
    # The five mirrors computed each op about once between them (SharedScenes).
    messages = report["messages"]
    assert 0 < messages["ops_computed"] <= messages["ops_applied"] // 3, messages
    # the bot process's timeline: the worst loop lag of each second of the 1.5 s load phase
    (timeline,) = report["bot_timeline"]
    assert len(timeline["lag_max_ms"]) == 2 and max(timeline["lag_max_ms"]) > 0
    assert all(len(p) == 3 and p[2] >= 2.0 for p in timeline["gc_pauses"])
    cpu = report["bot_cpu_timeline"]
    assert cpu and all(pct >= 0 and minor >= 0 and major >= 0 for _, pct, minor, major in cpu)


@pytest.mark.asyncio
async def test_lesson_steps_reach_every_bot(server):
    report = (await run(config(server, "lesson", 6, 2.0, options={"lesson_hz": 5.0}))).report
    assert report["passed"], report["failures"]
    assert report["converged"] is True and report["errors"] == 0 and report["gaps"] == 0
    steps = report["lesson"]["steps"]
    assert steps >= 5, report["lesson"]
    # Each lesson.go reaches the five other bots (a step is also counted if sent at the end).
    assert report["op_fanout_ms"]["count"] >= 5 * (steps - 1), report["op_fanout_ms"]
    assert report["op_fanout_ms"]["p99"] < 2_000


@pytest.mark.asyncio
async def test_slices_reach_every_bot_with_their_images(server):
    report = (await run(config(server, "slices", 5, 2.0, options={"slice_hz": 5.0}))).report
    assert report["passed"], report["failures"]
    assert report["converged"] is True and report["errors"] == 0 and report["gaps"] == 0
    slices = report["slices"]
    assert slices["moves"] >= 5 and 0 < slices["image_bytes"] < 200_000
    # Every move reached the four other bots, and each of them downloaded its image.
    assert slices["images"] == 4 * slices["moves"], slices
    assert report["op_fanout_ms"]["count"] >= 4 * slices["moves"]
    image = report["slice_image_ms"]
    assert image["count"] == slices["images"] and image["max"] < 5_000, image
    assert image["p50"] >= report["op_fanout_ms"]["p50"]  # the image follows the op


@pytest.mark.asyncio
async def test_join_storm_over_sessions(server):
    report = (await run(config(server, "join-storm", 8, 1.0, sessions=2))).report
    assert_sane(report, 8)
    rooms = [r for r in server.server.rooms if r.startswith("bots-join-storm")]
    assert len(rooms) == 2


@pytest.mark.asyncio
async def test_reconnect_storm_resumes_everyone_exactly_once(server):
    report = (await run(config(server, "reconnect-storm", 6, 2.4))).report
    assert_sane(report, 6)
    assert report["storm"] == {"bots": 6, "resumed": 6, "resume_mode": 6, "snapshot_fallback": 0}
    assert report["resume_ms"]["count"] == 6 and report["resume_ms"]["max"] < 10_000
    assert report["messages"]["reconnects"] >= 6


@pytest.mark.slow
@pytest.mark.asyncio
async def test_slow_reader_falls_behind_with_bounded_queue_and_converges(tmp_path):
    limits = Limits(send_queue_bytes=16 * 1024)
    running = await start_server(ServerConfig(tmp_path / "data", limits=limits), port=0)
    try:
        options = {"sculpt_hz": 60.0, "slow_rate": 4_000.0, "slow_at": 0.2, "slow_until": 0.6}
        report = (await run(config(running, "slow-reader", 5, 3.0, options=options))).report
    finally:
        await running.stop()
    assert_sane(report, 5)
    slow = report["slow_reader"]
    assert slow["samples"] >= 1 and slow["send_queue_limit"] == 16 * 1024
    # It fell behind: bytes written by the server that its link had not taken yet...
    assert slow["in_flight_peak"] > 20_000, slow
    # (its backlog, read once the link recovers, arrives seconds late)
    assert report["slow_fanout_ms"]["max"] > 500, report["slow_fanout_ms"]
    # ...while the server's own queue for it kept its bound (one ops frame may land past it
    # before the overflow is seen; past the bound the connection is moved to resync).
    assert slow["queue_peak"] <= slow["send_queue_limit"] + 128 * 1024, slow
    # The kernel's part is capped by SO_SNDBUF (ServerConfig.socket_send_buffer), so what the
    # slow client costs the server is bounded by the queue plus that buffer (plus asyncio's
    # write buffer, which the writer drains before it passes its high-water mark).
    assert slow["socket_send_buffer"] >= ServerConfig(tmp_path).socket_send_buffer, slow
    assert slow["kernel_peak"] <= slow["socket_send_buffer"], slow
    assert slow["memory_peak"] <= slow["queue_peak"] + slow["transport_peak"] + slow["kernel_peak"]
    assert slow["catchup_s"] is not None and slow["catchup_s"] < 30  # converged afterwards
    # ...and it caught up while the load went on, once its link recovered
    assert slow["recovered_s"] is not None and slow["recovered_s"] < 30, slow
    # the others' fan-out on either side of the slow window, and within it
    assert {"clear", "slow"} <= set(report["phases"])
    assert None not in slow["others_fanout_p99_ms"], slow
    # It ran in a process of its own, at idle priority; its measurements came back.
    assert slow["process"] in ("SCHED_IDLE", "nice 19"), slow
    assert slow["process_cpu"]["cpu_s"] is not None and slow["process_cpu"]["wall_s"] > 0
    assert report["op_slow_fanout_ms"]["count"] > 0 and report["slow_fanout_ms"]["count"] > 0
    # its pointer frames (one a second) are kept out of the others' fan-out
    assert report["from_slow_fanout_ms"]["count"] >= 3 * 2, report["from_slow_fanout_ms"]
    assert len(slow["resync_at"]) <= slow["resyncs"]  # seen by the 1 s samples, or at the end


@pytest.mark.slow
@pytest.mark.asyncio
async def test_isolated_bot_runs_idle_answers_calls_and_reports(server):
    from clients.bots.isolated import IsolatedBot, IsolatedSpec

    minter = DataDirMinter(server.server.data_dir)
    await minter.create_session("iso")
    token = await minter.token("iso", "viewer", "v1", "viewer")
    bot = IsolatedBot(0, "viewer", IsolatedSpec(server.url, token, "v1.0001", 1.0, throttled=False))
    assert await bot.start(), bot.join_error
    try:
        if hasattr(os, "SCHED_IDLE"):
            assert os.sched_getscheduler(bot.pid) == os.SCHED_IDLE
        with pytest.raises(RuntimeError, match="no call named 'nope'"):
            await bot.call("nope")
        with pytest.raises(RuntimeError, match="no throttled link"):
            await bot.call("rate", 1000.0)
        state = await bot.call("reach", 0, 1.0)
        assert state["participant"] == "v1" and state["seq"] >= 0 and len(state["hash"]) == 64
        with pytest.raises(TimeoutError):  # an unreachable seq: the call's own timeout
            await bot.call("reach", 10**9, 5.0, timeout=0.2)
    finally:
        final = await bot.finish()
    assert final["connected"] and final["duplicates"] == 0 and final["statistics"]["gaps"] == 0
    assert final["policy"] == bot.policy and not bot._process.is_alive()
    assert await bot.finish() is final
    with pytest.raises(ConnectionError):
        await bot.call("link")


@pytest.mark.asyncio
async def test_abuse_probes_get_documented_answers(server):
    report = (await run(config(server, "abuse", 4, 1.5))).report
    assert_sane(report, 4)
    probes = {p["probe"]: p for p in report["abuse"]["probes"]}
    assert report["abuse"]["ok"], [p for p in probes.values() if not p["ok"]]
    assert probes["frame over max_frame"]["got"] == "close 1009"
    assert probes["101 bad frames"]["got"] == "close 4002"
    assert probes["flood closes"]["got"] == "close 1008"
    assert len(probes) >= 20
    assert {"before", "probing", "after"} <= set(report["phases"])


@pytest.mark.asyncio
async def test_converge_names_a_diverged_mirror(server):
    minter = DataDirMinter(server.server.data_dir)
    await minter.create_session("s-div")
    from clients.bots.bot import SessionRun

    run_ = SessionRun(
        url=server.url,
        session="s-div",
        index=0,
        size=2,
        duration=1.0,
        options=options_for("conference"),
        metrics=Recorder(),
        minter=minter,
        barrier=LocalBarrier(1),
        seed=0,
        check=True,
    )
    a = await run_.join(0, "editor")
    b = await run_.join(1, "viewer")
    assert a is not None and b is not None
    await a.client.submit({"type": "chat.post", "text": "hello"})
    result = await converge(run_, 5.0)
    assert result["converged"], result
    # b joined after a, at the seq a held: its snapshot joined a's chain, so the two mirrors
    # hold one scene and computed the chat op once between them.
    assert a.client.scene is b.client.scene
    assert run_.scenes.hits >= 1
    # A mirror that took an op the server never sequenced has the right seq, the wrong hash.
    from session.scene import apply

    record = {"type": "chat.post", "text": "forged", "seq": b.client.seq, "ts": 1e9}
    record.update(by="b0001", client=None, cseq=None)
    b.client.scene = apply(b.client.scene, record)
    result = await converge(run_, 5.0)
    assert not result["converged"] and result["diverged"] == ["b0001"], result
    # Sharing never carries the diverged mirror back: it computes the next op on its own.
    await a.client.submit({"type": "chat.post", "text": "after"})
    result = await converge(run_, 5.0)
    assert result["diverged"] == ["b0001"] and a.client.scene is not b.client.scene, result
    for bot in run_.bots:
        await bot.client.close()


# -- the relay floor and the multi-process runner -------------------------------------------


def load_relay():
    spec = importlib.util.spec_from_file_location("bench_relay", ROOT / "bench" / "relay.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.asyncio
async def test_conference_against_the_relay(tmp_path):
    from aiohttp import web

    relay = load_relay()
    app = relay.create_relay_app(await relay.build_scene(2))
    runner = web.AppRunner(app)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    url = f"http://127.0.0.1:{runner.addresses[0][1]}"
    try:
        cfg = RunConfig(
            url=url,
            scenario="conference",
            clients=4,
            duration=1.0,
            data_dir=tmp_path / "tokens",
            target="relay",
            options=options_for("conference", draggers=2),
            server_pid=os.getpid(),
        )
        report = (await run(cfg)).report
    finally:
        await runner.cleanup()
    assert report["passed"], report["failures"]
    assert report["converged"] is None
    assert report["fanout_ms"]["count"] > 60 and report["op_fanout_ms"]["count"] > 0
    assert report["ack_ms"]["count"] > 0 and report["server_cpu"] is not None


@pytest.mark.slow
@pytest.mark.asyncio
async def test_two_bot_processes_merge_their_measurements(server):
    report = (await run(config(server, "conference", 4, 1.0, sessions=2, procs=2))).report
    assert_sane(report, 4)
    assert report["procs"] == 2
    assert report["bot_cpu"]["cpu_s"] > 0


# -- the report's failure rules -------------------------------------------------------------


def test_config_rejects_bad_arguments(tmp_path):
    base = {"url": "http://127.0.0.1:1", "scenario": "conference", "clients": 4, "duration": 1.0}
    bad = [
        ({"scenario": "stampede"}, "scenario='stampede'"),
        ({"clients": 0}, "clients=0"),
        ({"sessions": 5}, "sessions=5"),
        ({"duration": 0}, "duration=0"),
        ({"target": "cloud"}, "target='cloud'"),
        ({"procs": 2}, "procs=2"),
        ({"url": "ftp://x"}, "url='ftp://x'"),
        ({"data_dir": None}, "exactly one of"),
    ]
    for change, match in bad:
        kw = {**base, "data_dir": tmp_path, **change}
        with pytest.raises(RunError, match=match):
            RunConfig(**kw)
    with pytest.raises(ValueError, match="drag_hz=0"):
        options_for("conference", drag_hz=0)
    assert options_for("slow-reader").sculptors == 1
    assert options_for("slow-reader", sculptors=2).sculptors == 2


def test_report_fails_loudly_on_divergence():
    from clients.bots.report import build_report
    from clients.bots.watch import Watch

    cfg = RunConfig(
        url="http://127.0.0.1:1", scenario="conference", clients=2, duration=1.0, token="x.y"
    )
    part = {
        "metrics": Recorder().to_dict(),
        "sessions": {"s": {}},
        "converged": {"s": {"converged": False, "diverged": ["b0001"], "lagging": []}},
        "bots": 2,
        "gaps": 1,
        "duplicates": 0,
        "frames_in": 0,
        "bytes_in": 0,
        "eph_received": 0,
        "ops_applied": 0,
        "ops_computed": 0,
        "snapshots": 0,
        "reconnects": 0,
        "offline": [],
        "timeline": {"lag_max_ms": [], "gc_pauses": []},
    }
    report = build_report(cfg, Recorder(), [part], None, Watch(None, CpuSampler([])), None, 1.0)
    assert report["converged"] is False and report["passed"] is False
    assert any("diverged ['b0001']" in f for f in report["failures"])
    assert any("1 gaps" in f for f in report["failures"])


# -- the CLI --------------------------------------------------------------------------------


@pytest.fixture
def threaded_server(tmp_path):
    """A server on its own event loop in a thread, so the CLI can run asyncio.run()."""
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    holder = {}

    def serve():
        asyncio.set_event_loop(loop)
        holder["running"] = loop.run_until_complete(start_server(ServerConfig(tmp_path / "d")))
        ready.set()
        loop.run_forever()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert ready.wait(10)
    yield holder["running"]
    asyncio.run_coroutine_threadsafe(holder["running"].stop(), loop).result(10)
    loop.call_soon_threadsafe(loop.stop)
    thread.join(10)
    loop.close()


@pytest.mark.slow
def test_cli_json_plot_and_exit_codes(threaded_server, tmp_path, capsys):
    from lattice_cli import main

    running = threaded_server
    png = tmp_path / "out" / "bots.png"
    argv = ["bots", running.url, "--data", str(running.server.data_dir), "--scenario", "conference"]
    code = main([*argv, "--clients", "3", "--duration", "1", "--json", "--plot", str(png)])
    out, err = capsys.readouterr()
    assert code == 0, err
    report = json.loads(out)
    for key in ("fanout_ms", "ack_ms", "join_ms", "resume_ms", "op_fanout_ms"):
        assert set(report[key]) >= {"p50", "p90", "p99", "p999", "max"}, key
    assert report["converged"] is True and report["errors"] == 0
    assert "bots conference" in err  # the progress line
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert main([*argv, "--clients", "0", "--duration", "1"]) == 2
    assert "clients=0 must be >= 1" in capsys.readouterr().err
    data = str(running.server.data_dir)
    dead = ["bots", "http://127.0.0.1:9", "--data", data, "--scenario", "abuse"]
    assert main([*dead, "--clients", "1", "--duration", "1"]) == 2
    assert "cannot reach" in capsys.readouterr().err
    wrong = ["bots", running.url, "--data", str(tmp_path / "x"), "--scenario", "abuse"]
    assert main([*wrong, "--clients", "1", "--duration", "1"]) == 2
    assert "has no secret.key" in capsys.readouterr().err


def test_cli_mints_tokens_over_http_with_an_admin_token(threaded_server, capsys):
    from lattice_cli import main
    from session.auth import ADMIN_SESSION

    running = threaded_server
    admin = running.server.signer.mint(ADMIN_SESSION, "host", name="admin")
    argv = ["bots", running.url, "--token", admin, "--scenario", "conference", "--json"]
    assert main([*argv, "--clients", "2", "--duration", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["converged"] is True and report["server_cpu"] is not None
    viewer = running.server.signer.mint("s-x", "viewer")
    assert main([*argv, "--clients", "2", "--duration", "1", "--token", viewer]) == 2


# -- the stats endpoint ---------------------------------------------------------------------


@pytest.mark.asyncio
async def test_stats_endpoint_is_admin_only_and_names_connections(server):
    import aiohttp

    from clients.client import SessionClient
    from session.auth import ADMIN_SESSION

    await server.server.create_session("s1")
    client = SessionClient(server.url, server.server.signer.mint("s1", "viewer"))
    await client.connect()
    admin = server.server.signer.mint(ADMIN_SESSION, "host")
    async with aiohttp.ClientSession() as http:
        url = server.url + "/api/stats"
        async with http.get(url, headers={"Authorization": f"Bearer {admin}"}) as resp:
            assert resp.status == 200
            stats = await resp.json()
        async with http.get(url, params={"token": server.server.signer.mint("s1", "host")}) as r:
            assert r.status == 403 and (await r.json())["error"] == "forbidden"
        async with http.get(url) as resp:
            assert resp.status == 401
    await client.close()
    assert stats["pid"] == os.getpid() and stats["cpu_s"] > 0
    assert stats["limits"]["send_queue_bytes"] == Limits().send_queue_bytes
    conn = next(c for c in stats["connections"] if c["client"] == client.client_id)
    assert conn["state"] == "LIVE" and conn["bytes_out"] > 0 and conn["resyncs"] == 0
    assert [r["session"] for r in stats["rooms"]] == ["s1"]


@pytest.mark.asyncio
@pytest.mark.parametrize("requested", [32 * 1024, None])
async def test_server_caps_the_kernel_send_buffer_of_websocket_sockets(tmp_path, requested):
    import socket

    from clients.client import SessionClient

    running = await start_server(
        ServerConfig(tmp_path / "data", socket_send_buffer=requested), port=0
    )
    try:
        await running.server.create_session("s1")
        client = SessionClient(running.url, running.server.signer.mint("s1", "viewer"))
        await client.connect()
        (conn,) = list(running.server.connections)
        sock = conn._transport.get_extra_info("socket")
        applied = sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)
        stats = conn.statistics()
        await client.close()
    finally:
        await running.stop()
    assert stats.socket_send_buffer == applied and stats.socket_unsent_bytes is not None
    if requested is None:  # the kernel's default, autotuned: no lock on the size
        assert applied != 2 * 32 * 1024
    else:  # Linux doubles the value for its bookkeeping; others keep it
        assert applied in (requested, 2 * requested)


@pytest.mark.asyncio
async def test_fan_out_frames_parse_as_websocket_messages_of_every_length_class():
    from aiohttp import WSMsgType
    from aiohttp._websocket.reader import WebSocketDataQueue, WebSocketReader
    from aiohttp.client_proto import ResponseHandler

    from session.connection import ws_frame

    # aiohttp's own client-side parser reads the frames the server writes to its sockets
    loop = asyncio.get_running_loop()
    queue = WebSocketDataQueue(ResponseHandler(loop), 1 << 30, loop=loop)
    reader = WebSocketReader(queue, 0, False, True)
    payloads = [bytes([n % 251]) * n for n in (0, 1, 125, 126, 65535, 65536, 200_000)]
    stream = b"".join(ws_frame(p) for p in payloads)
    for i in range(0, len(stream), 4096):  # in chunks, as a socket delivers them
        reader.feed_data(stream[i : i + 4096])
    got = [await queue.read() for _ in payloads]
    assert [m.type for m in got] == [WSMsgType.BINARY] * len(payloads)
    assert [m.data for m in got] == payloads
    same = payloads[3]
    assert ws_frame(same) is ws_frame(same)  # one fan-out builds the frame once


@pytest.mark.asyncio
async def test_bots_read_frames_in_the_socket_callback_and_miss_none(server):
    from clients.client import SessionClient

    await server.server.create_session("s1")
    mint = server.server.signer.mint
    sender = SessionClient(server.url, mint("s1", "presenter"))
    viewer = SessionClient(server.url, mint("s1", "viewer"))
    got: list[dict] = []
    viewer.on("ephemeral", got.append)
    await sender.connect()
    await viewer.connect()
    await sender.submit({"type": "chat.post", "text": "hello"})
    await viewer.wait_seq(sender.seq, timeout=5)
    for k in range(200):
        sender.send_ephemeral("pointer", anchor=None, ct=float(k))
        if k % 50 == 0:
            await asyncio.sleep(0)
    async with asyncio.timeout(5):
        while len(got) < 200:
            await asyncio.sleep(0.01)
    stats = viewer.statistics()
    await sender.close()
    await viewer.close()
    # The shortcut through aiohttp's internals (clients/direct_frames.py, measured by
    # bench/client_frames.py) must still install: an aiohttp upgrade that breaks it fails here.
    assert stats.direct_delivery, (
        f"DirectFrames did not install on aiohttp {aiohttp.__version__}: update "
        "clients/direct_frames.py to its reader internals, or drop the shortcut"
    )
    assert sender.statistics().direct_delivery is False  # closed
    assert [f["ct"] for f in got] == [float(k) for k in range(200)]  # in order, none lost
    assert stats.eph_received == 200 and stats.ops_applied >= 1


@pytest.mark.asyncio
async def test_client_pings_a_silent_server_and_reconnects():
    import msgpack
    from aiohttp import WSMsgType, web

    from clients.client import SessionClient

    seen: list[list[str]] = []

    async def silent(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse()
        await ws.prepare(request)
        frames: list[str] = []
        seen.append(frames)
        async for msg in ws:  # never answers: a server that hangs after the handshake
            if msg.type == WSMsgType.BINARY:
                frames.append(msgpack.unpackb(msg.data)["t"])
        return ws

    app = web.Application()
    app.router.add_get("/ws", silent)
    runner = web.AppRunner(app)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    port = runner.addresses[0][1]
    client = SessionClient(f"http://127.0.0.1:{port}", "t", backoff_base=0.01, heartbeat=0.2)
    try:
        with pytest.raises(TimeoutError):
            await client.connect(timeout=1.0)
        # hello, then a ping after HEARTBEAT s of silence, then the client gave up on the
        # connection after HEARTBEAT / 2 more and connected again
        assert len(seen) >= 2 and seen[0] == ["hello", "ping"], seen
        assert client.statistics().reconnects >= 1
    finally:
        await client.close()
        await runner.cleanup()


# -- metrics --------------------------------------------------------------------------------


def test_histogram_buckets_tile_the_range_within_one_percent():
    rng = random.Random(5)
    values = [*range(600), *(rng.randrange(1 << 40) for _ in range(20_000)), (1 << 40) - 1]
    for us in values:
        lo, hi = bucket_bounds(bucket_index(us))
        assert lo <= us <= hi and hi - lo <= max(0, lo) / 128 + 1e-9, us
    ends = np.array([bucket_bounds(i) for i in range(N_BUCKETS)])
    assert ends[0, 0] == 0 and np.all(ends[1:, 0] == ends[:-1, 1] + 1)


def test_histogram_percentiles_merge_and_round_trip():
    rng = np.random.default_rng(7)
    samples = rng.lognormal(-6.0, 1.0, 50_000)  # seconds, median ~2.5 ms
    whole, left, right = Histogram(), Histogram(), Histogram()
    for i, s in enumerate(samples):
        whole.record(float(s))
        (left if i % 3 else right).record(float(s))
    summary = whole.summary()
    for name, q in (("p50", 50), ("p90", 90), ("p99", 99), ("p999", 99.9)):
        exact = float(np.percentile(samples, q)) * 1e3
        assert math.isclose(summary[name], exact, rel_tol=0.01, abs_tol=0.002), (name, exact)
    assert summary["max"] == pytest.approx(samples.max() * 1e3, abs=1e-3)
    merged = Histogram().merge(left).merge(right)
    assert merged.summary() == summary
    assert Histogram.from_dict(json.loads(json.dumps(whole.to_dict()))).summary() == summary
    with pytest.raises(ValueError, match="does not match"):
        Histogram.from_dict({**whole.to_dict(), "count": 3})
    with pytest.raises(ValueError, match="q=101"):
        whole.percentile(101)
    empty = Histogram().summary()
    assert empty["count"] == 0 and empty["p99"] is None and Histogram().percentile(50) is None
    odd = Histogram()
    odd.record(-1.0)
    odd.record(1e9)
    assert odd.min_us == 0 and odd.clamped == 1


def test_recorder_phases_and_merge():
    a, b = Recorder(), Recorder()
    a.record("fanout", 0.001)
    a.phase = "during"
    a.record("fanout", 0.002)
    b.record("fanout", 0.003)
    b.error("forbidden")
    b.count("ops_sent", 2)
    merged = Recorder.from_dict(a.to_dict()).merge(b)
    assert merged.histograms["fanout"].count == 3
    assert merged.histograms["fanout@during"].count == 1
    assert merged.errors == {"forbidden": 1} and merged.counters["ops_sent"] == 2


def test_cpu_sampler_reads_proc():
    sampler = CpuSampler([os.getpid()])
    sampler.sample()
    end = time.process_time() + 0.15
    while time.process_time() < end:
        pass
    assert sampler.sample() > 20.0
    summary = sampler.summary()
    assert summary.seconds >= 0.1 and summary.peak >= summary.mean > 0
    assert process_cpu_seconds(2**22 + 12345) is None
    minor, major = process_page_faults(os.getpid())
    assert minor > 0 and major >= 0 and process_page_faults(2**22 + 12345) is None
    assert len(sampler.faults) == len(sampler.samples)
    assert CpuSampler([2**22 + 12345]).sample() is None


# -- the throttled link ---------------------------------------------------------------------


@pytest.mark.asyncio
async def test_throttled_proxy_holds_its_rate_and_passes_bytes_intact():
    payload = os.urandom(12_000)

    async def serve(reader, writer):
        writer.write(payload)
        await writer.drain()
        writer.write(await reader.readexactly(5))  # and the other direction
        await writer.drain()
        writer.close()

    upstream = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = upstream.sockets[0].getsockname()[1]
    proxy = ThrottledProxy("127.0.0.1", port, rate=20_000.0)
    await proxy.start()
    try:
        reader, writer = await asyncio.open_connection(
            "127.0.0.1", int(proxy.url.rsplit(":", 1)[1])
        )
        started = CLOCK.now()
        got = await reader.readexactly(len(payload))
        elapsed = CLOCK.now() - started
        writer.write(b"hello")
        assert await reader.readexactly(5) == b"hello"
        writer.close()
    finally:
        await proxy.close()
        upstream.close()
        await upstream.wait_closed()
    assert got == payload
    assert 0.4 <= elapsed <= 2.0, elapsed  # 12 KB at 20 KB/s
    assert proxy.bytes_down == len(payload) + 5 and proxy.bytes_up == 5
    with pytest.raises(ValueError, match="rate=0"):
        ThrottledProxy("127.0.0.1", port, rate=0)


@pytest.mark.asyncio
async def test_motion_transport_changes_reach_every_bot(server, tmp_path):
    # The demo's real track (81 keyframes, 0.8 s), sent as a TRACK.json is: track.add+extend.
    from scenes.stage import ASSETS

    options = {"motion_hz": 6.0, "track_file": str(ASSETS / "jaw_hingeopenchew.json")}
    report = (await run(config(server, "motion", 6, 2.0, options=options))).report
    assert report["passed"], report["failures"]
    assert report["converged"] is True and report["errors"] == 0 and report["gaps"] == 0
    motion = report["motion"]
    assert motion["duration"] == pytest.approx(0.8), motion
    changes = motion["seeks"] + motion["pauses"] + motion["plays"] + motion["rates"]
    assert changes >= 8 and motion["seeks"] >= 5 and motion["pauses"] >= 1, motion
    # Each change reaches the five viewers, and each of them computed the pose and trail.
    assert motion["poses"] >= 5 * (changes - 1), motion
    assert report["op_fanout_ms"]["count"] >= 5 * (changes - 1), report["op_fanout_ms"]
    assert report["op_fanout_ms"]["p99"] < 2_000
    scenes = [room.committed_scene for room in server.server.rooms.values()]
    played = [s for s in scenes if "recorded" in s.tracks]
    assert len(played) == 1 and set(played[0].tracks) == {"recorded"}
    assert "bots-trail" in played[0].part("trails")
