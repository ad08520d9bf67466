"""``lattice volume LINK PATH``: attach a CT/MR volume to a session from the command line.

The volume is uploaded over HTTP with the link's token (a host's or presenter's) and parsed by
the server (``POST /api/volumes?volume=ID``, docs/protocol.md section 14); once it is stored
the uploader's ``volume.add`` puts it in the scene and every client shows its slices. A DICOM
folder travels as a zip of its files; the formats the server takes as one file (``.zip``,
``.dcm``, ``.nii``, ``.nii.gz``, ``.nrrd``, ``.mha``) go as they are; any other volume the
readers take (a detached ``.nhdr`` or ``.mhd`` header with its data files, ``.npy`` with
``--spacing``) is read here and sent as one NRRD. Refusals print ``lattice: error:`` with the
server's message and exit with status 2.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import sys
import tempfile
import zipfile
from pathlib import Path

import aiohttp

from clients.client import parse_link
from lattice_core.volume.cli import _triple

AS_IS = {".zip": "zip", ".dcm": "dcm", ".nii": "nii", ".gz": "nii.gz", ".nrrd": "nrrd",
         ".mha": "mha"}  # fmt: skip


def add_volume(parser: argparse.ArgumentParser) -> None:
    """attach a CT/MR volume to a session"""
    parser.add_argument("link", metavar="LINK", help="join link of a host or presenter")
    parser.add_argument("path", metavar="PATH", type=Path, help="DICOM folder or volume file")
    parser.add_argument("--volume", default="ct", help="its id in the scene (default ct)")
    parser.add_argument("--name", default="", help="its name in the Slices panel")
    parser.add_argument("--modality", choices=("CT", "MR"), help="override the file's modality")
    parser.add_argument("--spacing", type=_triple, metavar="SI,SJ,SK", help="mm, for .npy/.raw")
    parser.add_argument("--token", help="the token, if the link has none")
    parser.add_argument("--json", action="store_true", help="print the server's answer")
    parser.set_defaults(func=_run)


def _fail(message: str) -> int:
    print(f"lattice: error: {message}", file=sys.stderr)
    return 2


def payload(path: Path, spacing=None) -> tuple[bytes, str]:
    """(bytes to upload, format) of a volume path; raises OSError, VolumeError."""
    if path.is_dir():
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
            for file in sorted(p for p in path.rglob("*") if p.is_file()):
                archive.write(file, file.relative_to(path).as_posix())
        return buffer.getvalue(), "zip"
    fmt = AS_IS.get(path.suffix.lower())
    if fmt == "nii.gz" and not path.name.lower().endswith(".nii.gz"):
        fmt = None
    if fmt is not None:
        return path.read_bytes(), fmt
    from lattice_core.volume import read_volume, write_nrrd

    volume = read_volume(path, spacing=spacing)
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "volume.nrrd"
        write_nrrd(out, volume)
        return out.read_bytes(), "nrrd"


def _run(args: argparse.Namespace) -> int:
    from lattice_core.volume.data import VolumeError

    try:
        base, token = parse_link(args.link)
    except ValueError as exc:
        return _fail(str(exc))
    token = args.token or token
    if not token:
        return _fail("the link has no token; give --token")
    try:
        data, fmt = payload(args.path, args.spacing)
    except VolumeError as exc:
        return _fail(str(exc))
    query = {"format": fmt, "volume": args.volume, "name": args.name, "wait": "1"}
    if args.modality:
        query["modality"] = args.modality
    status, body = asyncio.run(_upload(base, token, data, query))
    if status != 201:
        return _fail(body.get("message", f"HTTP {status}"))
    if args.json:
        print(json.dumps(body))
    else:
        shape = " x ".join(map(str, body["shape"]))
        print(f"volume {args.volume!r} ({shape} samples, {body['modality']}) is in the session")
    return 0


async def _upload(base: str, token: str, data: bytes, query: dict) -> tuple[int, dict]:
    headers = {"Authorization": f"Bearer {token}"}
    async with (
        aiohttp.ClientSession() as http,
        http.post(f"{base}/api/volumes", params=query, data=io.BytesIO(data), headers=headers) as r,
    ):
        try:
            body = await r.json()
        except (aiohttp.ContentTypeError, ValueError):
            body = {"message": f"HTTP {r.status}: {(await r.text())[:200]}"}
        return r.status, body
