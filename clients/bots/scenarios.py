"""The scenario library. A scenario is a short async function of one :class:`SessionRun`.

It joins its bots, calls ``run.begin()`` (every session of the run starts its load together),
starts behaviours with ``run.spawn`` and returns at the end of the load phase. The runner then
stops the behaviours, waits for the acks, checks every bot's scene hash against the server's and
collects the measurements. Register a new scenario in :data:`SCENARIOS`.

Behaviours (each a loop, cancelled when the load phase ends):
- presenter: starts the jaw animation (``playback.play``, looping) and drags node ``n0``;
- dragger: ``drag`` frames at ``drag_hz`` on its own node, and every :data:`GESTURE` frames
  the drag ends with a durable ``node.transform`` (the final pose), as a real client does;
- annotator (editors): every ``editor_period`` s on average one durable op: add, edit or remove
  one of its own annotations (at most :data:`KEEP_ANNOTATIONS` alive), or a chat message;
- sculptor: ``lattice.move`` of ``sculpt_vertices`` control vertices at ``sculpt_hz``;
- viewers only watch. The slow reader sends a pointer every second, as a participant does.
- slices (the ``slices`` scenario): the presenter moves a CT volume's axial plane at
  ``slice_hz``, and every other bot downloads the image of each move, as a browser does.
- lesson (the ``lesson`` scenario, clients/bots/lesson.py): the presenter steps through a
  lesson at ``lesson_hz``.
"""

from __future__ import annotations

import asyncio
import io
import math
import tempfile
from collections import deque
from collections.abc import Awaitable, Callable
from functools import cache
from pathlib import Path

import aiohttp

from clients.bots.abuse import run_probes
from clients.bots.bot import Bot, SessionRun
from clients.bots.isolated import IsolatedBot
from clients.bots.lesson import lesson
from clients.bots.metrics import CLOCK, process_cpu_seconds, process_run_delay_seconds
from clients.bots.motion import motion

GESTURE = 60  # drag frames per gesture (2 s at 30 Hz); each gesture ends with one durable op
KEEP_ANNOTATIONS = 4  # per editor, far below the scene's cap
JAW_TRACK = "jaw"

Scenario = Callable[[SessionRun], Awaitable[None]]


def node_ids(count: int) -> list[str]:
    """The node ids the run's setup creates in every session (one per dragging bot)."""
    return [f"n{i}" for i in range(max(1, count))]


def setup_ops(sha: str, draggers: int) -> list[dict]:
    """The ops that build a run's scene: one node per dragging bot (model ``sha``) and the jaw
    track on ``n0`` (the animation the presenter plays)."""
    from session.demo import jaw_track

    times, poses = jaw_track()
    nodes = node_ids(draggers)
    ops: list[dict] = [{"type": "node.add", "node": n, "model": sha, "name": n} for n in nodes]
    ops.append(
        {"type": "track.add", "track": JAW_TRACK, "node": nodes[0], "times": times, "poses": poses}
    )
    return ops


def conference_roles(run: SessionRun) -> list[str]:
    """Bot 0 presents; the next ``max(editors, draggers - 1, sculptors)`` are editors; the rest
    view."""
    o = run.options
    n = run.size
    editors = min(max(0, n - 1), max(o.editors, o.draggers - 1, o.sculptors))
    return (["presenter"] if n else []) + ["editor"] * editors + ["viewer"] * (n - 1 - editors)


def _pose(k: int, phase: float) -> list[float]:
    """A rigid transform that sweeps a slow circle: rotation about z plus a translation."""
    a = phase + 0.02 * k
    c, s = math.cos(a), math.sin(a)
    return [
        c,
        -s,
        0.0,
        20.0 * c,
        s,
        c,
        0.0,
        20.0 * s,
        0.0,
        0.0,
        1.0,
        2.0 * math.sin(3 * a),
        0.0,
        0.0,
        0.0,
        1.0,
    ]


async def drag(bot: Bot, node: str, hz: float) -> None:
    """Drag ``node`` at ``hz`` frames/s; late frames are skipped, never sent in a burst."""
    period = 1.0 / hz
    phase = bot.rng.uniform(0, 2 * math.pi)
    due = CLOCK.now() + bot.rng.uniform(0, period)  # draggers are not in lock-step
    k = 0
    while True:
        delay = due - CLOCK.now()
        if delay > 0:
            await asyncio.sleep(delay)
        elif delay < -period:
            missed = int(-delay / period)
            bot.metrics.count("drag_frames_late", missed)
            due += missed * period
        due += period
        k += 1
        pose = _pose(k, phase)
        end = k % GESTURE == 0
        bot.send_ephemeral("drag", node=node, transform=pose, end=end)
        if end:
            bot.send_op({"type": "node.transform", "node": node, "transform": pose})


