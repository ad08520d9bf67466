"""Write the frozen .lat v1 golden vectors into tests/golden/v1/ (run once; output is committed).

Each case NAME gets NAME.lat and NAME.json. The JSON holds the encoder input (floats as hex so
they are exact), the encode options, and the decoded result every decoder must reproduce
exactly (vertices, faces, weights, edges in LatticeMesh.edges order, units, metadata, bits).

    .venv/bin/python tests/golden/make_golden.py [--force]

Without --force it refuses to overwrite existing files: a format change needs a new version
folder (v2/), never rewritten v1 vectors.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from lattice_core import LatticeMesh, codec
from lattice_testkit import shapes
from lattice_testkit.shapes import mixed_polygons, two_components

OUT = Path(__file__).resolve().parent / "v1"


def _creased(mesh: LatticeMesh, every: int, value: float = 0.0) -> LatticeMesh:
    weights = np.ones(mesh.n_edges)
    weights[::every] = value
    return mesh.with_weights(edge_weights=weights)


def cases() -> dict[str, tuple[LatticeMesh, dict]]:
    weighted_mix = mixed_polygons().with_weights(
        vertex_weights=[1, 1, 0.5, 1, 0, 1, 1, 0.75, 1, 0.3],
        edge_weights={(0, 1): 0.0, (4, 7): 0.25, (3, 9): 0.0},
    )
    grid = shapes.open_grid(4, 3)
    grid = grid.with_weights(
        vertex_weights=np.linspace(0.2, 1.0, grid.n_vertices), edge_weights={(0, 1): 0.5}
    )
    return {
        "cube_default": (shapes.cube(), {}),
        "tetrahedron_lossless_metadata": (
            shapes.tetrahedron(),
            {"lossless": True, "metadata": {"name": "tetra", "count": -42, "scale": 0.5}},
        ),
        "mixed_polygons_weights_q10": (
            weighted_mix,
            {"position_bits": 10, "metadata": {"structure": "mandible"}},
        ),
        "torus_creases_q8_canonical": (
            codec.canonical_order(_creased(shapes.torus(6, 4), 5)),
            {"position_bits": 8},
        ),
        "open_grid_lossless_weights": (grid, {"lossless": True, "units": "cm"}),
        "two_components_q16": (two_components(), {"position_bits": 16, "units": "m"}),
        "icosahedron_hole_tolerance": (
            shapes.icosahedron_with_hole(),
            {"tolerance": 1e-3, "reorder": True},
        ),
    }


def _hex(values) -> list:
    return [float(x).hex() for x in values]


def describe(name: str, mesh: LatticeMesh, options: dict) -> dict:
    data = codec.encode(mesh, **options)
    decoded, info = codec.decode_with_info(data)
    changed = np.flatnonzero(mesh.edge_weights != 1)
    return {
        "name": name,
        "bytes": len(data),
        "options": options,
        "input": {
            "vertices": [_hex(row) for row in mesh.vertices],
            "faces": [f.tolist() for f in mesh.faces],
            "vertex_weights": _hex(mesh.vertex_weights),
            "edge_weights": [
                [mesh.edges[e].tolist(), float(mesh.edge_weights[e]).hex()] for e in changed
            ],
        },
        "decoded": {
            "vertices": decoded.vertices.tolist(),
            "faces": [f.tolist() for f in decoded.faces],
            "vertex_weights": decoded.vertex_weights.tolist(),
            "edges": decoded.edges.tolist(),
            "edge_weights": decoded.edge_weights.tolist(),
            "units": info.units,
            "metadata": info.metadata,
            "position_bits": info.position_bits,
            "lossless": info.lossless,
            "bounding_box": info.bounding_box.tolist(),
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--force", action="store_true", help="overwrite existing vectors")
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for name, (mesh, options) in cases().items():
        lat, meta = OUT / f"{name}.lat", OUT / f"{name}.json"
        if (lat.exists() or meta.exists()) and not args.force:
            print(f"{lat} exists; golden vectors are frozen (use --force only before release)")
            return 1
        description = describe(name, mesh, options)
        lat.write_bytes(codec.encode(mesh, **options))
        meta.write_text(json.dumps(description, indent=1) + "\n")
        print(f"wrote {lat.name}: {description['bytes']} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
