"""The cleft-lip teaching model: a unilateral cleft cut into a real face scan, and the skin
flaps of a rotation-advancement repair that close it (docs/scenes.md, "Cleft-lip repair").

This is a **teaching model**, not a patient: the face is the VTK "fran" scan
(``meshes/face_fran_cut.vtk`` in ../shared/data, a cylindrical range scan of an adult without a
cleft); the cleft, the flaps and their motion are geometry designed here, in millimetres on the
scan's own lip, as a surgeon draws a Millard rotation-advancement repair:

- the **rotation flap** is the medial lip element (the philtrum, between the philtral columns,
  from just under the columella to the stomion), turned up about the rotation point at the end
  of the back-cut on the non-cleft side: its cleft-side Cupid's bow peak sits high, as in a
  cleft;
- the **advancement flap** is the lateral lip element of the cleft side (from the cleft margin
  to below the alar base), turned and drawn laterally about its lower lateral corner;
- between them the **cleft** runs from the vermilion through the nostril sill; the face around
  the flaps (``face_cleft``) is the scan re-meshed around them, so the unrepaired lip is one
  seamless surface; a **wound bed** a few millimetres behind the lip shows through the cleft;
- the repair is the reverse motion: the rotation flap turns down and the advancement flap moves
  medially into the gap until the two meet along the cleft-side philtral column, where they lie
  exactly where the scan's own lip is. Rigid flaps cannot stretch, so their outer edges leave
  narrow raw areas that real tissue closes; the **repaired lip** (``face_repaired``) is the
  scan's own, intact lip, with the scar lines drawn where the flaps meet.

Coordinates: the model frame is millimetres, x to the patient's left, y posterior, z superior
(LPS, as the other scenes), with the origin at the subnasale. The design is drawn in the lip's
parameter plane (s, h): s is arc length (mm) around the scan's cylinder at the lip's radius,
positive to the patient's left; h is height (mm) above the subnasale. The cleft is on the
patient's left, the more common side.

Every model is a Lattice mesh built here: a quad grid over the scan graded from 1.8 mm at the
lip to 8 mm at the forehead, the flaps as quad blocks bounded by their incision lines, and a
ring of triangles that stitches the face to the flaps. The flaps and the face around them share
the lattice positions of their common boundary, so they meet exactly (the boundary curve of a
rounded surface depends on its boundary polygon only, docs/rounding.md §3.7).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike
from scipy.interpolate import RectBivariateSpline

from lattice_core.mesh import LatticeMesh
from lattice_core.surface import round_mesh

# -- the scan ----------------------------------------------------------------------------------

#: fran_cut.vtk is a cylindrical range image: 45 columns (angle about the vertical axis) of 49
#: rows (height), stored column by column.
SCAN_COLUMNS, SCAN_ROWS = 45, 49


@dataclass(frozen=True)
class FaceScan:
    """The face scan as a range image r(c, k) about the vertical axis x = z = 0 (mm).

    Column c is at angle theta0 + c * dtheta, row k at height y0 + k * dy; the surface point of
    (c, k) is (-r cos theta, y, -r sin theta) in the scan's frame (y up).
    """

    radius: np.ndarray  # (SCAN_COLUMNS, SCAN_ROWS) mm
    theta0: float
    dtheta: float
    y0: float
    dy: float

    @classmethod
    def from_points(cls, points: np.ndarray) -> FaceScan:
        """The range image of the scan's vertices ((SCAN_COLUMNS * SCAN_ROWS, 3), metres, in
        the file's order). Raises ValueError when they are not such a grid."""
        points = np.asarray(points, dtype=np.float64) * 1000.0
        if points.shape != (SCAN_COLUMNS * SCAN_ROWS, 3):
            raise ValueError(
                f"the face scan has {len(points)} vertices; a {SCAN_COLUMNS} x {SCAN_ROWS} "
                "range grid was expected"
            )
        grid = points.reshape(SCAN_COLUMNS, SCAN_ROWS, 3)
        theta = np.arctan2(-grid[..., 2], -grid[..., 0])
        theta = np.unwrap(theta, axis=0)
        y = grid[..., 1]
        dtheta = float(np.mean(np.diff(theta[:, 0])))
        dy = float(np.mean(np.diff(y[0])))
        if np.ptp(np.diff(theta, axis=0)) > 1e-4 or np.ptp(np.diff(y, axis=1)) > 1e-3:
            raise ValueError("the face scan's vertices are not a regular cylindrical grid")
        return cls(
            np.hypot(grid[..., 0], grid[..., 2]), float(theta[0, 0]), dtheta, float(y[0, 0]), dy
        )

    def spline(self) -> RectBivariateSpline:
        return RectBivariateSpline(
            np.arange(SCAN_COLUMNS), np.arange(SCAN_ROWS), self.radius, kx=3, ky=3
        )


