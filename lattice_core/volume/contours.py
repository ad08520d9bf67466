"""Closed contours per slice: automatic (marching squares) or from clicked character points.

A :class:`ContourStack` holds, for slices along one index axis of a volume, closed loops in the
slice's in-plane index coordinates ``(u, v)`` (the two other index axes, in increasing order).
Loops are classified by nesting: even depth = outer boundary, odd depth = inner boundary (a hole);
outer loops run counter-clockwise in (u, v) and inner loops clockwise, so material is always on
the left. :func:`lattice_core.volume.tiling.tile_contour_stack` turns a stack into a surface.

Character-point JSON (``space`` and ``axis`` optional)::

    {"space": "world",   // "world": points in mm (default); "index": continuous voxel indices
     "axis": "z",        // stacking index axis: "x"/"i", "y"/"j" or "z"/"k" (default "z")
     "slices": [{"contours": [[[x, y, z], [x, y, z], ...], ...]}, ...]}

Each contour is at least 3 clicked points on a boundary, in either order; all contours of a slice
entry must lie within half a voxel of one slice plane. Each becomes a smooth closed curve: a
periodic cubic spline through the points, resampled about every ``point_spacing`` mm.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lattice_core.volume.data import Progress, Volume, VolumeError, report
from lattice_core.volume.segment import Segmentation, isosurface_field, marching_level

_AXES = {"x": 0, "i": 0, "y": 1, "j": 1, "z": 2, "k": 2}
# Loops smaller than this (in pixels^2) are noise specks, dropped from automatic contours.
_MIN_LOOP_AREA_PX = 0.5
_MAX_LOOP_POINTS = 4000


@dataclass(frozen=True)
class ContourSlice:
    """Loops on one slice: ``loops[n]`` is (m, 2) float64 (u, v); ``outer[n]`` its kind;
    ``parent[n]`` the index of the loop directly enclosing it, or -1."""

    position: float  # continuous index along the stacking axis
    loops: tuple[np.ndarray, ...]
    outer: tuple[bool, ...]
    parent: tuple[int, ...]


@dataclass(frozen=True)
class ContourStack:
    """Slices of closed loops along ``axis`` of an index space placed by ``affine``."""

    affine: np.ndarray  # (4, 4) index -> world mm
    axis: int
    slices: tuple[ContourSlice, ...]

    def to_index(self, uv: np.ndarray, position: float | np.ndarray) -> np.ndarray:
        """(N, 3) continuous indices of in-plane points ``uv`` (N, 2) at ``position``."""
        uv = np.asarray(uv, dtype=np.float64)
        ijk = np.empty((len(uv), 3))
        others = [a for a in range(3) if a != self.axis]
        ijk[:, others[0]], ijk[:, others[1]] = uv[:, 0], uv[:, 1]
        ijk[:, self.axis] = position
        return ijk

    def to_world(self, uv: np.ndarray, position: float | np.ndarray) -> np.ndarray:
        """(N, 3) world mm of in-plane points ``uv`` (N, 2) at ``position``."""
        ijk = self.to_index(uv, position)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    @property
    def n_loops(self) -> int:
        return sum(len(s.loops) for s in self.slices)


def parse_axis(axis: str | int) -> int:
    """Index axis 0/1/2 from ``"x"|"y"|"z"``, ``"i"|"j"|"k"`` or an int."""
    if isinstance(axis, (int, np.integer)) and 0 <= int(axis) <= 2:
        return int(axis)
    if isinstance(axis, str) and axis.lower() in _AXES:
        return _AXES[axis.lower()]
    raise VolumeError(f"axis={axis!r} must be x, y, z (or i, j, k, or 0, 1, 2)")


def segmentation_contours(
    volume: Volume,
    segmentation: Segmentation,
    *,
    axis: str | int = "z",
    progress: Progress | None = None,
) -> ContourStack:
    """Inner and outer iso-contours (marching squares) of a segmentation on every slice.

    Returns a ContourStack in the volume's index space, one entry per slice along ``axis`` that
    the segmentation crosses. Contours are taken at ``segmentation.level`` on the same field as
    marching cubes, so they are closed at the volume border and follow sub-voxel positions.
    """
    from skimage.measure import find_contours

    axis = parse_axis(axis)
    field, affine = isosurface_field(volume, segmentation)
    # Field index f maps to volume index f + offset (the field is cropped and padded).
    offset = np.rint(np.linalg.solve(volume.affine[:3, :3], affine[:3, 3] - volume.affine[:3, 3]))
    slices = []
    count = field.shape[axis]
    for f in range(1, count - 1):  # the padding planes hold no structure
        report(progress, "contours", f / count)
        plane = np.take(field, f, axis=axis)
        loops = []
        for contour in find_contours(plane, marching_level(segmentation.level)):
            loop = contour[:-1] if np.allclose(contour[0], contour[-1]) else contour
            if len(loop) >= 3 and abs(_signed_area(loop)) >= _MIN_LOOP_AREA_PX:
                others = [a for a in range(3) if a != axis]
                loops.append(loop + offset[others])
        if loops:
            slices.append(_classify(float(f + offset[axis]), loops))
    report(progress, "contours", 1.0)
    if not slices:
        raise VolumeError("the segmentation has no contour on any slice")
    return ContourStack(volume.affine.copy(), axis, tuple(slices))


def load_character_points(path: str | Path) -> dict:
    """Read a character-point JSON file (see the module docstring); raises VolumeError."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise VolumeError(f"{path}: cannot read character-point JSON: {exc}") from exc