async def present(bot: Bot, node: str, hz: float, *, drags: bool) -> None:
    bot.send_op({"type": "playback.play", "loop": True})
    if drags:
        await drag(bot, node, hz)


def _patches(bot: Bot, node: str) -> int:
    scene = bot.client.scene
    return scene.models[scene.nodes[node].model].n_patches


async def annotate(bot: Bot, nodes: list[str], period: float) -> None:
    """Durable ops at ``period`` s on average: annotations (own only) and chat."""
    mine: deque[str] = deque()
    k = 0
    while True:
        await asyncio.sleep(bot.rng.uniform(0.5, 1.5) * period)
        k += 1
        r = bot.rng.random()
        node = bot.rng.choice(nodes)
        anchor = [node, bot.rng.randrange(_patches(bot, node)), bot.rng.random(), bot.rng.random()]
        op: dict[str, object]
        if r < 0.3:
            op = {"type": "chat.post", "text": f"bot {bot.index}: message {k}"}
        elif mine and (len(mine) >= KEEP_ANNOTATIONS or r < 0.45):
            op = {"type": "annotation.remove", "annotation": mine.popleft()}
        elif mine and r < 0.6:
            op = {"type": "annotation.edit", "annotation": mine[-1], "text": f"edited {k}"}
        else:
            ann = f"a.{bot.client.client_id}.{k}"
            mine.append(ann)
            op = {"type": "annotation.add", "annotation": ann, "anchor": anchor, "text": f"n{k}"}
        bot.send_op(op)


async def sculpt(bot: Bot, node: str, hz: float, count: int) -> None:
    """Large lattice edits: ``count`` control vertices of ``node`` moved ``hz`` times a second."""
    scene = bot.client.scene
    n_vertices = scene.models[scene.nodes[node].model].n_vertices
    count = min(count, n_vertices)
    while True:
        await asyncio.sleep(1.0 / hz)
        indices = sorted(bot.rng.sample(range(n_vertices), count))
        positions = [[bot.rng.uniform(-50, 50) for _ in range(3)] for _ in indices]
        bot.send_op(
            {"type": "lattice.move", "node": node, "indices": indices, "positions": positions}
        )


async def point(bot: Bot, node: str, period: float = 1.0) -> None:
    """A pointer on the surface every ``period`` s."""
    while True:
        await asyncio.sleep(period)
        anchor = [node, bot.rng.randrange(_patches(bot, node)), bot.rng.random(), bot.rng.random()]
        bot.send_ephemeral("pointer", anchor=anchor)


def start_conference(run: SessionRun, bots: list[Bot]) -> None:
    """Start the conference behaviours of bots joined with :func:`conference_roles`."""
    o = run.options
    nodes = node_ids(o.draggers)
    editors = [b for b in bots if b.role == "editor"]
    sculptors = editors[len(editors) - o.sculptors :] if o.sculptors else []
    for bot in bots:
        if bot.role == "presenter":
            run.spawn(present(bot, nodes[0], o.drag_hz, drags=o.draggers >= 1))
        elif bot.role == "editor":
            if bot in sculptors:
                run.spawn(sculpt(bot, nodes[0], o.sculpt_hz, o.sculpt_vertices))
                continue
            if bot.index < o.draggers:
                run.spawn(drag(bot, nodes[bot.index], o.drag_hz))
            run.spawn(annotate(bot, nodes, o.editor_period))


# -- scenarios --------------------------------------------------------------------------------


async def conference(run: SessionRun) -> None:
    """One presenter drags a node at 30 Hz and plays the jaw animation; a few editors annotate
    and chat; the rest view. Joins are staggered (``join_concurrency`` at a time)."""
    bots = await run.join_all(conference_roles(run))
    await run.begin()
    start_conference(run, bots)
    await run.end()


async def join_storm(run: SessionRun) -> None:
    """Every bot joins at the same moment; then the conference runs."""
    bots = await run.join_all(conference_roles(run), concurrency=0)
    await run.begin()
    start_conference(run, bots)
    await run.end()


