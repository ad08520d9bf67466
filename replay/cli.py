"""``lattice record``, ``lattice replay`` and ``lattice obfuscate`` (registered in
pyproject.toml's ``lattice.commands`` entry points).

    lattice record --data DIR --session S -o talk.lrec [--follow [--from-head]]
    lattice replay talk.lrec --info [--verify] [--json]
    lattice replay talk.lrec --serve [--host H] [--port P] [--data DIR] [--autoplay]
    lattice replay talk.lrec --screenshot shot.png [--at SECONDS] [--n N]
    lattice obfuscate in.lrec -o out.lrec

A recording that cannot be read, an unknown session or a record that does not apply prints
``lattice <command>: error: <message>`` and exits with status 2.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import signal
import sys
import tempfile
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path

from replay.format import Recording, RecordingError
from replay.recorder import DEFAULT_KEYFRAME_OPS, DEFAULT_KEYFRAME_SECONDS, RecordingSummary


def _fail(command: str, exc: BaseException | str) -> int:
    print(f"lattice {command}: error: {exc}", file=sys.stderr)
    return 2


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not WxH") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"{text!r} is smaller than 16x16")
    return w, h


def _clock(seconds: float) -> str:
    minutes, s = divmod(seconds, 60.0)
    hours, minutes = divmod(int(minutes), 60)
    return f"{hours}:{minutes:02d}:{s:06.3f}"


def _print_summary(out: Path | str, summary: RecordingSummary) -> None:
    print(
        f"wrote {out}: {summary.ops} ops (seq {summary.first_seq}..{summary.last_seq}), "
        f"{_clock(summary.duration)}, {summary.keyframes} keyframes, {summary.models} models, "
        f"{summary.bytes} bytes"
    )


# -- record -------------------------------------------------------------------------------------


def add_record(parser: argparse.ArgumentParser) -> None:
    """export a session to a .lrec recording"""
    parser.add_argument("--data", required=True, help="the server's data dir (running or not)")
    parser.add_argument("--session", required=True, help="session id to record")
    parser.add_argument("-o", "--output", required=True, type=Path, help="the .lrec file")
    parser.add_argument(
        "--follow",
        action="store_true",
        help="keep recording new ops as the server makes them durable, until Ctrl-C",
    )
    parser.add_argument(
        "--from-head",
        action="store_true",
        help="with --follow: start at the session's current state instead of its beginning",
    )
    parser.add_argument(
        "--keyframe-ops",
        type=_positive_int,
        default=DEFAULT_KEYFRAME_OPS,
        help=f"a keyframe at least every N ops (default {DEFAULT_KEYFRAME_OPS})",
    )
    parser.add_argument(
        "--keyframe-seconds",
        type=_positive_float,
        default=DEFAULT_KEYFRAME_SECONDS,
        help=f"... or every S seconds of session time (default {DEFAULT_KEYFRAME_SECONDS:g})",
    )
    parser.set_defaults(func=run_record)


def run_record(args: argparse.Namespace) -> int:
    if args.from_head and not args.follow:
        return _fail("record", "--from-head needs --follow")
    options = {"keyframe_ops": args.keyframe_ops, "keyframe_seconds": args.keyframe_seconds}
    try:
        if args.follow:
            summary = asyncio.run(_follow(args, options))
        else:
            from replay.recorder import export_data_dir

            summary = asyncio.run(export_data_dir(args.data, args.session, args.output, **options))
    except RecordingError as exc:
        return _fail("record", exc)
    _print_summary(args.output, summary)
    return 0


async def _follow(args: argparse.Namespace, options: dict) -> RecordingSummary:
    from replay.recorder import record_live_data_dir

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(
        f"lattice record: recording session {args.session!r} to {args.output}; Ctrl-C to stop",
        file=sys.stderr,
        flush=True,
    )
    return await record_live_data_dir(
        args.data, args.session, args.output, stop, from_head=args.from_head, **options
    )


# -- replay -------------------------------------------------------------------------------------


def add_replay(parser: argparse.ArgumentParser) -> None:
    """describe a .lrec recording or serve it live"""
    parser.add_argument("input", type=Path, help="a .lrec recording")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--info", action="store_true", help="describe the recording")
    mode.add_argument(
        "--serve", action="store_true", help="serve it as a live replay session; print links"
    )
    mode.add_argument(
        "--screenshot", metavar="PNG", type=Path, help="render the recording at --at offscreen"
    )
    parser.add_argument(
        "--verify", action="store_true", help="with --info: replay every op, check keyframes"
    )
    parser.add_argument("--json", action="store_true", help="with --info: one JSON object")
    parser.add_argument("--host", default="127.0.0.1", help="with --serve (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8765, help="with --serve; 0 picks a free one")
    parser.add_argument(
        "--data", help="with --serve: the server's data dir (default: a temporary one)"
    )
    parser.add_argument("--session", help="with --serve: id of the replay session")
    parser.add_argument("--name", help="with --serve: its display name")
    parser.add_argument("--autoplay", action="store_true", help="with --serve: start playing")
    parser.add_argument("--public-url", help="with --serve: base URL for join links")
    parser.add_argument(
        "--at", type=float, help="with --screenshot: position in seconds (default: the end)"
    )
    parser.add_argument("--n", type=_positive_int, default=8, help="tessellation level (8)")
    parser.add_argument(
        "--size", type=_size, default="1024x768", help="with --screenshot: WxH (1024x768)"
    )
    parser.set_defaults(func=run_replay)


def describe(recording: Recording) -> dict:
    """Facts about a recording as a JSON-ready dict (``lattice replay --info``)."""
    header = recording.header
    types = Counter(recording.op(i)["type"] for i in range(recording.n_ops))
    return {
        "version": header.version,
        "session": header.session,
        "meta": dict(header.meta),
        "recorder": header.recorder,
        "created": header.created,
        "t0": header.t0,
        "duration": recording.duration,
        "start_seq": header.start_seq,
        "ops": recording.n_ops,
        "first_seq": header.start_seq + 1,
        "last_seq": recording.last_seq,
        "keyframes": len(recording.keyframes),
        "models": sorted(recording.models),
        "bytes": recording.size,
        "op_types": dict(types.most_common()),
        "damage": None if recording.damage is None else str(recording.damage),
    }


def run_replay(args: argparse.Namespace) -> int:
    if args.serve and (args.verify or args.json):
        return _fail("replay", "--verify and --json go with --info")
    try:
        recording = Recording.read(args.input)
        if args.info:
            return _info(args, recording)
        if args.screenshot:
            shot = screenshot(recording, args.screenshot, at=args.at, n=args.n, size=args.size)
            path = asyncio.run(shot)
            print(f"lattice replay: wrote {path}")
            return 0
        return asyncio.run(_serve(args))
    except (RecordingError, OSError) as exc:
        return _fail("replay", exc)


def _info(args: argparse.Namespace, recording: Recording) -> int:
    from replay.player import verify

    info = describe(recording)
    if args.verify:
        checked = verify(recording)
        info["verified"] = {"keyframes": checked.keyframes, "hash": checked.hash}
    if args.json:
        print(json.dumps(info))
        return 0
    started = datetime.fromtimestamp(info["t0"], UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    mix = ", ".join(f"{k} {v}" for k, v in info["op_types"].items()) or "none"
    rows = [
        ("file", f"{args.input} ({info['bytes']} bytes, .lrec v{info['version']})"),
        ("session", f"{info['session']} {json.dumps(info['meta'])}"),
        ("recorded", f"{started}, by {info['recorder']}"),
        ("duration", _clock(info["duration"])),
        ("ops", f"{info['ops']} (seq {info['first_seq']}..{info['last_seq']})"),
        ("op types", mix),
        ("keyframes", info["keyframes"]),
        ("models", ", ".join(info["models"]) or "none"),
        ("status", "complete" if info["damage"] is None else f"DAMAGED: {info['damage']}"),
    ]
    if args.verify:
        rows.append(("verified", f"{info['verified']['keyframes']} keyframes match"))
        rows.append(("final hash", info["verified"]["hash"]))
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    return 0


async def screenshot(
    recording: Recording,
    out: str | Path,
    *,
    at: float | None = None,
    n: int = 8,
    size: tuple[int, int] = (1024, 768),
) -> Path:
    """Render the recording at position ``at`` (s; default the end) offscreen to a PNG, with
    the live viewer's code on a SessionClient that mirrors a Player."""
    import os

    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    from clients.models import edited_mesh
    from clients.viewer import SceneView
    from replay.mirror import client_for
    from replay.player import Player

    player = Player(recording)
    player.seek(player.duration if at is None else at)
    client = client_for(player, n=n)
    await client.connect()
    try:
        meshes, bases = {}, {}
        for node_id, node in client.scene.nodes.items():
            meshes[node_id] = await client.tessellation(node_id)
            bases[node_id] = edited_mesh(await client.model(node.model), node)
        plotter = pv.Plotter(off_screen=True, window_size=list(size))
        plotter.set_background("#20242c")
        SceneView(plotter).update(client.scene, meshes, bases, client.server_now())
        plotter.view_isometric()
        plotter.reset_camera()
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        plotter.screenshot(str(path))
        plotter.close()
        return path
    finally:
        await client.close()


