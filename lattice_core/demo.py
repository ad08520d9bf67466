"""The built-in demo: a mandible-like Lattice model, rounded, tessellated and rendered.

:func:`demo_model` builds the model in code, so the demo needs no data files: an 8-sided tube
swept along a U-shaped arch that rises into two rami, closed by polygon caps (a pentagon pair at
one condyle, a triangle + pentagon + quad at the other). The crest of the arch is a crease
(edge weight 0) and the cap rims are half-sharp (0.5). :func:`run` writes a PLY tessellation and
an offscreen PNG render.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from lattice_core.mesh import LatticeMesh

# Half of the arch centre line in mm (x lateral, y anterior, z up), chin first; mirrored in x.
_ARCH_HALF = np.array(
    [
        [0.0, 50.0, 0.0],
        [22.0, 42.0, 0.0],
        [38.0, 20.0, 0.0],
        [45.0, -5.0, 2.0],
        [47.0, -22.0, 9.0],  # gonial angle
        [46.0, -27.0, 26.0],
        [44.0, -30.0, 46.0],  # condyle
    ]
)
_SIDES = 8
_RINGS = 23
_HALF_WIDTH, _HALF_HEIGHT = 6.0, 10.0
_CREST_MAX_Z = 4.0


def demo_model() -> LatticeMesh:
    """The demo mandible: a closed genus-0 LatticeMesh of 184 vertices and 181 faces.

    Faces: 177 quads, 3 pentagons, 1 triangle; about 106 x 103 x 62 mm, mirror-symmetric in
    x. Edge weights: 0 along the crest of the arch, 0.5 around the two cap rims, 1 elsewhere;
    vertex weights 1.
    """
    centre = _centre_line(_RINGS)
    _, normal, binormal = _frames(centre)
    angle = np.arange(_SIDES) * (2 * np.pi / _SIDES)
    # Ring corner j sits at angle j counter-clockwise about the tangent; corner 0 follows the
    # frame normal, which points up along the body of the arch.
    # The section is tallest at the chin and in the rami, slimmer along the body.
    along = np.linspace(-1.0, 1.0, _RINGS)[:, None, None]
    height = _HALF_HEIGHT * (1.0 + 0.25 * np.cos(np.pi * along) ** 2 + 0.45 * along**8)
    offset = (
        height * np.cos(angle)[None, :, None] * normal[:, None, :]
        + _HALF_WIDTH * np.sin(angle)[None, :, None] * binormal[:, None, :]
    )
    vertices = (centre[:, None, :] + offset).reshape(-1, 3)

    ring = np.arange(_RINGS - 1)[:, None] * _SIDES
    j = np.arange(_SIDES)[None, :]
    jn = (j + 1) % _SIDES
    # Corner order (i, j) -> (i, j+1) -> (i+1, j+1) -> (i+1, j) makes normals point outwards.
    quads = np.stack([ring + j, ring + jn, ring + _SIDES + jn, ring + _SIDES + j], axis=-1).reshape(
        -1, 4
    )
    faces: list[list[int]] = quads.tolist()
    first = list(range(_SIDES))[::-1]  # the start cap looks along -tangent
    faces += [first[:5], [*first[4:], first[0]]]
    last = [(_RINGS - 1) * _SIDES + k for k in range(_SIDES)]
    faces += [last[0:3], last[2:7], [last[6], last[7], last[0], last[2]]]

    # The crest runs along corner 0 where the arch is low (the body, not the rami).
    body = np.flatnonzero((centre[:-1, 2] < _CREST_MAX_Z) & (centre[1:, 2] < _CREST_MAX_Z))
    crest = {(int(i) * _SIDES, (int(i) + 1) * _SIDES): 0.0 for i in body}
    rims = {(r[k], r[(k + 1) % _SIDES]): 0.5 for r in (first[::-1], last) for k in range(_SIDES)}
    return LatticeMesh(vertices, faces, edge_weights={**crest, **rims})


def _centre_line(count: int) -> np.ndarray:
    """``count`` points evenly spaced by arc length along the mirrored arch spline."""
    points = np.concatenate([_ARCH_HALF[:0:-1] * [-1.0, 1.0, 1.0], _ARCH_HALF])
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    spline = CubicSpline(chord, points)
    fine = np.linspace(0.0, chord[-1], 2001)
    dense = spline(fine)
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    return spline(np.interp(np.linspace(0.0, length[-1], count), length, fine))


def _frames(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation-minimising frames (tangent, normal, binormal) along a polyline; the normal is
    +z (projected) at the middle point and parallel-transported towards both ends."""
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.empty_like(centre)
    mid = len(centre) // 2
    up = np.array([0.0, 0.0, 1.0])
    normal[mid] = up - tangent[mid] * (up @ tangent[mid])
    normal[mid] /= np.linalg.norm(normal[mid])
    # A short sequential loop over the rings (transport depends on the previous ring).
    order = [*range(mid + 1, len(centre)), *range(mid - 1, -1, -1)]
    for i in order:
        prev = normal[i - 1] if i > mid else normal[i + 1]
        n = prev - tangent[i] * (prev @ tangent[i])
        normal[i] = n / np.linalg.norm(n)
    binormal = np.cross(tangent, normal)
    return tangent, normal, binormal