async def reconnect_storm(run: SessionRun) -> None:
    """The conference runs; at ``storm_at`` every connection of the run is cut at once and
    every bot resumes (from its epoch and seq, resending unacked ops)."""
    bots = await run.join_all(conference_roles(run))
    await run.begin()
    start_conference(run, bots)
    await run.until(run.options.storm_at)
    before = [b.client.statistics() for b in bots]
    cut_at = CLOCK.now()

    async def cut_and_resume(bot: Bot) -> bool:
        await bot.cut()
        return await bot.wait_resumed(cut_at, timeout=max(30.0, run.duration))

    resumed = await asyncio.gather(*(cut_and_resume(b) for b in bots))
    after = [b.client.statistics() for b in bots]
    run.report["storm"] = {
        "bots": len(bots),
        "resumed": sum(resumed),
        "resume_mode": sum(a.resumes > b.resumes for a, b in zip(after, before, strict=True)),
        "snapshot_fallback": sum(
            a.snapshots > b.snapshots for a, b in zip(after, before, strict=True)
        ),
    }
    await run.end()


async def slow_reader(run: SessionRun) -> None:
    """The conference with a sculptor (a stream of large lattice edits) and, in session 0, one
    more viewer whose link reads only ``slow_rate`` B/s from ``slow_at`` to ``slow_until`` of
    the load phase, and at full speed before and after (``clients`` counts it). The slow reader
    and its throttled link run in a process of their own at idle priority
    (:mod:`clients.bots.isolated`): what its client does with the backlog it reads (a resync
    snapshot, the catch-up) must not delay the other bots' receive time stamps in this process;
    what it costs the server stays counted.

    The others' latency with and without the slow reader compares within one run, the same bots
    under the same load, in the order clear, slow, clear: fan-out is recorded as ``@clear``
    from ``phase_warmup`` s (the start, when every behaviour starts at once, is left out) to
    ``slow_at`` and again from ``slow_until`` to the end, and as ``@slow`` in between. With
    the slow window in the middle, a host that drifts slower or faster over the run weighs on
    both sides alike. Frames the slow reader itself sends go to ``from_slow_fanout``, not into
    the others' fan-out. The server's statistics of the slow connection are sampled every
    second: its send queue, and the bytes it has written that the link has not taken yet
    (transport and kernel socket buffers). When its link recovers, the slow reader must catch
    up with the others while the load goes on (``recovered_s``), and converge at the end."""
    o = run.options
    slow_here = run.index == 0 and run.size >= 2
    roles = conference_roles(run)
    bots = await run.join_all(roles[:-1] if slow_here else roles)
    slow = await run.join_isolated(len(bots), "viewer", throttled=True) if slow_here else None
    await run.begin()
    start_conference(run, bots)
    info: dict = {}
    if slow is not None:
        info.update(client=slow.client_id, process=slow.policy)
        run.report["slow_reader"] = info
        await slow.call("point", node_ids(o.draggers)[0], 1.0)
        run.spawn(_watch_connection(run, slow, info))
    await run.until(min(o.phase_warmup / run.duration, o.slow_at / 2))
    if run.index == 0:
        run.metrics.phase = "clear"
    await run.until(o.slow_at)
    cpu = _ProcessCpu(slow.pid if slow is not None else None)
    if slow is not None:
        await slow.call("rate", o.slow_rate)
    if run.index == 0:
        run.metrics.phase = "slow"
    await run.until(o.slow_until)
    if slow is not None:
        info["process_cpu"] = cpu.summary()
        await slow.call("rate", None)
        run.spawn(_recovery(slow, bots, info), background=True)
    if run.index == 0:
        run.metrics.phase = "clear"
    await run.end()
    if run.index == 0:
        run.metrics.phase = None
    if slow is not None:
        await slow.call("stop")
        info["bytes_down"] = (await slow.call("link"))["bytes_down"]


async def _recovery(slow: IsolatedBot, bots: list[Bot], info: dict) -> None:
    """Seconds from the link's recovery until the slow reader holds every op the others held
    then (``recovered_s``)."""
    started = CLOCK.now()
    target = max((b.client.seq for b in bots), default=0)
    reached = await slow.call("reach", target, 60.0, timeout=65.0)
    info["recovered_s"] = round(CLOCK.now() - started, 3) if reached["seq"] >= target else None


