"""Reference Doo-Sabin subdivision, written independently of lattice_core.rounding.

Plain Doo-Sabin on a polygon mesh: one new point per face corner, F-faces for every face,
E-faces for interior edges, V-faces for interior vertices. Used to check the rounding stencil's
first level and the Gregory surface against the true limit (face centroids of a refined mesh are
exact limit points; their Fourier tangents span the exact limit tangent plane).
"""

from __future__ import annotations

from collections import Counter

import numpy as np


def _alpha(n: int) -> np.ndarray:
    k = np.arange(n)
    a = (3 + 2 * np.cos(2 * np.pi * k / n)) / (4 * n)
    a[0] = 0.25 + 5 / (4 * n)
    return a


def subdivide(vertices: np.ndarray, faces: list[list[int]]) -> tuple[np.ndarray, list[list[int]]]:
    """One plain Doo-Sabin step."""
    points: list[np.ndarray] = []
    corner: dict[tuple[int, int], int] = {}  # (face, vertex) -> new point
    for f, face in enumerate(faces):
        n = len(face)
        a = _alpha(n)
        x = vertices[face]
        for i, v in enumerate(face):
            corner[(f, v)] = len(points)
            points.append(np.roll(a, i) @ x)
    new_faces = [[corner[(f, v)] for v in face] for f, face in enumerate(faces)]
    directed: dict[tuple[int, int], int] = {}
    for f, face in enumerate(faces):
        for i, u in enumerate(face):
            directed[(u, face[(i + 1) % len(face)])] = f
    for (u, w), f in directed.items():
        g = directed.get((w, u))
        if g is not None and u < w:
            new_faces.append([corner[(f, w)], corner[(f, u)], corner[(g, u)], corner[(g, w)]])
    # V-faces: walk ccw around interior vertices (successor crosses the incoming edge).
    incoming: dict[int, list[int]] = {}
    for f, face in enumerate(faces):
        for v in face:
            incoming.setdefault(v, []).append(f)
    for v, around in incoming.items():
        start = around[0]
        fan: list[int] = []
        at: int | None = start
        while at is not None:
            fan.append(at)
            face = faces[at]
            prev = face[face.index(v) - 1]
            at = directed.get((v, prev))
            if at == start:
                break
        if at == start:
            new_faces.append([corner[(g, v)] for g in fan])
    return np.array(points), new_faces


def face_centroids_and_normals(vertices: np.ndarray, faces: list[list[int]]):
    """Exact limit points (centroids) and Fourier normals of every face."""
    cen, nrm = [], []
    for face in faces:
        y = vertices[face]
        k = len(face)
        t = 2 * np.pi * np.arange(k) / k
        cen.append(y.mean(axis=0))
        nrm.append(np.cross(np.cos(t) @ y, np.sin(t) @ y))
    normals = np.array(nrm)
    return np.array(cen), normals / np.linalg.norm(normals, axis=1, keepdims=True)


def interior_limit_samples(vertices: np.ndarray, faces: list[list[int]], levels: int):
    """Exact limit points and normals after ``levels`` more plain steps: the centroids of the
    refined faces that touch no boundary (next to a boundary the ghost ring rules)."""
    for _ in range(levels):
        vertices, faces = subdivide(vertices, faces)
    edges = Counter(tuple(sorted(e)) for f in faces for e in zip(f, f[1:] + f[:1], strict=True))
    boundary = {v for e, c in edges.items() if c == 1 for v in e}
    inner = [f for f in faces if not boundary.intersection(f)]
    return face_centroids_and_normals(vertices, inner)
