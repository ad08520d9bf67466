"""Size table of the .lat codec: bytes, connectivity bits per face, position bits per vertex.

Meshes: generated shapes (always) and QEM simplifications (fast-simplification) of the anatomical
meshes in ../shared/data/meshes at about 100, 300, 1000 and 3000 faces (skipped when the folder is
absent). Every mesh is put in canonical order first (what `lattice convert` writes). Columns:

- bytes: whole .lat file (header and checksum 36-40 bytes) at q position bits;
- conn b/F: connectivity alone, range-coded, in bits per face;
- pos b/V: the rest of the payload in bits per vertex, and that as a fraction of 3q;
- zlib/lzma: the same symbols and residuals as one byte / int16 each, through zlib -9 and
  lzma (raw, no container), header excluded: what the stdlib coders would give instead;
- draco: DracoPy (compression level 10, same q) on the triangulated mesh, for scale.

    .venv/bin/python bench/codec_size.py [--bits 10 12] [--faces 100 300 1000 3000]
"""

from __future__ import annotations

import argparse
import lzma
import os
import sys
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lattice_core import LatticeMesh, codec
from lattice_core.codec import connectivity, geometry
from lattice_core.codec.lat import _grid
from lattice_core.codec.rangecoder import RangeEncoder

DATA = Path(
    os.environ.get("LATTICE_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data"
)
ANATOMY = [
    "mandible_artisynth_jaw_smooth.obj",
    "vertebra_c3_artisynth.obj",
    "calcaneus_left_vhf.stl",
    "patella_left_vhf.stl",
]


class _Recorder(connectivity.EncoderIO):
    """Encoder IO that also records the symbols (for the stdlib-coder comparison)."""

    def __init__(self, enc, topology):
        super().__init__(enc, topology)
        self.symbols: list[int] = []

    def start_face(self, ctx):
        k = super().start_face(ctx)
        self.symbols.append(k)
        return k

    def gate(self, g, j, boundary_ctx, size_ctx):
        k = super().gate(g, j, boundary_ctx, size_ctx)
        self.symbols.append(k)
        return k

    def corner(self, i, candidates, ctx, n_decoded):
        symbol, ref = super().corner(i, candidates, ctx, n_decoded)
        self.symbols.append(200 + symbol)
        if symbol == connectivity.SYM_X:
            self.symbols += list(int(n_decoded - 1 - ref).to_bytes(3, "little"))
        return symbol, ref


def _stdlib_sizes(mesh: LatticeMesh, bits: int) -> tuple[int, int]:
    enc = RangeEncoder()
    io = _Recorder(enc, mesh.topology)
    trav = connectivity.traverse(io, mesh.n_vertices, mesh.n_faces, _never)
    grid = _grid(mesh, bits, None)
    q = geometry.quantise(mesh.vertices, grid)
    plan = geometry.prediction_plan(trav)
    residual = q - geometry._predict_int(plan, q, grid.counts)
    raw = bytes(io.symbols) + residual.astype("<i4").astype("<i2").tobytes()
    raw_lzma = lzma.compress(raw, format=lzma.FORMAT_RAW, filters=[{"id": lzma.FILTER_LZMA2}])
    return len(zlib.compress(raw, 9)), len(raw_lzma)


def _never(reason: str) -> Exception:
    raise AssertionError(reason)


def _connectivity_bytes(mesh: LatticeMesh) -> int:
    enc = RangeEncoder()
    connectivity.traverse(
        connectivity.EncoderIO(enc, mesh.topology), mesh.n_vertices, mesh.n_faces, _never
    )
    return len(enc.finish())


def _draco_bytes(mesh: LatticeMesh, bits: int) -> int | None:
    try:
        import DracoPy
    except ImportError:
        return None
    triangles = [
        [f[0], f[i], f[i + 1]]
        for f in (f.tolist() for f in mesh.faces)
        for i in range(1, len(f) - 1)
    ]
    data = DracoPy.encode(
        mesh.vertices.astype(np.float32),
        np.asarray(triangles, dtype=np.uint32),
        quantization_bits=bits,
        compression_level=10,
    )
    return len(data)


def _generated() -> dict[str, LatticeMesh]:
    from lattice_testkit import shapes

    return {
        "icosphere(3) tris": shapes.icosphere(3),
        "torus 24x16 quads": shapes.torus(24, 16),
        "torus 8x6 mixed": shapes.torus_triangles(8, 6),
        "open grid 12x12": shapes.open_grid(12, 12),
    }


def _anatomy(face_targets: list[int]) -> dict[str, LatticeMesh]:
    if not (DATA / "meshes").is_dir():
        print(f"# {DATA / 'meshes'} not found: anatomical rows skipped", file=sys.stderr)
        return {}
    import fast_simplification
    import trimesh

    out = {}
    for name in ANATOMY:
        path = DATA / "meshes" / name
        if not path.exists():
            continue
        dense = trimesh.load(path, force="mesh", process=True)
        for target in face_targets:
            reduction = 1 - target / len(dense.faces)
            v, f = fast_simplification.simplify(dense.vertices, dense.faces, reduction)
            tri = trimesh.Trimesh(v, f, process=True)
            tri = max(tri.split(only_watertight=False), key=lambda c: len(c.faces))
            try:
                mesh = LatticeMesh(tri.vertices, tri.faces, fix_orientation=True)
            except ValueError as exc:  # QEM output can be non-manifold at tiny sizes
                print(f"# {name} at {target} faces skipped: {exc}", file=sys.stderr)
                continue
            out[f"{Path(name).stem[:22]} {mesh.n_faces}F"] = mesh
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bits", type=int, nargs="+", default=[10, 12])
    parser.add_argument("--faces", type=int, nargs="+", default=[100, 300, 1000, 3000])
    args = parser.parse_args()
    meshes = {**_generated(), **_anatomy(args.faces)}
    header = (
        f"| {'mesh':30s} | {'V':>5s} | {'F':>5s} | q  | {'bytes':>6s} | conn b/F | pos b/V "
        f"| /3q  | {'zlib':>6s} | {'lzma':>6s} | {'draco':>6s} | enc ms | dec ms |"
    )
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for name, raw in meshes.items():
        mesh = codec.canonical_order(raw)
        conn = _connectivity_bytes(mesh)
        for bits in args.bits:
            start = time.perf_counter()
            data = codec.encode(mesh, position_bits=bits)
            middle = time.perf_counter()
            _, info = codec.decode_with_info(data)
            end = time.perf_counter()
            position_bits = (info.payload_bytes - conn) * 8 / mesh.n_vertices
            zlib_bytes, lzma_bytes = _stdlib_sizes(mesh, bits)
            draco = _draco_bytes(mesh, bits)
            print(
                f"| {name:30s} | {mesh.n_vertices:5d} | {mesh.n_faces:5d} | {bits:2d} "
                f"| {len(data):6d} | {conn * 8 / mesh.n_faces:8.2f} | {position_bits:7.1f} "
                f"| {position_bits / (3 * bits):.2f} | {zlib_bytes:6d} | {lzma_bytes:6d} "
                f"| {draco if draco is not None else '-':>6} | {1e3 * (middle - start):6.0f} "
                f"| {1e3 * (end - middle):6.0f} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
