"""Closed surface from a stack of slice contours: tiling between adjacent slices, with caps.

In the spirit of NUAGES (Geiger 1993) and the branching rules of Christiansen & Sederberg
(1978): the surface is built slab by slab between adjacent slices and every contour vertex is a
mesh vertex, so neighbouring slabs share their contour edges and the result is watertight.

For each pair of adjacent slices:

1. Loops correspond when their regions overlap (a region is a loop's inside minus the insides of
   the loops it directly holds). Outer loops match outer loops; inner loops (holes) match inner
   loops whose enclosing outer loops matched. Correspondence groups are the connected parts of
   this overlap graph, so branching (one loop to several) is a group.
2. Each side of a group becomes one loop: several loops are joined by bridges (closest point
   pairs, a minimum spanning tree) walked in both directions, as in Christiansen & Sederberg.
3. The two loops are tiled as a triangle strip by merging their normalised arc-length
   parameters, after aligning the start points by the cyclic shift that best matches their
   centred shapes.
4. A loop with no partner on one side ends there: it is extruded half way to the neighbouring
   slice (half a voxel for volume contours, as a voxel's extent) and capped flat by an ear-cut
   triangulation of its region (holes included), so caps use only contour vertices.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from lattice_core.volume.contours import ContourSlice, ContourStack, inside_polygon
from lattice_core.volume.data import Progress, VolumeError, report
from lattice_core.volume.surface import signed_volume

_ALIGN_SAMPLES = 64
# Probe points per side when testing whether two loop regions overlap.
_OVERLAP_GRID = 24


class _Builder:
    """Accumulates (u, v, w) vertices and triangles; tracks bridge endpoints per slice."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.count = 0
        self.faces: list[np.ndarray] = []
        self.bridged: dict[int, set[int]] = {}

    def add_loop(self, uv: np.ndarray, w: float) -> np.ndarray:
        ids = np.arange(self.count, self.count + len(uv))
        self.points.append(np.column_stack([uv, np.full(len(uv), w)]))
        self.count += len(uv)
        return ids

    def all_points(self) -> np.ndarray:
        if len(self.points) > 1:
            self.points = [np.concatenate(self.points)]
        return self.points[0]