@dataclass(frozen=True)
class DemoResult:
    """Files written by :func:`run` and the size of the tessellation."""

    ply: Path
    png: Path
    triangles: int


def run(out_dir: str | os.PathLike = "out/demo", n: int = 8) -> DemoResult:
    """Round the demo model, tessellate it at level ``n`` and write ``jaw.ply`` and ``jaw.png``
    into ``out_dir`` (created if missing); prints where they are.
    """
    from lattice_core import round_mesh
    from lattice_core.io import write_triangles

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mesh = demo_model()
    tri = round_mesh(mesh).tessellate(n)
    ply = write_triangles(tri, out / "jaw.ply")
    png = render_png(tri, mesh, out / "jaw.png")
    print(f"demo model: {mesh!r}")
    print(f"tessellation (n={n}): {len(tri.faces)} triangles, {len(tri.vertices)} vertices")
    print(f"wrote {ply}")
    print(f"wrote {png}")
    return DemoResult(ply=ply, png=png, triangles=len(tri.faces))


def render_png(
    tri, control: LatticeMesh | None, path: str | os.PathLike, size: tuple[int, int] = (1024, 768)
) -> Path:
    """Render a triangle mesh (and, if given, the control mesh as a wireframe) offscreen to PNG.

    ``tri`` is a :class:`~lattice_core.TriangleMesh` (its crease-split render arrays are used) or
    anything with (N, 3) ``vertices``, (T, 3) ``faces`` and optionally (N, 3) ``normals``.
    """
    # EGL renders without a display; set before VTK creates its first render window.
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    if hasattr(tri, "render_arrays"):
        # Vertices split along creases, so the shading shows the normal jump there.
        vertices, normals, faces = tri.render_arrays()
    else:
        vertices, normals, faces = tri.vertices, getattr(tri, "normals", None), tri.faces
    faces = np.asarray(faces, dtype=np.int64)
    surface = pv.PolyData(
        np.asarray(vertices), np.hstack([np.full((len(faces), 1), 3), faces]).ravel()
    )
    if normals is not None:
        surface.point_data["Normals"] = np.asarray(normals)
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    try:
        plotter.set_background("white")
        plotter.add_mesh(
            surface, color="#e8dcc4", smooth_shading=True, specular=0.3, specular_power=20
        )
        if control is not None:
            cells = np.concatenate([np.r_[len(f), f] for f in control.faces])
            cage = pv.PolyData(np.asarray(control.vertices), cells)
            plotter.add_mesh(cage, style="wireframe", color="#2a6f97", line_width=1.5)
        plotter.view_vector((0.55, 1.0, 0.8), viewup=(0.0, 0.0, 1.0))
        plotter.reset_camera()
        plotter.camera.zoom(1.3)
        path = Path(path)
        plotter.screenshot(str(path))
    finally:
        plotter.close()
    return path