class _ProcessCpu:
    """CPU an isolated bot's process used, and its wait for the core, from now on."""

    def __init__(self, pid: int | None) -> None:
        self.pid = pid
        self.t0 = CLOCK.now()
        self.cpu0 = None if pid is None else process_cpu_seconds(pid)
        self.wait0 = None if pid is None else process_run_delay_seconds(pid)

    def summary(self) -> dict | None:
        if self.pid is None or self.cpu0 is None:
            return None
        wall = CLOCK.now() - self.t0
        cpu, wait = process_cpu_seconds(self.pid), process_run_delay_seconds(self.pid)
        return {
            "wall_s": round(wall, 3),
            "cpu_s": None if cpu is None else round(cpu - self.cpu0, 3),
            "mean_pct": None if cpu is None else round(100 * (cpu - self.cpu0) / wall, 2),
            "waited_s": None if wait is None or self.wait0 is None else round(wait - self.wait0, 3),
        }


async def _watch_connection(run: SessionRun, slow: IsolatedBot, info: dict):
    """Sample the server's statistics of one connection every second into ``info``: its send
    queue, asyncio's write buffer and the kernel's send queue (what the slow client costs the
    server), the socket's SO_SNDBUF, and the bytes written that the link has not taken yet;
    ``resync_at``: when (s into the load phase) each resync was first seen."""
    info.update(
        queue_peak=0,
        transport_peak=0,
        kernel_peak=0,
        in_flight_peak=0,
        memory_peak=0,
        resyncs=0,
        resync_at=[],
        samples=0,
    )
    assert run.start is not None
    while True:
        await asyncio.sleep(1.0)
        stats = await run.server_stats()
        if stats is None:
            return
        conn = next((c for c in stats["connections"] if c["client"] == slow.client_id), None)
        if conn is None:
            continue
        link = await slow.call("link")
        info["send_queue_limit"] = stats["limits"]["send_queue_bytes"]
        info["socket_send_buffer"] = conn["socket_send_buffer"]
        info["samples"] += 1
        info["queue_peak"] = max(info["queue_peak"], conn["peak_queued_bytes"])
        transport = conn["transport_buffered_bytes"] or 0
        kernel = conn["socket_unsent_bytes"] or 0
        info["transport_peak"] = max(info["transport_peak"], transport)
        info["kernel_peak"] = max(info["kernel_peak"], kernel)
        info["memory_peak"] = max(info["memory_peak"], conn["queued_bytes"] + transport + kernel)
        # Written by the server but not yet read through the link: the two buffers above plus
        # the proxy's own (small) ones.
        in_flight = conn["bytes_out"] - link["largest_down"]
        info["in_flight_peak"] = max(info["in_flight_peak"], in_flight)
        elapsed = round(CLOCK.now() - run.start, 1)
        info["resync_at"] += [elapsed] * (conn["resyncs"] - info["resyncs"])
        info["resyncs"] = conn["resyncs"]


async def abuse(run: SessionRun) -> None:
    """The conference, while one client (in session 0) sends oversized, malformed and
    too-fast frames; each probe must get the answer docs/protocol.md promises. The others'
    latency is recorded per phase (``@before``, ``@probing``, ``@after``) to show what the
    abuse costs them."""
    bots = await run.join_all(conference_roles(run))
    await run.begin()
    start_conference(run, bots)
    if run.index == 0:
        run.metrics.phase = "before"
        await run.until(0.2)
        token = await run.minter.token(run.session, "viewer", "abuser", "abuser")
        run.metrics.phase = "probing"
        started = CLOCK.now()
        try:
            run.report["abuse"] = await run_probes(run.url, token)
            # Keep the phase open long enough for the others' drags to be measured in it,
            # however fast the probes were answered.
            await asyncio.sleep(max(0.0, MIN_PROBING_S - (CLOCK.now() - started)))
        finally:
            run.metrics.phase = "after"
    await run.end()
    if run.index == 0:
        run.metrics.phase = None


# -- slices -----------------------------------------------------------------------------------

SLICE_VOLUME = "ct"
SLICE_DEPTH = 48  # axial slices of the slices scenario's volume


@cache
def _phantom_nrrd(pixels: int) -> bytes:
    """The head phantom (CT, HU) of ``pixels`` x ``pixels`` x SLICE_DEPTH samples as NRRD."""
    from lattice_core.volume import head_phantom, write_nrrd

    volume, _ = head_phantom((pixels, pixels, SLICE_DEPTH), seed=11)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "head.nrrd"
        write_nrrd(path, volume)
        return path.read_bytes()