def tile_contour_stack(
    stack: ContourStack, *, progress: Progress | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Watertight triangle surface through every loop of ``stack``.

    Returns ``(vertices, faces)``: (V, 3) float64 world mm and (F, 3) int64 triangles wound
    outward (closed, consistently oriented; several components when the stack holds several
    objects). The ends extend half way to the neighbouring slice (0.5 index steps for a single
    slice).

    Raises:
        VolumeError when the stack is empty or a cap cannot be triangulated.
    """
    if not stack.slices:
        raise VolumeError("contour stack has no slices")
    builder = _Builder()
    slices = stack.slices
    ids = [[builder.add_loop(loop, s.position) for loop in s.loops] for s in slices]
    positions = np.array([s.position for s in slices])
    gaps = np.diff(positions)
    for n in range(len(slices)):
        report(progress, "tile contours", n / len(slices))
        if n + 1 < len(slices):
            ended_below, started_above = _tile_pair(builder, slices, ids, n)
        else:
            ended_below, started_above = list(range(len(slices[n].loops))), []
        up = 0.5 * (gaps[n] if n < len(gaps) else (gaps[-1] if len(gaps) else 1.0))
        _cap(builder, slices[n], ids[n], ended_below, +1, up)
        if n + 1 < len(slices):
            down = 0.5 * gaps[n]
            _cap(builder, slices[n + 1], ids[n + 1], started_above, -1, down)
    first = slices[0]
    down = 0.5 * (gaps[0] if len(gaps) else 1.0)
    _cap(builder, first, ids[0], list(range(len(first.loops))), -1, down)
    report(progress, "tile contours", 1.0)

    uvw = builder.all_points()
    faces = np.concatenate(builder.faces).astype(np.int64)
    vertices = stack.to_world(uvw[:, :2], uvw[:, 2])
    if signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces


# -- correspondence --------------------------------------------------------------------------
def _children(s: ContourSlice) -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in s.loops]
    for n, p in enumerate(s.parent):
        if p >= 0:
            kids[p].append(n)
    return kids


def _in_region(points: np.ndarray, s: ContourSlice, kids: list[list[int]], n: int) -> np.ndarray:
    inside = inside_polygon(points, s.loops[n])
    for c in kids[n]:
        if inside.any():
            inside &= ~inside_polygon(points, s.loops[c])
    return inside


def _overlap(a: ContourSlice, ka, i: int, b: ContourSlice, kb, j: int) -> bool:
    """Whether the regions of loop i of ``a`` and loop j of ``b`` overlap (in projection)."""
    p, q = a.loops[i], b.loops[j]
    lo = np.maximum(p.min(axis=0), q.min(axis=0))
    hi = np.minimum(p.max(axis=0), q.max(axis=0))
    if (hi <= lo).any():
        return False
    # Probe a grid over the common bounding box: vertices alone miss near-identical loops.
    axes = [np.linspace(lo[d], hi[d], _OVERLAP_GRID + 2)[1:-1] for d in range(2)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    probe = np.concatenate([grid, p, q])
    return bool((_in_region(probe, a, ka, i) & _in_region(probe, b, kb, j)).any())


class _Union:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, x: int) -> int:
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def join(self, x: int, y: int) -> None:
        self.parent[self.find(x)] = self.find(y)


def _tile_pair(builder: _Builder, slices, ids, n: int) -> tuple[list[int], list[int]]:
    """Tile slices n and n+1; returns loops of n with no partner above, of n+1 with none below."""
    a, b = slices[n], slices[n + 1]
    ka, kb = _children(a), _children(b)
    na = len(a.loops)
    union = _Union(na + len(b.loops))
    linked = np.zeros(na + len(b.loops), dtype=bool)
    for outer_pass in (True, False):
        for i in range(na):
            if a.outer[i] != outer_pass:
                continue
            for j in range(len(b.loops)):
                if b.outer[j] != outer_pass:
                    continue
                # Holes correspond only inside corresponding outer loops.
                if not outer_pass and union.find(a.parent[i]) != union.find(na + b.parent[j]):
                    continue
                if _overlap(a, ka, i, b, kb, j):
                    union.join(i, na + j)
                    linked[i] = linked[na + j] = True
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for x in range(len(linked)):
        if linked[x]:
            side = groups.setdefault(union.find(x), ([], []))
            (side[0] if x < na else side[1]).append(x if x < na else x - na)
    for lower, upper in groups.values():
        p = _composite(builder, a, ids[n], lower, n)
        q = _composite(builder, b, ids[n + 1], upper, n + 1)
        _tile(builder, p, q)
    ended = [i for i in range(na) if not linked[i]]
    started = [j for j in range(len(b.loops)) if not linked[na + j]]
    return ended, started


# -- composite loops -------------------------------------------------------------------------
def _composite(builder: _Builder, s: ContourSlice, ids, members: list[int], slot: int):
    """One cyclic vertex sequence for several loops of a slice, joined by two-way bridges."""
    if len(members) == 1:
        return ids[members[0]]
    used = builder.bridged.setdefault(slot, set())
    areas = [abs(_area(s.loops[m])) for m in members]
    root = members[int(np.argmax(areas))]
    tree = [root]
    rest = [m for m in members if m != root]
    bridges: dict[int, list[tuple[int, int, int]]] = {m: [] for m in members}
    while rest:
        best = None
        for t in tree:
            free_t = _free(ids[t], used)
            kd = cKDTree(s.loops[t][free_t])
            for r in rest:
                free_r = _free(ids[r], used)
                dist, near = kd.query(s.loops[r][free_r])
                k = int(np.argmin(dist))
                if best is None or dist[k] < best[0]:
                    best = (dist[k], t, int(free_t[near[k]]), r, int(free_r[k]))
        assert best is not None  # tree and rest are non-empty, and every loop has free points
        _, t, pt, r, pr = best
        bridges[t].append((pt, r, pr))
        used.update((int(ids[t][pt]), int(ids[r][pr])))
        tree.append(r)
        rest.remove(r)
    sequence: list[int] = []
    _walk(root, 0, ids, s, bridges, sequence)
    return np.array(sequence, dtype=np.int64)


def _free(loop_ids: np.ndarray, used: set[int]) -> np.ndarray:
    """Indices of loop vertices not yet a bridge end (keeps the two slabs' bridges apart)."""
    free = np.flatnonzero(~np.isin(loop_ids, list(used))) if used else np.arange(len(loop_ids))
    if not len(free):
        raise VolumeError("contours too small to join: every vertex is already a bridge end")
    return free


def _walk(loop: int, start: int, ids, s: ContourSlice, bridges, out: list[int]) -> None:
    """Emit ``loop`` from ``start`` once around, detouring through each bridged child loop
    (out over the bridge, around the child back to its entry point, and back over the bridge)."""
    n = len(s.loops[loop])
    detours = {pt: (child, pc) for pt, child, pc in bridges[loop]}
    for step in range(n):
        k = (start + step) % n
        out.append(int(ids[loop][k]))
        if k in detours:
            child, pc = detours[k]
            _walk(child, pc, ids, s, bridges, out)
            out.append(int(ids[child][pc]))
            out.append(int(ids[loop][k]))


# -- strip tiling ----------------------------------------------------------------------------
def _tile(builder: _Builder, lower: np.ndarray, upper: np.ndarray) -> None:
    """Triangle strip between a lower and an upper cyclic sequence of the same orientation.

    The strip is a monotone path over (lower index i, upper index j); each step adds one
    triangle, and each path vertex is a "spoke" edge between lower[i] and upper[j]. Bridged
    (composite) sequences repeat vertices; then a step that would repeat a spoke takes the other
    side instead, so every edge keeps exactly two triangles.
    """
    points = builder.all_points()
    p_uv, q_uv = points[lower, :2], points[upper, :2]
    tp, tq = _arc_parameter(p_uv), _arc_parameter(q_uv)
    shift = _best_shift(p_uv, tp, q_uv, tq)
    start = int(np.argmin(np.abs(((tq - shift) + 0.5) % 1.0 - 0.5)))
    upper = np.roll(upper, -start)
    tq = _arc_parameter(np.roll(q_uv, -start, axis=0))
    n, m = len(lower), len(upper)
    next_p, next_q = np.r_[tp[1:], 1.0], np.r_[tq[1:], 1.0]
    if len(np.unique(lower)) == n and len(np.unique(upper)) == m:
        order = np.argsort(np.concatenate([next_p, next_q]), kind="stable")
        is_p = order < n
    else:
        is_p = _checked_path(lower, upper, next_p, next_q)
    i: np.ndarray = np.cumsum(is_p) - is_p
    j: np.ndarray = np.cumsum(~is_p) - ~is_p
    pi, pn = lower[i % n], lower[(i + 1) % n]
    qj, qn = upper[j % m], upper[(j + 1) % m]
    tri = np.where(is_p[:, None], np.column_stack([pi, pn, qj]), np.column_stack([pi, qn, qj]))
    builder.faces.append(tri)


def _checked_path(lower, upper, next_p, next_q) -> np.ndarray:
    """Monotone strip path that never repeats a (lower id, upper id) spoke before the end."""
    n, m = len(lower), len(upper)
    spokes = {(int(lower[0]), int(upper[0]))}
    steps = np.empty(n + m, dtype=bool)
    i = j = 0
    for step in range(n + m):
        prefer_p = j == m or (i < n and next_p[i] <= next_q[j])
        choices = (True, False) if prefer_p else (False, True)
        for take_p in choices:
            ni, nj = (i + 1, j) if take_p else (i, j + 1)
            if ni > n or nj > m:
                continue
            spoke = (int(lower[ni % n]), int(upper[nj % m]))
            if (ni, nj) == (n, m) or spoke not in spokes:
                break
        else:
            raise VolumeError("cannot tile a branching contour: its bridge is too short")
        spokes.add(spoke)
        steps[step] = take_p
        i, j = ni, nj
    return steps


def _arc_parameter(uv: np.ndarray) -> np.ndarray:
    """(n,) cumulative arc length from vertex 0, as a fraction of the closed length."""
    seg = np.linalg.norm(np.diff(np.vstack([uv, uv[:1]]), axis=0), axis=1)
    total = seg.sum()
    return np.r_[0.0, np.cumsum(seg)[:-1]] / (total if total > 0 else 1.0)


def _sample(uv: np.ndarray, t: np.ndarray, at: np.ndarray) -> np.ndarray:
    closed = np.vstack([uv, uv[:1]])
    tt = np.r_[t, 1.0]
    return np.column_stack([np.interp(at, tt, closed[:, 0]), np.interp(at, tt, closed[:, 1])])


def _best_shift(p_uv, tp, q_uv, tq) -> float:
    """Arc-length offset on the upper loop that best matches the lower loop's samples."""
    at = np.arange(_ALIGN_SAMPLES) / _ALIGN_SAMPLES
    p = _sample(p_uv, tp, at)
    q = _sample(q_uv, tq, at)
    p -= p.mean(axis=0)
    q -= q.mean(axis=0)
    shifts = np.arange(_ALIGN_SAMPLES)
    rolled = q[(np.arange(_ALIGN_SAMPLES)[None, :] + shifts[:, None]) % _ALIGN_SAMPLES]
    cost = ((rolled - p[None]) ** 2).sum(axis=(1, 2))
    return float(shifts[int(np.argmin(cost))] / _ALIGN_SAMPLES)


# -- caps ------------------------------------------------------------------------------------
def _cap(builder: _Builder, s: ContourSlice, ids, ended: list[int], direction: int, extent: float):
    """Close loops of ``s`` that have no partner in ``direction`` (+1 up, -1 down)."""
    ended_set = set(ended)
    kids = _children(s)
    for n in ended:
        parent = s.parent[n]
        if not s.outer[n] and parent in ended_set:
            continue  # a hole of an ending outer loop: part of that loop's cap
        rings = [n] + ([c for c in kids[n] if c in ended_set] if s.outer[n] else [])
        w = s.position + direction * extent
        copies = []
        for ring in rings:
            copy = builder.add_loop(s.loops[ring], w)
            lower, upper = (ids[ring], copy) if direction > 0 else (copy, ids[ring])
            _tile(builder, lower, upper)
            copies.append(copy)
        uv = np.concatenate([s.loops[r] for r in rings])
        ends = np.cumsum([len(s.loops[r]) for r in rings]).astype(np.uint32)
        tri = _earcut(uv, ends, s.position)
        a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
            c[:, 0] - a[:, 0]
        )
        # Earcut winds all triangles alike (the sum tells which way; slivers may read 0). The cap
        # faces away from the material: along ``direction`` over an outer region, against it
        # over a hole (whose cavity lies on the cap's material-free side).
        want_ccw = (direction > 0) == s.outer[n]
        if (cross.sum() > 0) != want_ccw:
            tri = tri[:, ::-1]
        builder.faces.append(np.concatenate(copies)[tri])


def _earcut(uv: np.ndarray, ends: np.ndarray, position: float) -> np.ndarray:
    """Triangles of the region bounded by ``uv`` rings (outer first) using every vertex.

    Earcut drops exactly collinear and coincident vertices (marching-squares loops have many),
    which would leave T-junctions; a tiny seeded jitter keeps every vertex, and the triangle
    count (vertices + 2 holes - 2) proves that all were used.
    """
    import mapbox_earcut

    expected = len(uv) + 2 * (len(ends) - 1) - 2
    size = float(np.ptp(uv, axis=0).max()) or 1.0
    rng = np.random.default_rng(len(uv))
    for scale in (0.0, 1e-7, 1e-5):
        probe = uv + rng.uniform(-scale * size, scale * size, uv.shape) if scale else uv
        tri = mapbox_earcut.triangulate_float64(probe, ends).reshape(-1, 3).astype(np.int64)
        if len(tri) == expected:
            return tri
    raise VolumeError(
        f"cannot cap the contour at index {position:.2f}: its region did not triangulate "
        f"({len(tri)} of {expected} triangles)"
    )


def _area(loop: np.ndarray) -> float:
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
