"""Regressions of the hostile probe (issue 18): each test reproduces an attack as the probe ran
it, against a real server on 127.0.0.1, and asserts the refusal, the bounded memory of the
server's process and, where it applies, that a healthy participant keeps its ack latency.

session/THREAT_MODEL.md maps each threat to the test here that proves its mitigation.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import json
import logging
import os
import signal
import socket
import stat
import time

import aiohttp
import msgpack
import pytest

from clients.bots.throttle import ThrottledProxy
from clients.client import SessionClient
from session.auth import AuthError, signer_for
from session.cli import ensure_session
from session.ops import OpRejected
from session.protocol import Limits, encode_frame
from session.server import ServerConfig
from tests.memory import MB, current_rss, peak_rss, reset_peak_rss
from tests.server_support import AckProbe, Raw, mint, serve, spawn_server, upload


def bearer(token: str) -> dict:
    return {"Authorization": "Bearer " + token}


async def status_of(response) -> tuple[int, dict]:
    async with response as resp:
        try:
            body = await resp.json()
        except (aiohttp.ContentTypeError, json.JSONDecodeError):
            body = {}
        return resp.status, body


# -- High 1: a kicked host can mint tokens -------------------------------------------------------


@pytest.mark.asyncio
async def test_a_kicked_host_mints_nothing_and_nobody_mints_for_an_existing_id(tmp_path, http):
    running = await serve(tmp_path)
    url = f"{running.url}/api/sessions/s1/tokens"
    h1_token = mint(running, "host", participant="p-h1")
    h2_token = mint(running, "host", participant="p-h2")
    h1 = SessionClient(running.url, h1_token)
    h2 = SessionClient(running.url, h2_token, reconnect=False)
    try:
        await h1.connect()
        await h2.connect()
        # A host may not name a participant the session already has, not even as a viewer.
        status, body = await status_of(
            http.post(url, json={"role": "viewer", "participant": "p-h2"}, headers=bearer(h1_token))
        )
        assert (status, body["error"]) == (403, "forbidden")
        assert "new participants only" in body["message"]
        status, _ = await status_of(
            http.post(
                url, json={"role": "viewer", "participant": "p-guest"}, headers=bearer(h1_token)
            )
        )
        assert status == 201  # a new guest is fine
        await h1.submit({"type": "participant.kick", "participant": "p-h2"})
        for body_json in ({"role": "host"}, {"role": "viewer", "participant": "p-h1"}):
            status, body = await status_of(http.post(url, json=body_json, headers=bearer(h2_token)))
            assert (status, body["error"]) == (403, "forbidden"), body
    finally:
        await h1.close()
        await h2.close()
        await running.stop()
    # Just after a restart the room is not loaded: the kick still holds.
    running = await serve_again(tmp_path)
    try:
        status, body = await status_of(
            http.post(
                f"{running.url}/api/sessions/s1/tokens",
                json={"role": "host"},
                headers=bearer(h2_token),
            )
        )
        assert (status, body["error"]) == (403, "forbidden")
        raw = await Raw.open(http, running, hello=False)
        await raw.send({"t": "hello", "v": 1, "token": h2_token, "client": "c-back"})
        code, frames = await raw.closed()
        assert code == 4003 and frames[-1]["code"] == "forbidden"
    finally:
        await running.stop()


async def serve_again(tmp_path):
    """A new server on the data folder of :func:`serve` (the session exists)."""
    from session.server import start_server

    return await start_server(ServerConfig(tmp_path / "data"))


# -- High 2: the participant id @server ----------------------------------------------------------


@pytest.mark.asyncio
async def test_reserved_ids_are_refused_wherever_they_come_from_outside(running, http):
    host = mint(running, "host")
    status, body = await status_of(
        http.post(
            f"{running.url}/api/sessions/s1/tokens",
            json={"role": "viewer", "participant": "@server"},
            headers=bearer(host),
        )
    )
    assert status == 400 and "reserved" in body["message"]
    with pytest.raises(OpRejected, match="reserved"):
        running.server.signer.mint("s1", "viewer", participant="@server")
    # A token carrying it, signed with the real secret (as an old server might have minted it).
    payload = json.dumps(
        {"exp": 4e9, "iat": 0, "n": "x", "p": "@server", "r": "viewer", "s": "s1", "v": 1},
        separators=(",", ":"),
        sort_keys=True,
    ).encode()
    secret = (running.server.data_dir / "secret.key").read_text().strip()
    mac = hmac.new(bytes.fromhex(secret), payload, hashlib.sha256).digest()
    forged = ".".join(base64.urlsafe_b64encode(p).rstrip(b"=").decode() for p in (payload, mac))
    with pytest.raises(AuthError, match="reserved"):
        running.server.signer.verify(forged)
    raw = await Raw.open(http, running, hello=False)
    await raw.send({"t": "hello", "v": 1, "token": forged, "client": "c"})
    code, frames = await raw.closed()
    assert code == 4001 and frames[-1]["code"] == "bad_token"
    raw = await Raw.open(http, running, hello=False)
    await raw.send({"t": "hello", "v": 1, "token": host, "client": "@server"})
    code, frames = await raw.closed()
    assert code == 4002 and "reserved" in frames[-1]["message"]
    client = SessionClient(running.url, host)
    await client.connect()
    try:
        for op in (
            {"type": "role.grant", "participant": "@server", "role": "host"},
            {"type": "participant.kick", "participant": "@server"},
        ):
            with pytest.raises(OpRejected, match="reserved"):
                await client.submit(op)
    finally:
        await client.close()


# -- High 3: connections that never send a request -----------------------------------------------


def _silent_socket(port: int, source: str) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind((source, 0))
    sock.setblocking(False)
    sock.connect_ex(("127.0.0.1", port))
    return sock


def _closed_by_peer(sock: socket.socket) -> bool:
    try:
        return sock.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


@pytest.mark.asyncio
async def test_silent_and_half_sent_connections_are_capped_and_timed_out(tmp_path):
    data = tmp_path / "data"
    await ensure_session(data, "s1")
    signer = signer_for(data)
    # 400 file descriptors: the default cap is what is left after start-up and a reserve
    # (session.listener.default_max_connections), about 150 connections.
    proc, url = await spawn_server(
        data, "--max-connections-per-ip", "100", "--head-timeout", "3", nofile=400
    )
    port = int(url.rsplit(":", 1)[1])
    async with aiohttp.ClientSession() as http:
        admin = bearer(signer.mint("*", "host"))
        cap = (await (await http.get(f"{url}/api/stats", headers=admin)).json())["listener"]
    assert 100 < cap["max_connections"] < 220, cap
    sockets: list[socket.socket] = []
    try:
        async with AckProbe(url, signer.mint("s1", "presenter")) as probe:
            baseline = await probe.warm()
            reset_peak_rss(proc.pid)
            before = current_rss(proc.pid)
            # 150 silent sockets from one address, 120 from another: over the per-address cap
            # and, together, over the total.
            sockets = [_silent_socket(port, "127.0.0.3") for _ in range(150)]
            sockets += [_silent_socket(port, "127.0.0.4") for _ in range(120)]
            half = socket.create_connection(("127.0.0.1", port), 5, ("127.0.0.5", 0))
            sockets.append(half)
            half.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n")  # and never the blank line
            half.setblocking(False)
            probe.reset()
            refused: set[int] = set()
            for _ in range(40):  # the caps close the excess at once: within a second or two
                await asyncio.sleep(0.05)
                refused |= {i for i, s in enumerate(sockets[:270]) if _closed_by_peer(s)}
                if len(refused) >= 270 - cap["max_connections"]:
                    break
            assert len(refused) >= 270 - cap["max_connections"], len(refused)
            await asyncio.sleep(3.5)  # past the head timeout
            assert all(_closed_by_peer(s) for s in sockets)  # the half-sent one too
            during = list(probe.latencies)
            # A new participant gets in again.
            newcomer = SessionClient(url, signer.mint("s1", "viewer"))
            await newcomer.connect()
            await newcomer.close()
            grew = peak_rss(proc.pid) - before
        assert max(during) < max(0.5, 20 * baseline), (baseline, during)
        assert grew < 40 * MB, grew / MB
    finally:
        for sock in sockets:
            sock.close()
        proc.send_signal(signal.SIGTERM)
        await asyncio.wait_for(proc.wait(), 20)
    log = (await proc.stderr.read()).decode()
    assert "Traceback" not in log, log[-2000:]
    refusal_lines = [line for line in log.splitlines() if "refused" in line]
    assert 1 <= len(refusal_lines) <= 3, refusal_lines  # once per interval, not per attempt


# -- Medium 7: uploads are buffered whole --------------------------------------------------------


async def _body(total: int, chunk: int = 1 << 20):
    block = b"x" * chunk
    for _ in range(total // chunk):
        yield block
        await asyncio.sleep(0)


@pytest.mark.asyncio
async def test_uploads_are_streamed_capped_as_they_arrive_and_limited_in_number(tmp_path, http):
    running = await serve(tmp_path, max_upload=4 * MB)
    host = mint(running, "host")
    pid = os.getpid()
    try:
        async with AckProbe(running.url, mint(running, "presenter")) as probe:
            await probe.warm()
            reset_peak_rss(pid)
            before = current_rss(pid)
            probe.reset()

            async def big() -> int:
                try:
                    status, _ = await status_of(
                        http.post(
                            f"{running.url}/api/models?format=stl",
                            data=_body(64 * MB),
                            headers=bearer(host),
                        )
                    )
                except (aiohttp.ClientError, OSError):
                    status = 413  # the server answered 413 and closed while we were sending
                return status

            statuses = await asyncio.gather(big(), big())
            grew = peak_rss(pid) - before
            await probe.warm(1)  # the ack in flight when the uploads ended counts too
            assert all(s in (413, 429) for s in statuses), statuses
            assert 413 in statuses
            assert grew < 48 * MB, grew / MB  # two 64 MB bodies, never held
            assert probe.worst() < 1.0, probe.latencies
        assert not list(running.server.uploads_dir.iterdir())  # spooled files removed

        # Upload slots: two per session in flight, the third is refused at once.
        gate = asyncio.Event()

        async def slow_body():
            yield b"solid x\n"
            await gate.wait()

        slow = [
            asyncio.create_task(
                status_of(
                    http.post(
                        f"{running.url}/api/models?format=stl",
                        data=slow_body(),
                        headers=bearer(host),
                    )
                )
            )
            for _ in range(2)
        ]
        await asyncio.sleep(0.3)
        status, body = await status_of(
            http.post(f"{running.url}/api/models?format=stl", data=b"x", headers=bearer(host))
        )
        assert (status, body["error"]) == (429, "busy")
        gate.set()
        await asyncio.gather(*slow, return_exceptions=True)
    finally:
        await running.stop()


# -- Medium 8: access to anatomy outlives the kick and crosses sessions -------------------------


@pytest.mark.asyncio
async def test_a_kick_ends_http_access_and_sessions_do_not_read_each_others_models(
    running, http, demo_lat
):
    sha = await upload(running, demo_lat)
    await running.server.create_session("s2")
    presenter = SessionClient(running.url, mint(running, "presenter"))
    host = SessionClient(running.url, mint(running, "host"))
    viewer_token = mint(running, "viewer", participant="p-watcher")
    viewer = SessionClient(running.url, viewer_token, reconnect=False)
    try:
        for client in (presenter, host, viewer):
            await client.connect()
        await presenter.submit({"type": "node.add", "node": "jaw", "model": sha})
        model_url = f"{running.url}/api/models/{sha}"
        session_url = f"{running.url}/api/sessions/s1"
        for url in (model_url, model_url + "/info", session_url):
            status, _ = await status_of(http.get(url, headers=bearer(viewer_token)))
            assert status == 200, url
        # A viewer of another session knows the hash: it learns nothing.
        other = mint(running, "viewer", session="s2")
        for url in (model_url, model_url + "/info"):
            status, body = await status_of(http.get(url, headers=bearer(other)))
            assert (status, body["error"]) == (404, "not_found"), url
        await host.submit({"type": "participant.kick", "participant": "p-watcher"})
        for url in (model_url, model_url + "/info", session_url):
            status, body = await status_of(http.get(url, headers=bearer(viewer_token)))
            assert (status, body["error"]) == (403, "forbidden"), url
    finally:
        for client in (presenter, host, viewer):
            await client.close()


# -- Medium 10: resync spam ---------------------------------------------------------------------


@pytest.mark.asyncio
async def test_resyncs_are_paced_and_coalesced(tmp_path, http, demo_lat):
    running = await serve(tmp_path, limits=Limits(rate=10_000.0, burst=10_000, resync_interval=1.0))
    try:
        presenter = SessionClient(running.url, mint(running, "presenter"))
        await presenter.connect()
        for i in range(100):  # a scene worth resending
            presenter.send({"type": "chat.post", "text": f"{i} " + "x" * 1000})
        await presenter.wait_synced()
        raw = await Raw.open(http, running, mint(running, "viewer"), client="c-spam")
        await raw.recv_type("snapshot")
        started = time.monotonic()
        while time.monotonic() - started < 3.0:  # 110 resyncs per second
            await raw.send({"t": "resync"})
            await asyncio.sleep(1 / 110)
        snapshots = 0
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            try:
                frame = await raw.recv(timeout=max(0.01, deadline - time.monotonic()))
            except TimeoutError:
                break
            snapshots += frame is not None and frame["t"] == "snapshot"
        assert 3 <= snapshots <= 5, snapshots  # one at once, then one per second: not 330
        await presenter.close()
    finally:
        await running.stop()


# -- Low ---------------------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_tokens_given_in_the_query_are_redacted_in_the_access_log(running, http, caplog):
    token = mint(running, "viewer")
    with caplog.at_level(logging.INFO, logger="aiohttp.access"):
        status, _ = await status_of(http.get(f"{running.url}/api/sessions/s1?token={token}"))
    assert status == 200
    lines = [r.getMessage() for r in caplog.records if r.name == "aiohttp.access"]
    assert any("/api/sessions/s1?token=REDACTED" in line for line in lines), lines
    assert not any(token in line for line in lines)


@pytest.mark.asyncio
async def test_data_files_are_private_whatever_the_folder_and_the_umask(tmp_path, http, demo_lat):
    data = tmp_path / "data"
    data.mkdir(mode=0o755)
    os.chmod(data, 0o755)  # the operator made it world-readable
    old = os.umask(0)
    try:
        running = await serve(tmp_path)
        try:
            await upload(running, demo_lat, "s1")
            client = SessionClient(running.url, mint(running, "presenter"))
            await client.connect()
            await client.submit({"type": "chat.post", "text": "hello"})
            await client.close()
        finally:
            await running.stop()
    finally:
        os.umask(old)
    modes = {
        str(p.relative_to(data)): stat.S_IMODE(p.stat().st_mode) for p in [data, *data.rglob("*")]
    }
    for name in ("session.db", "secret.key"):
        assert modes[name] == 0o600, modes
    files = {n: m for n, m in modes.items() if (data / n).is_file()}
    folders = {n: m for n, m in modes.items() if (data / n).is_dir()}
    assert all(m == 0o600 for m in files.values()), files
    assert all(m == 0o700 for n, m in folders.items() if n != "."), folders
    assert any(n.endswith(".lat") for n in files) and "uploads" in folders


@pytest.mark.asyncio
async def test_interrupted_model_writes_are_cleaned_at_start(tmp_path, http, demo_lat):
    running = await serve(tmp_path)
    sha = await upload(running, demo_lat)
    models = running.server.models.root
    await running.stop()
    folder = models / sha[:2]
    (folder / f"{sha}.lat").unlink()  # a crash between the entry and the .lat
    (folder / ".tmp-x.lat.1234").write_bytes(b"half a model")
    (tmp_path / "data" / "uploads" / ".tmp-upload-1").write_bytes(b"half an upload")
    running = await serve_again(tmp_path)
    try:
        assert running.server.models.entry(sha) is None
        leftovers = [p.name for p in models.rglob("*") if p.is_file()]
        assert leftovers == [], leftovers
        assert list((tmp_path / "data" / "uploads").iterdir()) == []
        # and the model can be uploaded again
        assert (await upload(running, demo_lat)) == sha
        assert running.server.models.entry(sha) is not None
    finally:
        await running.stop()


@pytest.mark.asyncio
async def test_a_dense_upload_with_huge_coordinates_names_the_input(running, http):
    stl = (
        b"solid big\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1e308 0 0\n"
        b"vertex 0 1 0\nendloop\nendfacet\nendsolid big\n"
    )
    status, body = await status_of(
        http.post(
            f"{running.url}/api/models?format=stl&wait=1",
            data=stl,
            headers=bearer(mint(running, "host")),
        )
    )
    assert status == 400 and body["error"] == "bad_model"
    assert "uploaded STL file: vertex" in body["message"] and "1e+308" in body["message"]


@pytest.mark.asyncio
async def test_a_token_that_expires_during_a_connection_closes_it(tmp_path, http):
    running = await serve(tmp_path, heartbeat=0.4)
    try:
        raw = await Raw.open(http, running, mint(running, "viewer", ttl=1.5), client="c-exp")
        started = time.monotonic()
        code, frames = await raw.closed(timeout=5)
        assert code == 4001 and frames[-1]["code"] == "expired"
        assert time.monotonic() - started < 3.0
    finally:
        await running.stop()


# -- the protocol does what docs/protocol.md says ----------------------------------------------


@pytest.mark.slow
@pytest.mark.asyncio
async def test_a_slow_but_reading_client_is_resynced_not_dropped(tmp_path):
    """The probe's case: five presenters post 1.9 KB chat every 12.5 ms while a viewer reads at
    100 KB/s. With a heartbeat of 1 s, a ping stuck behind the backlog used to drop it."""
    running = await serve(tmp_path, heartbeat=1.0, limits=Limits(rate=1000.0, burst=2000))
    proxy = ThrottledProxy(running.host, running.port, rate=100_000)
    await proxy.start()
    viewer = SessionClient(proxy.url, mint(running, "viewer"), reconnect=False)
    presenters = [SessionClient(running.url, mint(running, "presenter")) for _ in range(5)]
    try:
        await viewer.connect()
        for p in presenters:
            await p.connect()
        text = "x" * 1900

        async def post(p: SessionClient) -> None:
            for i in range(480):  # 6 s
                p.send({"type": "chat.post", "text": f"{i} {text}"})
                await asyncio.sleep(0.0125)

        await asyncio.gather(*(post(p) for p in presenters))
        conn = next(c for c in running.server.connections if c.client_id == viewer.client_id)
        assert conn.statistics().resyncs >= 1
        assert viewer.connected, "the slow viewer was dropped"
        proxy.rate = None  # the link recovers: the viewer catches up with the same scene
        head = running.server.rooms["s1"].committed
        await viewer.wait_seq(head, timeout=30)
        room = running.server.rooms["s1"]
        assert (
            viewer.scene_hash()
            == hashlib.sha256(
                msgpack.packb(__import__("session.scene").scene.scene_to_wire(room.committed_scene))
            ).hexdigest()
        )
    finally:
        for client in (viewer, *presenters):
            await client.close()
        await proxy.close()
        await running.stop()


def _frame_of_size(size: int, **fields) -> bytes:
    """A client frame of exactly ``size`` bytes: ``fields`` plus a ``pad`` list of strings
    (each within the 16 KB string limit)."""
    pad = ["x" * 16000] * ((size - 1000) // 16003)
    short = len(encode_frame({**fields, "pad": [*pad, ""]}))
    for extra in range(size - short - 4, size - short + 1):  # the string header grows by 0-2
        data = encode_frame({**fields, "pad": [*pad, "x" * extra]})
        if len(data) == size:
            return data
    raise AssertionError(f"no frame of {size} bytes")


@pytest.mark.asyncio
async def test_a_frame_of_exactly_max_frame_bytes_is_accepted(running, http):
    limits = running.server.config.limits
    raw = await Raw.open(http, running, mint(running, "viewer"))
    exact = _frame_of_size(limits.max_frame, t="ping", id=1)
    await raw.send(exact)
    assert (await raw.recv_type("pong"))["id"] == 1
    await raw.send(_frame_of_size(limits.max_frame + 1, t="ping", id=2))
    code, _ = await raw.closed()
    assert code == 1009


@pytest.mark.asyncio
async def test_error_frames_of_undecodable_frames_name_the_frame(running, http):
    raw = await Raw.open(http, running, mint(running, "viewer"))
    broken = encode_frame({"t": "eph", "kind": "pointer"}) + b"\xc1"  # trailing garbage
    await raw.send(broken)
    error = await raw.recv_type("error")
    assert (error["code"], error["frame"]) == ("malformed", "eph")
    await raw.send(b"\xc1\xc1")  # not msgpack at all
    error = await raw.recv_type("error")
    assert error["code"] == "malformed" and "frame" in error and error["frame"] is None


# -- Medium 5 and 6: decoders that did the work a header claims ----------------------------------


@pytest.mark.asyncio
async def test_lat_uploads_claiming_what_they_cannot_hold_cost_the_server_nothing(
    running, http, demo_lat
):
    from tests.test_codec_limits import forged

    await running.server.create_session("s2")
    hosts = [mint(running, "host"), mint(running, "host", session="s2")]
    pid = os.getpid()
    refused_at_once = forged(100_000, 200_000, total=587)  # the probe's file
    decodes_till_it_fails = forged(100_000, 100_000, total=587)  # passes the payload floor
    attack = [(hosts[0], decodes_till_it_fails)] * 2 + [(hosts[1], refused_at_once)] * 2
    async with AckProbe(running.url, mint(running, "presenter")) as probe:
        baseline = await probe.warm()
        reset_peak_rss(pid)
        before = current_rss(pid)
        probe.reset()
        started = time.monotonic()
        results = await asyncio.gather(
            *(
                status_of(http.post(f"{running.url}/api/models", data=d, headers=bearer(h)))
                for h, d in attack
            )
        )
        elapsed = time.monotonic() - started
        grew = peak_rss(pid) - before
        await probe.warm(1)  # the ack in flight when the attack ended counts too
        during = list(probe.latencies)
    codes = [(status, body.get("error")) for status, body in results]
    assert codes == [(400, "bad_model")] * 4, codes
    assert "would exceed vertex_count" in results[0][1]["message"]
    assert "cannot hold 100000 vertices" in results[2][1]["message"]
    assert grew < 120 * MB, grew / MB
    assert max(during) < max(0.25, 20 * baseline), (baseline, during, elapsed)
    status, _ = await status_of(
        http.post(f"{running.url}/api/models", data=demo_lat, headers=bearer(hosts[0]))
    )
    assert status == 201  # and the server takes good models as before


@pytest.mark.asyncio
async def test_a_recording_whose_keyframe_inflates_to_gigabytes_is_refused_in_bounded_memory(
    running, http
):
    from tests.test_replay_limits import probe_file

    admin = bearer(running.server.signer.mint("*", "host"))
    bomb = probe_file()
    pid = os.getpid()
    async with AckProbe(running.url, mint(running, "presenter")) as probe:
        baseline = await probe.warm()
        reset_peak_rss(pid)
        before = current_rss(pid)
        probe.reset()
        status, body = await status_of(
            http.post(f"{running.url}/api/replays", data=bomb, headers=admin)
        )
        grew = peak_rss(pid) - before
        await probe.warm(1)
        during = list(probe.latencies)
    assert (status, body["error"]) == (400, "bad_recording"), body
    assert "scene_bytes" in body["message"] or "limit" in body["message"], body
    assert grew < 64 * MB, grew / MB
    assert max(during) < max(0.25, 20 * baseline), (baseline, during)