async def _attach_volume(run: SessionRun, presenter: Bot) -> int:
    """Upload the phantom and add it to the session as the presenter's volume (retrying while
    the server's jobs are busy); returns the seq of the ``volume.add``."""
    data = await asyncio.to_thread(_phantom_nrrd, run.options.slice_pixels)
    token = await run.minter.token(run.session, "host", f"uploader-{run.index}", "uploader")
    url = f"{run.url.rstrip('/')}/api/volumes?format=nrrd&modality=CT&volume={SLICE_VOLUME}&wait=1"
    headers = {"Authorization": f"Bearer {token}"}
    async with aiohttp.ClientSession() as http:
        for _ in range(120):
            async with http.post(url, data=io.BytesIO(data), headers=headers) as resp:
                body = await resp.json()
                if resp.status == 201:
                    return body["seq"]
                if resp.status != 429:
                    raise RuntimeError(f"uploading the slices volume: {resp.status} {body}")
            await asyncio.sleep(1.0)
    raise RuntimeError("uploading the slices volume: the server stayed busy")


def _watch_slices(run: SessionRun, bot: Bot, stats: dict) -> None:
    """Download the image of every move of the axial plane; ``slice_image`` is the time from
    the move's send (at the presenter) to its image here."""
    from clients.slices import shown_slices

    def on_op(record: dict, scene) -> None:
        client, cseq = record.get("client"), record.get("cseq")
        if not record["type"].startswith("volume.") or client is None or cseq is None:
            return
        sent = run.sent.get((client, cseq))
        planes = [p for p in shown_slices(scene) if p.axis == "axial"]
        if sent is None or not planes:
            return

        async def fetch() -> None:
            try:
                data = await bot.client.download(planes[0].url)
            except aiohttp.ClientError as exc:
                bot.metrics.error(f"slice_{type(exc).__name__}")
                return
            bot.metrics.record("slice_image", CLOCK.now() - sent)
            stats["images"] += 1
            stats["image_bytes"] = max(stats["image_bytes"], len(data))

        run.spawn(fetch(), background=True)

    bot.client.on("op", on_op)


async def move_slices(bot: Bot, hz: float, stats: dict) -> None:
    """The axial plane up and down through the volume at ``hz`` moves a second; every tenth
    move changes the window instead (soft tissue and bone in turn)."""
    count = SLICE_DEPTH
    k = 0
    windows = ((400.0, 40.0), (2000.0, 500.0))
    while True:
        await asyncio.sleep(1.0 / hz)
        k += 1
        if k % 10 == 0:
            window, level = windows[(k // 10) % 2]
            op = {"type": "volume.window", "volume": SLICE_VOLUME, "window": window, "level": level}
        else:
            index = abs((k % (2 * count - 2)) - (count - 1))
            op = {"type": "volume.slice", "volume": SLICE_VOLUME, "axis": "axial", "index": index}
        if bot.send_op(op) is not None:
            stats["moves"] += 1


async def slices(run: SessionRun) -> None:
    """A CT conference: the presenter adds a volume (the head phantom, ``slice_pixels`` square,
    uploaded and parsed by the server before the load phase), shows its axial plane and moves
    it at ``slice_hz``; every other bot downloads each new image. Reports the moves' fan-out
    (``op_fanout``) and ``slice_image``: from a move's send to its image at each bot."""
    roles = ["presenter"] + ["viewer"] * (run.size - 1)
    bots = await run.join_all(roles)
    presenter = next(b for b in bots if b.role == "presenter")
    await _attach_volume(run, presenter)
    show = {"type": "volume.slice", "volume": SLICE_VOLUME, "axis": "axial", "shown": True}
    seq = await presenter.client.submit(show)
    await asyncio.gather(*(b.client.wait_seq(seq) for b in bots))
    stats = {"moves": 0, "images": 0, "image_bytes": 0}
    run.report["slices"] = stats
    for bot in bots:
        if bot is not presenter:
            _watch_slices(run, bot, stats)
    await run.begin()
    run.spawn(move_slices(presenter, run.options.slice_hz, stats))
    await run.end()


#: Shortest time the abuse scenario's ``@probing`` phase stays open (s).
MIN_PROBING_S = 0.5

SCENARIOS: dict[str, Scenario] = {
    "conference": conference,
    "join-storm": join_storm,
    "reconnect-storm": reconnect_storm,
    "slow-reader": slow_reader,
    "abuse": abuse,
    "slices": slices,
    "lesson": lesson,
    "motion": motion,
}