@dataclass(frozen=True)
class Landmarks:
    """Where the design sits on the scan: the column of the facial midline (the nose tip's),
    the row of the subnasale, and the radius (mm) at which s is measured."""

    midline_column: float
    subnasale_row: float
    lip_radius: float


def find_landmarks(scan: FaceScan) -> Landmarks:
    """The midline from the nose tip (the largest radius of the face, found on a 0.05-column
    grid) and the subnasale as the deepest point of the midline profile below it."""
    spl = scan.spline()
    cc = np.linspace(10, SCAN_COLUMNS - 11, 601)
    kk = np.linspace(15, SCAN_ROWS - 15, 401)
    radius = spl(cc, kk)
    i, j = np.unravel_index(np.argmax(radius), radius.shape)
    column, tip_row = float(cc[i]), float(kk[j])
    # The profile falls from the tip to the subnasale and rises again on the upper lip.
    below = np.linspace(tip_row - 4.0, tip_row - 0.5, 141)
    subnasale = float(below[np.argmin(spl(np.full_like(below, column), below, grid=False))])
    return Landmarks(column, subnasale, float(spl(column, subnasale)[0, 0]))


class LipFrame:
    """Maps the design plane (s, h) to the scan and the model frame (see module docstring)."""

    def __init__(self, scan: FaceScan, marks: Landmarks) -> None:
        self.scan = scan
        self.marks = marks
        self._spline = scan.spline()
        theta = scan.theta0 + marks.midline_column * scan.dtheta
        self.left = np.array([-math.sin(theta), 0.0, math.cos(theta)])
        self.front = np.array([-math.cos(theta), 0.0, -math.sin(theta)])
        self.up = np.array([0.0, 1.0, 0.0])
        self.origin = self._scan_points(np.array([0.0]), np.array([0.0]))[0]

    def column_row(self, s: ArrayLike, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        m, scan = self.marks, self.scan
        return (
            m.midline_column - np.asarray(s) / (m.lip_radius * scan.dtheta),
            m.subnasale_row + np.asarray(h) / scan.dy,
        )

    def s_h(self, column: ArrayLike, row: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        m, scan = self.marks, self.scan
        return (
            (m.midline_column - np.asarray(column)) * m.lip_radius * scan.dtheta,
            (np.asarray(row) - m.subnasale_row) * scan.dy,
        )

    def _scan_points(self, s: np.ndarray, h: np.ndarray) -> np.ndarray:
        c, k = self.column_row(s, h)
        c = np.clip(c, 0.0, SCAN_COLUMNS - 1.0)
        k = np.clip(k, 0.0, SCAN_ROWS - 1.0)
        r = self._spline.ev(c, k)
        theta = self.scan.theta0 + c * self.scan.dtheta
        y = self.scan.y0 + k * self.scan.dy
        return np.stack([-r * np.cos(theta), y, -r * np.sin(theta)], axis=-1)

    def point(self, s, h, depth: float = 0.0) -> np.ndarray:
        """(..., 3) model-frame points of the scan at (s, h), ``depth`` mm inside it (along the
        cylinder's radius)."""
        s, h = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(h, dtype=float))
        p = self._scan_points(s.ravel(), h.ravel())
        if depth:
            radial = p * np.array([1.0, 0.0, 1.0])
            p = p - depth * radial / np.linalg.norm(radial, axis=1, keepdims=True)
        d = p - self.origin
        out = np.stack([d @ self.left, -(d @ self.front), d @ self.up], axis=-1)
        return out.reshape((*s.shape, 3))

    def plane(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) design-plane (s, h) of model-frame points (the inverse of :meth:`point`,
        through the cylinder)."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        p = self.origin + points[:, :1] * self.left - points[:, 1:2] * self.front
        p = p + points[:, 2:3] * self.up
        theta = np.arctan2(-p[:, 2], -p[:, 0])
        base = self.scan.theta0
        theta = base + np.mod(theta - base + math.pi, 2 * math.pi) - math.pi
        column = (theta - self.scan.theta0) / self.scan.dtheta
        row = (p[:, 1] - self.scan.y0) / self.scan.dy
        return np.stack(self.s_h(column, row), axis=-1)

    def normal(self, s: float, h: float) -> np.ndarray:
        """Unit outward normal of the scan at (s, h), model frame."""
        e = 0.05
        ds = self.point(s + e, h) - self.point(s - e, h)
        dh = self.point(s, h + e) - self.point(s, h - e)
        n = np.cross(ds, dh)
        return n / np.linalg.norm(n)

    def domain(self) -> tuple[float, float, float, float]:
        """(s_min, s_max, h_min, h_max) of the scan."""
        s_a, h_a = self.s_h(SCAN_COLUMNS - 1.0, 0.0)
        s_b, h_b = self.s_h(0.0, SCAN_ROWS - 1.0)
        return float(s_a), float(s_b), float(h_a), float(h_b)


# -- the design ----------------------------------------------------------------------------------
# Points of the design plane (s, h), mm. The lip of this scan is 13 mm from subnasale to
# stomion; the cleft-side philtral column is where the flaps meet after the repair.

#: J: top of the cleft line (nostril sill beside the columella base); B: its foot at the stomion.
J = (4.2, 0.4)
B = (5.2, -12.6)
#: The rotation flap's outline from J, under the columella base, to the rotation point P at the
#: end of the back-cut, down the non-cleft philtral column to V at the stomion.
ROTATION_INCISION = ((4.2, 0.4), (2.6, -0.7), (0.6, -1.3), (-1.5, -1.6), (-3.3, -2.2), (-4.6, -3.4))
P = (-4.6, -3.4)
BACK_CUT = ((-4.6, -3.4), (-5.0, -5.6))
V = (-5.2, -12.6)
#: The advancement flap: from J along the nostril sill and round the alar base to Q, down to W at
#: the stomion.
ADVANCEMENT_INCISION = ((4.2, 0.4), (6.5, 1.1), (9.0, 1.7), (11.5, 2.4), (13.6, 3.4))
Q = (13.6, 3.4)
W = (14.4, -12.9)
#: Cupid's bow: the non-cleft peak, the cleft-side peak on the medial element (it rises with the
#: rotation flap) and the matching point of the lateral element (Noordhoff's point).
BOW_NONCLEFT = (-5.1, -7.6)
BOW_CLEFT_MEDIAL = (5.0, -7.6)
BOW_LATERAL = (5.0, -7.6)

#: The cleft pose of each flap: a rotation (degrees, counter-clockwise seen from the front) about
#: the scan's normal at its pivot, then a shift in the design plane (mm).


class FlapPose(NamedTuple):
    pivot: tuple[float, float]
    angle: float
    shift: tuple[float, float]


ROTATION_FLAP_POSE = FlapPose(P, 12.0, (0.0, 0.0))
ADVANCEMENT_FLAP_POSE = FlapPose(W, -12.0, (5.0, 0.0))

#: Grid spacing (mm): fine over the lip, coarse elsewhere, growing by GROWTH per cell between.
FINE, COARSE, GROWTH = 1.8, 8.0, 1.3
FINE_S = (-22.0, 22.0)
FINE_H = (-18.0, 8.0)
WOUND_DEPTH = 4.0  # mm behind the skin: the wound bed seen through the cleft


def _polyline(points, spacing: float) -> np.ndarray:
    """Points along a polyline at about ``spacing`` (mm), its corners kept, both ends included."""
    pts = np.asarray(points, dtype=float)
    out = [pts[0]]
    for a, b in itertools.pairwise(pts):
        n = max(1, math.ceil(np.linalg.norm(b - a) / spacing - 1e-9))
        for t in np.arange(1, n + 1) / n:
            out.append(a + t * (b - a))
    return np.array(out)


def _resample(points: np.ndarray, n: int) -> np.ndarray:
    """n points at equal arc length along a polyline (both ends included)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(seg)])
    want = np.linspace(0.0, t[-1], n)
    return np.stack([np.interp(want, t, points[:, 0]), np.interp(want, t, points[:, 1])], axis=1)


def _smooth_curve(points, n: int) -> np.ndarray:
    """n points along a Catmull-Rom curve through ``points`` (equal arc length)."""
    pts = np.asarray(points, dtype=float)
    ext = np.vstack([2 * pts[0] - pts[1], pts, 2 * pts[-1] - pts[-2]])
    dense = []
    for i in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[i - 1 : i + 3]
        for t in np.linspace(0, 1, 24, endpoint=False):
            dense.append(
                0.5
                * (
                    2 * p1
                    + (-p0 + p2) * t
                    + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t * t
                    + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
                )
            )
    dense.append(pts[-1])
    return _resample(np.array(dense), n)


def _count(length: float) -> int:
    return max(2, round(length / FINE) + 1)


@dataclass(frozen=True)
class Block:
    """A quad block of the design plane: (n_u, n_v) points, boundary first to last in the
    order bottom (v = 0), right, top (reversed), left (reversed)."""

    points: np.ndarray  # (n_v, n_u, 2)

    @property
    def boundary(self) -> np.ndarray:
        """(2 (n_u + n_v) - 4,) flat indices of the boundary, counter-clockwise from (0, 0)."""
        nv, nu, _ = self.points.shape
        idx = np.arange(nu * nv).reshape(nv, nu)
        return np.concatenate([idx[0, :-1], idx[:-1, -1], idx[-1, :0:-1], idx[:0:-1, 0]])

    def quads(self) -> np.ndarray:
        nv, nu, _ = self.points.shape
        idx = np.arange(nu * nv).reshape(nv, nu)
        return np.stack(
            [
                idx[:-1, :-1].ravel(),
                idx[:-1, 1:].ravel(),
                idx[1:, 1:].ravel(),
                idx[1:, :-1].ravel(),
            ],
            axis=1,
        )


def coons(bottom: np.ndarray, right: np.ndarray, top: np.ndarray, left: np.ndarray) -> Block:
    """The transfinite (Coons) grid of four boundary curves: bottom and top run left to right
    (n_u points), left and right bottom to top (n_v points); corners must match."""
    nu, nv = len(bottom), len(left)
    u = np.linspace(0, 1, nu)[None, :, None]
    v = np.linspace(0, 1, nv)[:, None, None]
    b, t = bottom[None, :, :], top[None, :, :]
    lft, rgt = left[:, None, :], right[:, None, :]
    c00, c10, c01, c11 = bottom[0], bottom[-1], top[0], top[-1]
    pts = (
        (1 - v) * b
        + v * t
        + (1 - u) * lft
        + u * rgt
        - ((1 - u) * (1 - v) * c00 + u * (1 - v) * c10 + (1 - u) * v * c01 + u * v * c11)
    )
    return Block(pts)


def rotation_flap_block() -> Block:
    """The rotation flap: bottom V -> B along the stomion, right B -> J (the cleft line), top
    P -> J (the rotation incision, reversed), left V -> P (non-cleft philtral column)."""
    top = _smooth_curve(ROTATION_INCISION[::-1], _count(13.0))
    nu = len(top)
    bottom = _resample(np.array([V, B]), nu)
    left = _smooth_curve((V, (-5.1, -7.6), BACK_CUT[1], P), _count(9.5))
    right = _smooth_curve((B, BOW_CLEFT_MEDIAL, (4.6, -3.5), J), len(left))
    return coons(bottom, right, top, left)


def advancement_flap_block() -> Block:
    """The advancement flap: bottom B -> W, right W -> Q (below the alar base), top J -> Q (the
    nostril sill and alar incision), left B -> J (the cleft line, shared with the rotation
    flap)."""
    top = _smooth_curve(ADVANCEMENT_INCISION, _count(10.5))
    nu = len(top)
    bottom = _resample(np.array([B, W]), nu)
    left = _smooth_curve((B, BOW_LATERAL, (4.6, -3.5), J), rotation_flap_block().points.shape[0])
    right = _smooth_curve((W, (14.6, -6.0), (14.3, -1.0), Q), len(left))
    return coons(bottom, right, top, left)


# -- graded grids ---------------------------------------------------------------------------------


def graded_lines(lo: float, hi: float, fine_lo: float, fine_hi: float) -> np.ndarray:
    """Grid line positions from lo to hi: FINE inside [fine_lo, fine_hi], growing by GROWTH per
    cell outside it up to COARSE."""
    n = max(1, round((fine_hi - fine_lo) / FINE))
    inner = list(np.linspace(fine_lo, fine_hi, n + 1))

    def grow(start: float, end: float) -> list[float]:
        out, x, step, sign = [], start, FINE, 1.0 if end > start else -1.0
        while True:
            step = min(step * GROWTH, COARSE)
            if (end - (x + sign * step)) * sign < 0.6 * step:
                break
            x += sign * step
            out.append(x)
        out.append(end)
        return out

    return np.array(grow(fine_lo, lo)[::-1] + inner + grow(fine_hi, hi))


@dataclass(frozen=True)
class PlaneMesh:
    """A polygon mesh of the design plane: (V, 2) points, faces as index lists, and the indices
    of vertices whose lattice position is given (fixed) instead of solved."""

    points: np.ndarray
    faces: list[list[int]]


def face_grid(frame: LipFrame) -> tuple[np.ndarray, np.ndarray]:
    """Grid lines (s, h) of the face, over the scan's domain."""
    s_lo, s_hi, h_lo, h_hi = frame.domain()
    return graded_lines(s_lo, s_hi, *FINE_S), graded_lines(h_lo, h_hi, *FINE_H)


def grid_mesh(s_lines: np.ndarray, h_lines: np.ndarray, keep=None) -> PlaneMesh:
    """The quad grid of the lines (cells where ``keep[j, i]`` when given)."""
    ss, hh = np.meshgrid(s_lines, h_lines)
    points = np.stack([ss.ravel(), hh.ravel()], axis=1)
    nu = len(s_lines)
    faces = []
    for j in range(len(h_lines) - 1):
        for i in range(nu - 1):
            if keep is None or keep[j, i]:
                a = j * nu + i
                faces.append([a, a + 1, a + 1 + nu, a + nu])
    return PlaneMesh(points, faces)


# -- stitching a ring of triangles between two loops ---------------------------------------------


def stitch(outer: np.ndarray, inner: np.ndarray, outer_ids, inner_ids) -> list[list[int]]:
    """Triangles filling the ring between an outer and an inner closed loop of the plane.

    Both loops run counter-clockwise (points (n, 2), ids their vertex indices). The ring is
    walked once around, advancing on whichever loop keeps the new triangle's diagonal shorter
    (the greedy rule of contour stitching); triangles come out counter-clockwise.
    """
    n_o, n_i = len(outer), len(inner)
    start = int(np.argmin(np.linalg.norm(inner - outer[0], axis=1)))
    i_o, i_i, faces = 0, 0, []
    while i_o < n_o or i_i < n_i:
        o0, o1 = i_o % n_o, (i_o + 1) % n_o
        n0, n1 = (start + i_i) % n_i, (start + i_i + 1) % n_i
        advance_outer = i_i >= n_i or (
            i_o < n_o
            and np.linalg.norm(outer[o1] - inner[n0]) <= np.linalg.norm(inner[n1] - outer[o0])
        )
        if advance_outer:
            faces.append([outer_ids[o0], outer_ids[o1], inner_ids[n0]])
            i_o += 1
        else:
            faces.append([outer_ids[o0], inner_ids[n1], inner_ids[n0]])
            i_i += 1
    return faces


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon for (N, 2) points."""
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    x0, y0 = polygon[:, 0][None, :], polygon[:, 1][None, :]
    x1, y1 = np.roll(polygon[:, 0], -1)[None, :], np.roll(polygon[:, 1], -1)[None, :]
    crosses = ((y0 > y) != (y1 > y)) & (x < x0 + (y - y0) * (x1 - x0) / (y1 - y0 + 1e-300))
    return np.count_nonzero(crosses, axis=1) % 2 == 1


def _distance_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    a = polygon[None, :, :]
    b = np.roll(polygon, -1, axis=0)[None, :, :]
    p = points[:, None, :]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1).min(axis=1)


def _loop_of_cells(keep: np.ndarray, nu: int) -> list[int]:
    """The vertex indices (counter-clockwise around the hole) of the boundary between kept and
    removed cells of a grid, for one simply connected hole. Raises ValueError otherwise."""
    removed = ~keep
    directed: set[tuple[int, int]] = set()
    rows, cols = np.nonzero(removed)
    for j, i in zip(rows, cols, strict=True):
        a = j * nu + i
        corners = (a, a + 1, a + 1 + nu, a + nu)
        for e in range(4):
            edge = (int(corners[e]), int(corners[(e + 1) % 4]))
            # An edge between two removed cells appears once each way: it is inside the hole.
            if edge[::-1] in directed:
                directed.discard(edge[::-1])
            else:
                directed.add(edge)
    edges: dict[int, int] = {}
    for u, w in directed:
        if u in edges:
            raise ValueError("the cells removed around the cleft touch at a corner")
        edges[u] = w
    loop = [min(edges)]
    while True:
        nxt = edges[loop[-1]]
        if nxt == loop[0]:
            break
        loop.append(nxt)
    if len(loop) != len(edges):
        raise ValueError("the cells removed around the cleft do not form one simple hole")
    return loop


def _signed_area(points: np.ndarray) -> float:
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


# -- rigid poses ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pose:
    """A rigid motion of the model frame: x -> rotation @ x + translation."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return points @ self.rotation.T + self.translation

    def scaled(self, t: float) -> Pose:
        """The pose a fraction t of the way from the identity (the rotation's angle and the
        translation of its screw scaled by t)."""
        angle, axis = _axis_angle(self.rotation)
        rot = _rotation(axis, angle * t)
        # Keep the pivot's path straight: x = R (x - c) + c + d, with c the rotation's fixed
        # point nearest the origin and d along the axis; scaled by t.
        c, d = _screw(self.rotation, self.translation, axis)
        return Pose(rot, c - rot @ c + t * d)

    def quaternion(self) -> tuple[float, float, float, float]:
        angle, axis = _axis_angle(self.rotation)
        half = angle / 2
        x, y, z = (float(c) for c in math.sin(half) * axis)
        return (math.cos(half), x, y, z)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _axis_angle(rotation: np.ndarray) -> tuple[float, np.ndarray]:
    angle = math.acos(max(-1.0, min(1.0, (np.trace(rotation) - 1) / 2)))
    if angle < 1e-12:
        return 0.0, np.array([0.0, 0.0, 1.0])
    axis = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    return angle, axis / np.linalg.norm(axis)


def _screw(rotation, translation, axis):
    """(c, d): x -> R (x - c) + c + d with d along the axis (Chasles)."""
    d = axis * float(axis @ translation)
    perp = translation - d
    c, *_ = np.linalg.lstsq(np.eye(3) - rotation, perp, rcond=None)
    return c, d


def flap_pose(frame: LipFrame, pivot, angle_deg: float, shift) -> Pose:
    """The rotation by ``angle_deg`` (counter-clockwise seen from the front) about the scan's
    normal at ``pivot``, then the translation that moves the pivot by ``shift`` in the design
    plane."""
    centre = frame.point(*pivot)
    normal = frame.normal(*pivot)
    rot = _rotation(normal, math.radians(angle_deg))
    moved = frame.point(pivot[0] + shift[0], pivot[1] + shift[1])
    return Pose(rot, moved - rot @ centre)


# -- lattices -------------------------------------------------------------------------------------


def solve_lattice(
    points: np.ndarray,
    faces: list[list[int]],
    targets: np.ndarray,
    *,
    corners=(),
    fixed: dict[int, np.ndarray] | None = None,
) -> LatticeMesh:
    """The lattice of ``faces`` whose vertex points land on ``targets`` (docs/rounding.md §4.1),
    with weight 0 at ``corners`` and the lattice positions of ``fixed`` vertices given.

    points: (V, 3) a first guess (any positions of the right topology); targets: (V, 3).
    Fixed vertices keep the given positions; the others solve R X = targets row by row with the
    fixed columns moved to the right-hand side (boundary rows depend only on boundary
    vertices, so a fixed boundary segment and its neighbours stay as given).
    """
    weights = np.ones(len(points))
    weights[list(corners)] = 0.0
    mesh = LatticeMesh(points, faces, weights)
    R = round_mesh(mesh).vertex_point_matrix.tocsr()
    fixed = fixed or {}
    n = len(points)
    is_fixed = np.zeros(n, dtype=bool)
    is_fixed[list(fixed)] = True
    X = np.array(targets, dtype=float)
    for index, position in fixed.items():
        X[index] = position
    free = np.flatnonzero(~is_fixed)
    Rff = R[free][:, free].tocsc()
    rhs = targets[free] - R[free][:, np.flatnonzero(is_fixed)] @ X[is_fixed]
    X[free] = spla.splu(Rff).solve(rhs)
    return mesh.with_vertices(X)


@dataclass(frozen=True)
class TeachingModel:
    """The lattices of the lesson, their cleft poses and the design's points in the model
    frame."""

    meshes: dict[str, LatticeMesh]
    poses: dict[str, Pose]
    frame: LipFrame


def build(scan: FaceScan) -> TeachingModel:
    """Build every lattice of the teaching model from the face scan."""
    frame = LipFrame(scan, find_landmarks(scan))
    rot_block, adv_block = rotation_flap_block(), advancement_flap_block()
    poses = {
        "rotation_flap": flap_pose(frame, *ROTATION_FLAP_POSE),
        "advancement_flap": flap_pose(frame, *ADVANCEMENT_FLAP_POSE),
    }
    meshes: dict[str, LatticeMesh] = {}
    flaps = {}
    for name, block in (("rotation_flap", rot_block), ("advancement_flap", adv_block)):
        pts2 = block.points.reshape(-1, 2)
        targets = frame.point(pts2[:, 0], pts2[:, 1])
        nv, nu, _ = block.points.shape
        # Corners at J and B: the ends of the cleft line, where three pieces meet.
        # Corners at J and B, the ends of the cleft line, where three pieces meet.
        if name == "rotation_flap":
            ends = {"B": nu - 1, "J": nu * nv - 1}  # bottom right, top right
        else:
            ends = {"B": 0, "J": (nv - 1) * nu}  # bottom left, top left
        meshes[name] = solve_lattice(
            targets, block.quads().tolist(), targets, corners=list(ends.values())
        )
        flaps[name] = (block, ends)
    meshes["face_cleft"] = _face_cleft(frame, flaps, meshes, poses)
    s_lines, h_lines = face_grid(frame)
    grid = grid_mesh(s_lines, h_lines)
    targets = frame.point(grid.points[:, 0], grid.points[:, 1])
    meshes["face_repaired"] = solve_lattice(targets, grid.faces, targets)
    meshes["wound_bed"] = _wound_bed(frame)
    return TeachingModel(meshes, poses, frame)


def _flap_run(block: Block, mesh: LatticeMesh, first: int, last: int) -> list[int]:
    """Vertex ids of the flap's boundary from ``first`` to ``last``, counter-clockwise."""
    ring = list(block.boundary)
    k = ring.index(first)
    out = [first]
    while out[-1] != last:
        k = (k + 1) % len(ring)
        out.append(int(ring[k]))
    return out


def _face_cleft(frame: LipFrame, flaps, meshes, poses) -> LatticeMesh:
    """The face around the flaps in their cleft poses: the face grid less the cells near them,
    and a ring of triangles from the grid's hole to the loop around the flaps and the cleft.

    The loop runs counter-clockwise: the advancement flap's outer boundary from B to J (B, W, Q,
    J), the cleft's top from J_A to J_R through the nostril sill, the rotation flap's outer
    boundary from J to B (J, P, V, B), and the cleft's foot from B_R to B_A. The flaps' part of it
    keeps their lattice positions, moved by their cleft poses; its four ends are corners.
    """
    loop_lattice: list[np.ndarray] = []
    loop_points: list[np.ndarray] = []  # vertex points (on the surface), for meshing
    fixed: list[int] = []
    corners: list[int] = []

    def add_flap(name: str, first: int, last: int) -> None:
        block, mesh, pose = flaps[name][0], meshes[name], poses[name]
        surface_points = round_mesh(mesh).vertex_points
        run = _flap_run(block, mesh, first, last)
        for m, vid in enumerate(run):
            if m in (0, len(run) - 1):
                corners.append(len(loop_lattice))
            fixed.append(len(loop_lattice))
            loop_lattice.append(pose.apply(mesh.vertices[vid]))
            loop_points.append(pose.apply(surface_points[vid]))

    def add_bridge(lift: float) -> None:
        # From the last point of the loop to the next flap's first, exclusive, on the scan.
        a = frame.plane(loop_points[-1])[0]
        name = "rotation_flap" if len(corners) == 2 else "advancement_flap"
        _block, mesh, pose = flaps[name][0], meshes[name], poses[name]
        first = flaps[name][1]["J" if name == "rotation_flap" else "B"]
        b = frame.plane(pose.apply(round_mesh(mesh).vertex_points[first]))[0]
        n = max(2, round(float(np.linalg.norm(b - a)) / FINE))
        for t in np.arange(1, n) / n:
            s, h = a + t * (b - a)
            p = frame.point(s, h + lift * math.sin(math.pi * t))
            loop_lattice.append(p)
            loop_points.append(p)

    adv, rot = flaps["advancement_flap"][1], flaps["rotation_flap"][1]
    add_flap("advancement_flap", adv["B"], adv["J"])
    add_bridge(lift=1.5)
    add_flap("rotation_flap", rot["J"], rot["B"])
    add_bridge(lift=0.0)
    hole2 = frame.plane(np.array(loop_points))
    if _signed_area(hole2) <= 0:
        raise AssertionError("the loop around the cleft must run counter-clockwise")
    s_lines, h_lines = face_grid(frame)
    nu = len(s_lines)
    ss, hh = np.meshgrid(s_lines, h_lines)
    grid_pts = np.stack([ss.ravel(), hh.ravel()], axis=1)
    near = _inside(grid_pts, hole2) | (_distance_to_polygon(grid_pts, hole2) < 0.9 * FINE)
    near = near.reshape(len(h_lines), nu)
    keep = ~(near[:-1, :-1] | near[:-1, 1:] | near[1:, :-1] | near[1:, 1:])
    grid = grid_mesh(s_lines, h_lines, keep)
    outer = _loop_of_cells(keep, nu)
    used = sorted({v for f in grid.faces for v in f})
    index = {v: i for i, v in enumerate(used)}
    n_grid = len(used)
    faces = [[index[v] for v in f] for f in grid.faces]
    inner_ids = list(range(n_grid, n_grid + len(hole2)))
    faces += stitch(grid.points[outer], hole2, [index[v] for v in outer], inner_ids)
    grid_targets = frame.point(grid.points[used, 0], grid.points[used, 1])
    targets = np.vstack([grid_targets, np.array(loop_points)])
    given = {n_grid + i: loop_lattice[i] for i in fixed}
    return solve_lattice(
        targets, faces, targets, corners=[n_grid + c for c in corners], fixed=given
    )


def _wound_bed(frame: LipFrame) -> LatticeMesh:
    """A sheet WOUND_DEPTH mm behind the lip over the cleft and the flaps' reach."""
    s_lines = np.arange(-10.0, 26.01, 2.0)
    h_lines = np.arange(-17.0, 9.01, 2.0)
    grid = grid_mesh(s_lines, h_lines)
    targets = frame.point(grid.points[:, 0], grid.points[:, 1], depth=WOUND_DEPTH)
    return solve_lattice(targets, grid.faces, targets)
