"""``lattice track``: recorded motion into a session, and its paths as a clinician reads them.

    lattice track import FILE -o TRACK.json [--node NAME] [--track ID] [--resample SECONDS]
                         [--keep-times] [--json]
    lattice track send LINK TRACK.json [--node NAME] [--play] [--loop]
    lattice track plot SOURCE -o PATHS.png [--point NAME=X,Y,Z ...] [--anterior X,Y,Z]
                       [--up X,Y,Z] [--title TEXT]

``import`` reads a motion file (``lattice_core.motion.poses``: ``.raw`` pose files, CSV with a
4x4 matrix or a translation and quaternion per row), re-orthonormalises its rotations and writes
the ``track.add`` op (docs/protocol.md section 4) as JSON, printing what it did. ``send`` joins
the session of a link and adds the track: a track of more keyframes than one op carries goes as
its ``track.add`` and then ``track.extend`` ops (:func:`send_track`). ``plot`` draws the paths of
points of the moving model: given a ``TRACK.json`` and ``--point``\\ s, or the trails of a live
session given its link.

Input errors print ``lattice: error: <message>`` and exit 2.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import sys
from pathlib import Path

from lattice_core.atomic import atomic_write
from lattice_core.errors import LatticeMeshError
from lattice_core.motion import poses as pose_files
from lattice_core.motion.track import KEYFRAMES_PER_OP, track_ops

_ID_RE = re.compile(r"[A-Za-z0-9_.:-][A-Za-z0-9_.:@-]{0,63}\Z")


def add_track(parser: argparse.ArgumentParser) -> None:
    """import recorded motion as a track, send it, plot its paths"""
    sub = parser.add_subparsers(dest="track_command", required=True, metavar="ACTION")

    imp = sub.add_parser("import", help="read a motion file, write a track.add op (JSON)")
    imp.add_argument("file", type=Path, help=".raw pose file, or CSV with a header")
    imp.add_argument("-o", "--out", type=Path, required=True, help="TRACK.json to write")
    imp.add_argument("--node", help="node the track moves (default: the track id)")
    imp.add_argument("--track", help="track id (default: the file's name)")
    imp.add_argument(
        "--resample", type=float, metavar="SECONDS", help="keyframes every SECONDS (e.g. 0.11)"
    )
    imp.add_argument(
        "--keep-times", action="store_true", help="keep the file's times (default: start at 0)"
    )
    imp.add_argument(
        "--max-bytes",
        type=int,
        default=pose_files.MAX_BYTES,
        help=f"refuse larger files (default {pose_files.MAX_BYTES})",
    )
    imp.add_argument("--json", action="store_true", help="print the report as JSON")
    imp.set_defaults(func=_run_import)

    send = sub.add_parser("send", help="add a TRACK.json to the session of a join link")
    send.add_argument("link", help="join link (http://HOST:PORT/join#token=...)")
    send.add_argument("track_file", type=Path, metavar="TRACK.json")
    send.add_argument("--token", help="join token, if the link has none")
    send.add_argument("--node", help="node the track moves (default: the file's)")
    send.add_argument("--play", action="store_true", help="start the shared playback")
    send.add_argument("--loop", action="store_true", help="with --play: loop")
    send.set_defaults(func=_run_send)

    plot = sub.add_parser("plot", help="PNG of point paths in the sagittal and frontal planes")
    plot.add_argument("source", help="TRACK.json (with --point), or a join link (its trails)")
    plot.add_argument("-o", "--out", type=Path, required=True, help="PNG to write")
    plot.add_argument(
        "--point",
        action="append",
        default=[],
        metavar="NAME=X,Y,Z",
        help="a rest point of the model (mm) to follow; repeat for several",
    )
    plot.add_argument("--token", help="join token, if the link has none")
    plot.add_argument("--anterior", default="0,-1,0", help="model direction to the front")
    plot.add_argument("--up", default="0,0,1", help="model direction up")
    plot.add_argument("--title", default="", help="figure title")
    plot.set_defaults(func=_run_plot)


# -- import -------------------------------------------------------------------------------------


def _id_from(text: str, what: str) -> str:
    if not _ID_RE.match(text):
        raise LatticeMeshError(
            f"{what}={text!r} is not an id (1-64 of A-Z a-z 0-9 _ . : @ -, not starting with @)"
        )
    return text


def _run_import(args: argparse.Namespace) -> int:
    from lattice_core.motion import import_track, read_pose_file, track_op

    series = read_pose_file(args.file, max_bytes=args.max_bytes)
    track = import_track(series, resample=args.resample, keep_times=args.keep_times)
    track_id = _id_from(args.track or re.sub(r"[^A-Za-z0-9_.:-]", "_", args.file.stem), "track")
    node = _id_from(args.node or track_id, "node")
    op = track_op(track, track_id, node)
    data = json.dumps(op, separators=(",", ":")).encode() + b"\n"
    atomic_write(args.out, data)
    report = {
        "source": str(args.file),
        "out": str(args.out),
        "track": track_id,
        "node": node,
        **track.report,
        "bytes": len(data),
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(_describe_import(report))
    return 0


def _describe_import(r: dict) -> str:
    lines = [
        f"{r['source']}: {r['rows']} poses ({r['layout']}) -> {r['out']}",
        f"  track {r['track']!r} on node {r['node']!r}: {r['keyframes']} keyframes over "
        f"{r['duration']:.6g} s, every {r['step']:.6g} s"
        + (
            f" (from {r['step_min']:.6g} to {r['step_max']:.6g} s)"
            if r["step_max"] - r["step_min"] > 1e-9 * max(1.0, r["step"])
            else ""
        ),
    ]
    if r["resampled"] is not None:
        lines.append(f"  resampled every {r['resampled']:g} s from the file's poses")
    if r["time_offset"]:
        lines.append(f"  times shifted by -{r['time_offset']:.6g} s to start at 0")
    if r["layout"] == "csv-quaternion":
        lines.append(
            f"  quaternions normalised: |q| was off 1 by {r['max_orthonormal_correction']:.3g} "
            "at worst"
        )
    else:
        where = f" (line {r['correction_line']})" if r["correction_line"] else ""
        lines.append(
            f"  rotations re-orthonormalised: |R Rᵀ − I| was {r['max_orthonormality_error']:.3g}"
            f" at worst; entries moved by {r['max_orthonormal_correction']:.3g} at worst{where}"
        )
    lines.append(f"  translations within +-{r['max_translation']:.4g} mm")
    if r["ops"] > 1:
        lines.append(
            f"  {r['keyframes']} keyframes are more than one op carries ({KEYFRAMES_PER_OP}): "
            f"`lattice track send` sends them as track.add and {r['ops'] - 1} track.extend"
        )
    return "\n".join(lines)


# -- send ---------------------------------------------------------------------------------------


def read_track_file(path: Path) -> dict:
    """A TRACK.json written by ``import``: a ``track.add`` op (any number of keyframes)."""
    if path.stat().st_size > 256 << 20:
        raise LatticeMeshError(f"{path}: over 256 MiB; not a track written by lattice track")
    try:
        op = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LatticeMeshError(f"{path}: not JSON ({exc})") from None
    if not isinstance(op, dict) or op.get("type") != "track.add":
        raise LatticeMeshError(f"{path}: not a track.add op (lattice track import writes one)")
    for key in ("track", "node", "times", "poses"):
        if key not in op:
            raise LatticeMeshError(f"{path}: the track.add op has no {key!r}")
    if not isinstance(op["times"], list) or not isinstance(op["poses"], list):
        raise LatticeMeshError(f"{path}: times and poses must be lists")
    return op


async def send_track(client, op: dict, per_op: int = KEYFRAMES_PER_OP) -> int:
    """Add a track of any length to the client's session; returns the seq of its last op.

    Args:
        client: a connected :class:`clients.client.SessionClient` whose role may stage tracks.
        op: a ``track.add`` op, possibly with more than ``per_op`` keyframes: it goes as its
            ``track.add`` and ``track.extend`` ops, sent at once and applied in order.

    Raises:
        OpRejected from the first op the server refuses (the ones after it then fail too:
        nothing is applied past a refused op, and the track stays as long as what was acked).
    """
    cseqs = [client.send(chunk) for chunk in track_ops(op, per_op)]
    seqs = [await client.wait_acked(cseq) for cseq in cseqs]
    return seqs[-1]


def _run_send(args: argparse.Namespace) -> int:
    op = read_track_file(args.track_file)
    if args.node:
        op["node"] = _id_from(args.node, "node")
    return asyncio.run(_send(args, op))


async def _send(args: argparse.Namespace, op: dict) -> int:
    from clients.client import SessionClient
    from session.ops import OpRejected

    client = SessionClient(args.link, args.token, reconnect=False)
    try:
        await client.connect()
        try:
            seq = await send_track(client, op)
            if args.play:
                seq = await client.submit({"type": "playback.play", "loop": bool(args.loop)})
        except OpRejected as exc:
            print(f"lattice: error: the session refused the track: {exc}", file=sys.stderr)
            return 2
    finally:
        await client.close()
    count = len(op["times"])
    print(
        f"lattice track: track {op['track']!r} ({count} keyframes) on node {op['node']!r} "
        f"in session {client.session}, durable at seq {seq}"
    )
    return 0


# -- plot ---------------------------------------------------------------------------------------


def _direction(text: str, what: str):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3:
        raise LatticeMeshError(f"--{what}={text!r} must be three comma-separated numbers X,Y,Z")
    return values[0], values[1], values[2]


def _named_point(text: str) -> tuple[str, tuple[float, float, float]]:
    name, sep, xyz = text.partition("=")
    if not sep or not name.strip():
        raise LatticeMeshError(f"--point={text!r} must be NAME=X,Y,Z")
    return name.strip(), _direction(xyz, "point")


def _run_plot(args: argparse.Namespace) -> int:
    from lattice_core.motion.plot import plot_paths, track_path

    anterior = _direction(args.anterior, "anterior")
    up = _direction(args.up, "up")
    if re.match(r"https?://", args.source):
        if args.point:
            raise LatticeMeshError("--point is for a TRACK.json; a session's trails name theirs")
        paths = asyncio.run(_session_paths(args.source, args.token))
        if not paths:
            raise LatticeMeshError(f"the session of {args.source.split('#')[0]} has no trails")
    else:
        if not args.point:
            raise LatticeMeshError("name the points to follow: --point NAME=X,Y,Z")
        op = read_track_file(Path(args.source))
        from session.ops import OpRejected, validate

        try:  # the keyframes as the server would take them (any length)
            for chunk in track_ops(op):
                validate(chunk, stamped=False)
        except OpRejected as exc:
            raise LatticeMeshError(f"{args.source}: {exc}") from None
        paths = [
            track_path(name, op["times"], op["poses"], point)
            for name, point in map(_named_point, args.point)
        ]
    try:
        out = plot_paths(paths, args.out, title=args.title, anterior=anterior, up=up)
    except ValueError as exc:
        raise LatticeMeshError(str(exc)) from None
    print(f"lattice track: wrote {out} ({', '.join(p.name for p in paths)})")
    return 0


async def _session_paths(link: str, token: str | None):
    """The paths of a live session's trails, from its committed scene."""
    from clients.client import SessionClient
    from lattice_core.motion.plot import PointPath
    from session.optypes.motion import PART
    from session.trails import trail_path

    client = SessionClient(link, token, reconnect=False)
    try:
        await client.connect()
        scene = client.scene
    finally:
        await client.close()
    paths = []
    for trail_id, trail in sorted(scene.part(PART).items()):
        times, points = trail_path(scene, trail_id)
        paths.append(PointPath(trail.name or trail_id, times, points, points[0].copy()))
    return paths
