"""Named test shapes, generated in code, tagged by topology class (:data:`CLOSED`, :data:`OPEN`)."""

from __future__ import annotations

import numpy as np

from lattice_core import LatticeMesh


def cube(size: float = 2.0) -> LatticeMesh:
    h = size / 2
    v = np.array([[x, y, z] for z in (-h, h) for y in (-h, h) for x in (-h, h)], dtype=float)
    f = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [1, 3, 7, 5], [3, 2, 6, 7], [2, 0, 4, 6]]
    return LatticeMesh(v, f)


def tetrahedron() -> LatticeMesh:
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    return LatticeMesh(v, [[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])


def octahedron() -> LatticeMesh:
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    f = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    return LatticeMesh(v, f)


def icosahedron() -> LatticeMesh:
    p = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0],
            [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
            [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1],
        ],
        dtype=float,
    )  # fmt: skip
    f = [
        [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
        [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
        [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
    ]  # fmt: skip
    return LatticeMesh(v, f)


def prism(n: int = 5, height: float = 1.5) -> LatticeMesh:
    """n-gonal prism: two n-gon caps and n quads."""
    t = 2 * np.pi * np.arange(n) / n
    ring = np.stack([np.cos(t), np.sin(t)], axis=1)
    v = np.concatenate([np.c_[ring, np.full(n, -height / 2)], np.c_[ring, np.full(n, height / 2)]])
    faces = [list(range(n))[::-1], list(range(n, 2 * n))]
    faces += [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    return LatticeMesh(v, faces)


def bipyramid(n: int) -> LatticeMesh:
    t = 2 * np.pi * np.arange(n) / n
    v = np.concatenate([np.stack([np.cos(t), np.sin(t), np.zeros(n)], 1), [[0, 0, 1], [0, 0, -1]]])
    top, bottom = n, n + 1
    faces = [[i, (i + 1) % n, top] for i in range(n)] + [[(i + 1) % n, i, bottom] for i in range(n)]
    return LatticeMesh(v, faces)


def torus(nu: int = 8, nv: int = 6, r_major: float = 2.0, r_minor: float = 0.7) -> LatticeMesh:
    """All-quad torus: every vertex valence 4 (the regular case)."""
    a = 2 * np.pi * np.arange(nu) / nu
    b = 2 * np.pi * np.arange(nv) / nv
    A, B = np.meshgrid(a, b, indexing="ij")
    x = (r_major + r_minor * np.cos(B)) * np.cos(A)
    y = (r_major + r_minor * np.cos(B)) * np.sin(A)
    z = r_minor * np.sin(B)
    v = np.stack([x, y, z], -1).reshape(-1, 3)

    def idx(i, j):
        return (i % nu) * nv + (j % nv)

    faces = [
        [idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)]
        for i in range(nu)
        for j in range(nv)
    ]
    return LatticeMesh(v, faces)


def torus_triangles(nu: int = 8, nv: int = 6) -> LatticeMesh:
    """Torus with every other quad split into two triangles (mixed face sizes)."""
    quads = torus(nu, nv)
    faces = []
    for k, f in enumerate(quads.faces):
        f = f.tolist()
        if k % 2:
            faces += [[f[0], f[1], f[2]], [f[0], f[2], f[3]]]
        else:
            faces.append(f)
    return LatticeMesh(quads.vertices, faces)


def open_grid(nx: int = 7, ny: int = 6) -> LatticeMesh:
    """Open quad grid of nx x ny vertices with a gentle height field."""
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    z = 0.3 * np.sin(x * 0.9) * np.cos(y * 0.7)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    faces = [
        [i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1]
        for i in range(nx - 1)
        for j in range(ny - 1)
    ]
    return LatticeMesh(v, faces)


def open_box() -> LatticeMesh:
    """Cube without its top face."""
    c = cube()
    faces = [f.tolist() for f in c.faces if not np.all(c.vertices[f][:, 2] > 0)]
    return LatticeMesh(c.vertices, faces)


def icosahedron_with_hole() -> LatticeMesh:
    """Icosahedron with the five faces around one vertex removed (a pentagonal hole)."""
    ico = icosahedron()
    keep = [f.tolist() for f in ico.faces if 0 not in f]
    used = sorted({i for f in keep for i in f})
    remap = {old: new for new, old in enumerate(used)}
    return LatticeMesh(ico.vertices[used], [[remap[i] for i in f] for f in keep])


def icosphere(subdivisions: int = 1) -> LatticeMesh:
    ico = icosahedron()
    v = list(ico.vertices / np.linalg.norm(ico.vertices, axis=1, keepdims=True))
    faces = [f.tolist() for f in ico.faces]
    for _ in range(subdivisions):
        mid: dict[tuple[int, int], int] = {}

        def midpoint(a, b, mid=mid):
            key = (min(a, b), max(a, b))
            if key not in mid:
                p = (v[a] + v[b]) / 2
                v.append(p / np.linalg.norm(p))
                mid[key] = len(v) - 1
            return mid[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return LatticeMesh(np.array(v), faces)


def jittered(mesh: LatticeMesh, amount: float = 0.08, seed: int = 7) -> LatticeMesh:
    rng = np.random.default_rng(seed)
    scale = amount * mesh.diagonal / np.sqrt(3)
    return mesh.with_vertices(mesh.vertices + rng.uniform(-scale, scale, mesh.vertices.shape))


def mixed_polygons() -> LatticeMesh:
    """Open patch of triangles, quads and a pentagon (face sizes 3, 4, 5)."""
    v = np.array(
        [[0, 0, 0], [1, 0, 0.1], [2, 0, 0], [2, 1, 0.2], [1, 1, 0.3], [0, 1, 0.1], [0.5, 1.8, 0.2],
         [1.5, 1.8, 0.4], [1, 2.5, 0.2], [2.6, 2.0, 0.1]],
        dtype=float,
    )  # fmt: skip
    faces = [[0, 1, 4, 5], [1, 2, 3, 4], [5, 4, 6], [4, 3, 7], [4, 7, 8, 6], [3, 9, 7]]
    return LatticeMesh(v, faces)


def two_components() -> LatticeMesh:
    """A cube and a tetrahedron beside it: two closed components."""
    box, tet = cube(), tetrahedron()
    v = np.concatenate([box.vertices, tet.vertices + 5.0])
    faces = [f.tolist() for f in box.faces] + [(f + box.n_vertices).tolist() for f in tet.faces]
    return LatticeMesh(v, faces)


CLOSED = {
    "cube": cube,
    "tetrahedron": tetrahedron,
    "octahedron": octahedron,
    "icosahedron": icosahedron,
    "pentagonal_prism": lambda: prism(5),
    "hexagonal_bipyramid": lambda: bipyramid(6),
    "decagonal_bipyramid": lambda: bipyramid(10),
    "jittered_icosphere": lambda: jittered(icosphere(1), 0.05),
    "torus_triangles": torus_triangles,
    "jittered_cube": lambda: jittered(cube()),
    "torus": lambda: jittered(torus(), 0.03),
}
OPEN = {
    "open_box": open_box,
    "open_grid_5x5": lambda: open_grid(5, 5),
    "icosahedron_with_hole": icosahedron_with_hole,
    "open_grid_7x6": lambda: open_grid(7, 6),
}
ALL = {**CLOSED, **OPEN}