def character_point_contours(
    spec: dict, volume: Volume, *, point_spacing: float | None = None
) -> ContourStack:
    """Smooth closed contours through clicked character points, as a ContourStack.

    Args:
        spec: the parsed JSON object (see the module docstring). Untrusted input: every
            structural problem raises VolumeError naming the slice and contour.
        volume: gives the index space (affine) the points are placed in.
        point_spacing: resampling step along each curve in mm; default the smallest in-plane
            voxel spacing.

    Raises:
        VolumeError for a malformed spec, a contour with fewer than 3 distinct points, contours
        of one entry on different slices, two entries on the same slice, a contour that crosses
        itself, or two contours of a slice that cross.
    """
    if not isinstance(spec, dict) or not isinstance(spec.get("slices"), list):
        raise VolumeError("character points: expected an object with a 'slices' list")
    axis = parse_axis(spec.get("axis", "z"))
    space = spec.get("space", "world")
    if space not in ("world", "index"):
        raise VolumeError(f"character points: space={space!r} must be 'world' or 'index'")
    others = [a for a in range(3) if a != axis]
    in_plane = volume.spacing[others]
    step = float(point_spacing) if point_spacing is not None else float(in_plane.min())
    if not step > 0:
        raise VolumeError(f"point_spacing={point_spacing} must be positive (mm)")
    if not spec["slices"]:
        raise VolumeError("character points: 'slices' is empty")
    slices = []
    for s, entry in enumerate(spec["slices"]):
        contours = entry.get("contours") if isinstance(entry, dict) else None
        if not isinstance(contours, list) or not contours:
            raise VolumeError(f"character points: slice {s} needs a non-empty 'contours' list")
        loops_ijk = []
        for c, points in enumerate(contours):
            try:
                array = np.array(points, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise VolumeError(f"slice {s} contour {c}: points are not numbers") from exc
            if array.ndim != 2 or array.shape[1] != 3 or not np.isfinite(array).all():
                raise VolumeError(
                    f"slice {s} contour {c}: points must be a list of finite [x, y, z]"
                )
            loops_ijk.append(volume.world_to_index(array) if space == "world" else array)
        depth = np.concatenate([loop[:, axis] for loop in loops_ijk])
        if np.ptp(depth) > 1.0:
            raise VolumeError(
                f"slice {s}: its points span index {depth.min():.2f} to {depth.max():.2f} along "
                f"axis {'xyz'[axis]}; all contours of an entry must lie on one slice"
            )
        loops = []
        for c, loop in enumerate(loops_ijk):
            loops.append(_smooth_loop(loop[:, others], in_plane, step, f"slice {s} contour {c}"))
        _check_no_crossings(loops, f"slice {s}")
        slices.append((float(depth.mean()), s, loops))
    slices.sort(key=lambda item: item[0])
    for (a, sa, _), (b, sb, _) in itertools.pairwise(slices):
        if b - a < 0.5:
            raise VolumeError(
                f"slices {sa} and {sb} are both at index {a:.2f} along axis {'xyz'[axis]}; "
                "put all contours of a slice in one entry"
            )
    stack = tuple(_classify(position, loops) for position, _, loops in slices)
    return ContourStack(volume.affine.copy(), axis, stack)


def _smooth_loop(uv: np.ndarray, in_plane: np.ndarray, step: float, name: str) -> np.ndarray:
    """Periodic cubic spline through the points, resampled every ``step`` mm (in-plane index)."""
    from scipy.interpolate import splev, splprep

    mm = uv * in_plane
    keep = np.r_[True, np.linalg.norm(np.diff(mm, axis=0), axis=1) > 1e-6]
    mm = mm[keep]
    if len(mm) > 1 and np.linalg.norm(mm[0] - mm[-1]) <= 1e-6:
        mm = mm[:-1]
    if len(mm) < 3:
        raise VolumeError(f"{name}: a closed contour needs at least 3 distinct points")
    if abs(_signed_area(mm)) < 1e-9:
        raise VolumeError(f"{name}: its points are collinear")
    closed = np.vstack([mm, mm[:1]])
    chord = np.r_[0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
    try:
        tck, _ = splprep(closed.T, u=chord / chord[-1], s=0, per=1, k=min(3, len(mm)))
    except (ValueError, TypeError) as exc:
        raise VolumeError(f"{name}: cannot fit a closed spline: {exc}") from exc
    dense = np.array(splev(np.linspace(0, 1, 20 * len(closed), endpoint=False), tck)).T
    length = np.linalg.norm(np.diff(np.vstack([dense, dense[:1]]), axis=0), axis=1).sum()
    n = int(np.clip(np.ceil(length / step), max(8, len(mm)), _MAX_LOOP_POINTS))
    loop = _resample(dense, n) / in_plane
    if _self_crosses(loop):
        raise VolumeError(f"{name}: the smooth contour through its points crosses itself")
    return loop


def _resample(loop: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a closed polyline."""
    closed = np.vstack([loop, loop[:1]])
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
    t = np.linspace(0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])])


def _signed_area(loop: np.ndarray) -> float:
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _segments_cross(a0, a1, b0, b1) -> np.ndarray:
    """(len(a), len(b)) bool: proper crossings of segments a0-a1 with b0-b1."""

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    A0, A1 = a0[:, None], a1[:, None]
    B0, B1 = b0[None], b1[None]
    d1, d2 = orient(A0, A1, B0), orient(A0, A1, B1)
    d3, d4 = orient(B0, B1, A0), orient(B0, B1, A1)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def _self_crosses(loop: np.ndarray) -> bool:
    a0, a1 = loop, np.roll(loop, -1, axis=0)
    n = len(loop)
    for start in range(0, n, 512):
        block = _segments_cross(a0[start : start + 512], a1[start : start + 512], a0, a1)
        rows = np.arange(start, min(n, start + 512))[:, None]
        cols = np.arange(n)[None]
        gap = np.abs(rows - cols)
        block &= (gap > 1) & (gap < n - 1)  # neighbours share an endpoint
        if block.any():
            return True
    return False


def _check_no_crossings(loops: list[np.ndarray], name: str) -> None:
    for a in range(len(loops)):
        for b in range(a + 1, len(loops)):
            p, q = loops[a], loops[b]
            if _bbox_disjoint(p, q):
                continue
            if _segments_cross(p, np.roll(p, -1, axis=0), q, np.roll(q, -1, axis=0)).any():
                raise VolumeError(f"{name}: contours {a} and {b} cross each other")


def _bbox_disjoint(p: np.ndarray, q: np.ndarray) -> bool:
    return bool((p.max(axis=0) < q.min(axis=0)).any() or (q.max(axis=0) < p.min(axis=0)).any())


def inside_polygon(points: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """(N,) bool: points strictly inside the closed polygon ``loop`` (even-odd rule)."""
    from skimage.measure import points_in_poly

    return points_in_poly(np.asarray(points, dtype=np.float64), loop)


def _classify(position: float, loops: list[np.ndarray]) -> ContourSlice:
    """Nest loops, orient outer CCW and inner CW, and record each loop's direct parent."""
    areas = np.array([abs(_signed_area(loop)) for loop in loops])
    order = np.argsort(-areas, kind="stable")
    loops = [loops[i] for i in order]
    n = len(loops)
    parent = [-1] * n
    depth = [0] * n
    for b in range(n):
        probe = loops[b][:1]
        for a in range(b - 1, -1, -1):  # larger loops; the first that holds b is the smallest
            if not _bbox_disjoint(loops[a], loops[b]) and inside_polygon(probe, loops[a])[0]:
                parent[b] = a
                break
        depth[b] = 0 if parent[b] == -1 else depth[parent[b]] + 1
    outer = [d % 2 == 0 for d in depth]
    oriented = []
    for loop, is_outer in zip(loops, outer, strict=True):
        ccw = _signed_area(loop) > 0
        oriented.append(np.ascontiguousarray(loop if ccw == is_outer else loop[::-1]))
    return ContourSlice(position, tuple(oriented), tuple(outer), tuple(parent))