async def _serve(args: argparse.Namespace) -> int:
    from replay.live import open_replay
    from session.server import ServerConfig, start_server
    from session.store import SessionExists

    data_dir = Path(args.data) if args.data else Path(tempfile.mkdtemp(prefix="lattice-replay-"))
    running = await start_server(
        ServerConfig(data_dir, public_url=args.public_url), args.host, args.port
    )
    try:
        data = await asyncio.to_thread(args.input.read_bytes)
        try:
            info = await open_replay(
                running.server, data, session=args.session, name=args.name, autoplay=args.autoplay
            )
        except SessionExists:
            raise RecordingError(
                f"session {args.session!r} exists in {data_dir}; choose another --session"
            ) from None
        signer = running.server.signer
        host = running.server.link(signer.mint(info.session, "host", name="Host"))
        viewer = running.server.link(signer.mint(info.session, "viewer", name="Viewer"))
        print(
            f"lattice replay: serving {args.input} as session {info.session!r} "
            f"({_clock(info.duration)}, {info.ops} ops) on {running.url}",
            flush=True,
        )
        if info.damage is not None:
            print(f"lattice replay: warning: {info.damage}", file=sys.stderr, flush=True)
        print(f"host:   {host}")
        print(f"viewer: {viewer}", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        print("lattice replay: shutting down", file=sys.stderr, flush=True)
    finally:
        await running.stop()
        if not args.data:
            shutil.rmtree(data_dir, ignore_errors=True)
    return 0


# -- obfuscate ----------------------------------------------------------------------------------


def add_obfuscate(parser: argparse.ArgumentParser) -> None:
    """replace a recording's texts, keep its structure"""
    parser.add_argument("input", type=Path, help="the .lrec recording")
    parser.add_argument("-o", "--output", required=True, type=Path, help="the obfuscated copy")
    parser.add_argument(
        "--key",
        help="secret for a reproducible mapping of texts (default: random, not reversible)",
    )
    parser.set_defaults(func=run_obfuscate)


def run_obfuscate(args: argparse.Namespace) -> int:
    from replay.obfuscate import obfuscate_file

    if args.input.resolve() == args.output.resolve():
        return _fail("obfuscate", "-o must not be the input file")
    key = None if args.key is None else args.key.encode("utf-8")
    try:
        summary, source = obfuscate_file(args.input, args.output, key=key)
    except (RecordingError, OSError) as exc:
        return _fail("obfuscate", exc)
    if source.damage is not None:
        print(f"lattice obfuscate: warning: {source.damage}", file=sys.stderr)
    _print_summary(args.output, summary)
    return 0
