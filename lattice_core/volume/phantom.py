"""A seeded procedural head phantom: a CT-like HU volume with known analytic surfaces.

Tissues (world mm, LPS-like: +x left, +y posterior, +z superior; the head is centred at 0):

* skin: an ellipsoid, soft tissue (40 HU) inside, air (-1000 HU) outside;
* an air cavity (sinus-like ellipsoid) enclosed in soft tissue below the skull;
* skull: the shell between two ellipsoids, cut flat below (a cranial cap), bone (1000 HU);
* mandible: a U-shaped tube (an arc in front plus two rami rising backwards), bone;
* teeth: spheres fused on top of the mandible arc, bone; the seed jitters their size and place.

Each tissue's occupancy is a linear ramp of its signed distance over ``2 x max spacing``, as a
scanner's point spread would blur it, so the iso-surface at the mid value between two tissues
is the analytic surface itself (marching cubes on it is exact up to curvature) and partial-volume
values behave like a real CT. Seeded Gaussian noise is added on top. Different tissues' surfaces
stay at least 6 mm apart (skin to skull 7.2 mm, mandible to skull 8 mm, cavity to bone 10 mm), so
their ramps do not mix for voxels up to 3 mm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lattice_core.volume.data import Progress, Volume, VolumeError, report

AIR_HU, SOFT_HU, BONE_HU = -1000.0, 40.0, 1000.0
#: Iso values halfway between tissues: the analytic skin and bone surfaces.
SKIN_LEVEL, BONE_LEVEL = (AIR_HU + SOFT_HU) / 2, (SOFT_HU + BONE_HU) / 2
SURFACES = ("skin", "skin_with_cavity", "bone", "skull", "mandible")
# Bounding boxes (mm) of the bone shapes, used to skip far-away samples while building the volume.
_SKULL_BOX = (np.array([-66.0, -82.0, -12.0]), np.array([66.0, 82.0, 100.0]))
_MANDIBLE_BOX = (np.array([-62.0, -75.0, -66.0]), np.array([62.0, 25.0, -14.0]))


@dataclass(frozen=True)
class HeadGeometry:
    """Analytic shapes of the phantom (mm). Made by :func:`head_geometry` from a seed."""

    skin_axes: tuple[float, float, float] = (75.0, 95.0, 110.0)
    sinus_center: tuple[float, float, float] = (0.0, -40.0, -30.0)
    sinus_axes: tuple[float, float, float] = (20.0, 14.0, 10.0)
    skull_center: tuple[float, float, float] = (0.0, 0.0, 20.0)
    skull_outer: tuple[float, float, float] = (64.0, 80.0, 78.0)
    skull_inner: tuple[float, float, float] = (58.0, 74.0, 72.0)
    skull_cut_z: float = -10.0
    mandible_center: tuple[float, float, float] = (0.0, -20.0, -55.0)
    mandible_arc_radius: float = 45.0
    mandible_radius: float = 7.0
    ramus_top: tuple[float, float, float] = (48.0, 15.0, -25.0)
    teeth: tuple[tuple[float, float, float, float], ...] = ()  # (x, y, z, radius)

    # -- signed distances (negative inside); (N, 3) world points in, (N,) mm out -------------
    def skin(self, p: np.ndarray, exact: bool = True) -> np.ndarray:
        return _ellipsoid(p, (0.0, 0.0, 0.0), self.skin_axes, exact)

    def sinus(self, p: np.ndarray, exact: bool = True) -> np.ndarray:
        return _ellipsoid(p, self.sinus_center, self.sinus_axes, exact)

    def skull(self, p: np.ndarray, exact: bool = True) -> np.ndarray:
        outer = _ellipsoid(p, self.skull_center, self.skull_outer, exact)
        inner = _ellipsoid(p, self.skull_center, self.skull_inner, exact)
        return np.maximum(np.maximum(outer, -inner), self.skull_cut_z - p[:, 2])

    def mandible(self, p: np.ndarray, exact: bool = True) -> np.ndarray:
        c = np.asarray(self.mandible_center)
        r_arc, r = self.mandible_arc_radius, self.mandible_radius
        # Front arc: the half circle y <= c_y of radius r_arc in the plane z = c_z.
        d = p - c
        rho = np.hypot(d[:, 0], d[:, 1])
        safe = np.maximum(rho, 1e-12)
        on_arc = d[:, 1] <= 0
        arc = np.sqrt((rho - r_arc) ** 2 + d[:, 2] ** 2)
        ends = np.minimum(
            np.linalg.norm(d - [r_arc, 0, 0], axis=1), np.linalg.norm(d - [-r_arc, 0, 0], axis=1)
        )
        dist = np.where(on_arc & (safe > 0), arc, ends)
        # Rami: straight segments from the arc ends back and up.
        top = np.asarray(self.ramus_top)
        for side in (1.0, -1.0):
            a = c + np.array([side * r_arc, 0.0, 0.0])
            b = top * [side, 1.0, 1.0]
            dist = np.minimum(dist, _segment_distance(p, a, b))
        tube = dist - r
        for x, y, z, radius in self.teeth:
            tube = np.minimum(tube, np.linalg.norm(p - [x, y, z], axis=1) - radius)
        return tube

    def bone(self, p: np.ndarray, exact: bool = True) -> np.ndarray:
        return np.minimum(self.skull(p, exact), self.mandible(p, exact))

    def skin_with_cavity(self, p: np.ndarray, exact: bool = True) -> np.ndarray:
        """Skin with the air cavity as a second, inner surface (the unfilled segmentation)."""
        return np.maximum(self.skin(p, exact), -self.sinus(p, exact))

    def distance(self, surface: str, points: np.ndarray) -> np.ndarray:
        """Exact signed distance (mm) of (N, 3) world points to the named analytic surface.

        ``surface`` is one of :data:`SURFACES`: ``"skin"`` (outer skin only, as segmented with
        cavities filled), ``"skin_with_cavity"`` (skin and the air cavity wall),
        ``"bone"`` (skull and mandible), ``"skull"``, ``"mandible"``. Composite surfaces use
        min/max of exact distances, which is exact away from their creases.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        table = {
            "skin": self.skin,
            "skin_with_cavity": self.skin_with_cavity,
            "bone": self.bone,
            "skull": self.skull,
            "mandible": self.mandible,
        }
        if surface not in table:
            raise VolumeError(f"surface={surface!r} is not one of {SURFACES}")
        return table[surface](points)


def head_geometry(seed: int = 0) -> HeadGeometry:
    """The phantom's shapes for ``seed``: 12 teeth whose angle and radius the seed jitters."""
    rng = np.random.default_rng(seed)
    base = HeadGeometry()
    c = np.asarray(base.mandible_center)
    angles = np.linspace(np.pi + 0.3, 2 * np.pi - 0.3, 12) + rng.uniform(-0.04, 0.04, 12)
    radii = rng.uniform(3.5, 4.5, 12)
    lift = base.mandible_radius
    teeth = tuple(
        (
            float(c[0] + base.mandible_arc_radius * np.cos(a)),
            float(c[1] + base.mandible_arc_radius * np.sin(a)),
            float(c[2] + lift),
            float(r),
        )
        for a, r in zip(angles, radii, strict=True)
    )
    return HeadGeometry(teeth=teeth)


def head_phantom(
    shape: Sequence[int] = (128, 128, 128),
    *,
    field_of_view: tuple[float, float, float] = (240.0, 240.0, 240.0),
    center: tuple[float, float, float] = (0.0, 0.0, 0.0),
    affine: np.ndarray | None = None,
    noise_hu: float = 10.0,
    seed: int = 0,
    progress: Progress | None = None,
) -> tuple[Volume, HeadGeometry]:
    """Build the phantom CT volume and return it with its analytic geometry.

    Returns ``(volume, geometry)``: a float32 HU Volume (modality CT, space LPS) and the
    :class:`HeadGeometry` whose ``distance(surface, points)`` is the ground truth.

    Args:
        shape: (I, J, K) samples, any size >= 2 per axis (e.g. ``(512, 512, 100)`` as a CT).
        field_of_view: (3,) mm covered by the voxel extents along i, j, k; spacing is
            ``field_of_view / shape``. The head is 150 x 190 x 220 mm, so smaller fields crop it.
        center: world point (mm) at the centre of the field.
        affine: explicit (4, 4) index -> world matrix (oblique or mirrored grids); overrides
            ``field_of_view`` and ``center``.
        noise_hu: standard deviation of the seeded Gaussian noise (HU), >= 0.
        seed: seeds the teeth jitter and the noise.
        progress: optional ``progress(stage, fraction)``, reported per slab of slices.
    """
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 2:
        raise VolumeError(f"shape={shape} must be three sizes >= 2")
    if not noise_hu >= 0:
        raise VolumeError(f"noise_hu={noise_hu} must be >= 0")
    if affine is None:
        fov = np.asarray(field_of_view, dtype=np.float64)
        if fov.shape != (3,) or not (fov > 0).all():
            raise VolumeError(f"field_of_view={field_of_view} must be three positive mm values")
        step = fov / np.array(shape)
        affine = np.eye(4)
        affine[:3, :3] = np.diag(step)
        affine[:3, 3] = np.asarray(center, dtype=np.float64) - fov / 2 + step / 2
    affine = np.asarray(affine, dtype=np.float64)
    geometry = head_geometry(seed)
    ramp = 2.0 * float(np.linalg.norm(affine[:3, :3], axis=0).max())
    rng = np.random.default_rng(seed + 1)
    data = np.empty(shape, dtype=np.float32)
    ii, jj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    slab = max(1, 2_000_000 // (shape[0] * shape[1]))
    for k0 in range(0, shape[2], slab):
        report(progress, "phantom", k0 / shape[2])
        ks = np.arange(k0, min(shape[2], k0 + slab))
        ijk = np.stack(
            [
                np.broadcast_to(ii[..., None], (*ii.shape, len(ks))),
                np.broadcast_to(jj[..., None], (*jj.shape, len(ks))),
                np.broadcast_to(ks, (*ii.shape, len(ks))),
            ],
            axis=-1,
        ).reshape(-1, 3)
        p = ijk @ affine[:3, :3].T + affine[:3, 3]
        data[:, :, ks] = _hu(geometry, p, ramp).reshape(shape[0], shape[1], len(ks))
    if noise_hu > 0:
        data += rng.normal(0.0, noise_hu, size=shape).astype(np.float32)
    report(progress, "phantom", 1.0)
    metadata = {"format": "phantom", "space": "LPS", "seed": int(seed), "ramp_mm": ramp}
    return Volume(data, affine, "CT", metadata), geometry


def _hu(geometry: HeadGeometry, p: np.ndarray, ramp: float) -> np.ndarray:
    """HU at world points: occupancies blended tissue over tissue (later ones on top)."""

    def occupancy(sdf: np.ndarray) -> np.ndarray:
        return np.clip(0.5 - sdf / ramp, 0.0, 1.0)

    hu = np.full(len(p), AIR_HU)
    skin = occupancy(geometry.skin_with_cavity(p, exact=False))
    hu += (SOFT_HU - AIR_HU) * skin
    # Bone lies inside soft tissue: evaluate each shape only inside its bounding box.
    bone = np.zeros(len(p))
    for (lo, hi), shape in ((_SKULL_BOX, geometry.skull), (_MANDIBLE_BOX, geometry.mandible)):
        near = np.flatnonzero(((p > lo - ramp) & (p < hi + ramp)).all(axis=1))
        if len(near):
            bone[near] = np.maximum(bone[near], occupancy(shape(p[near], exact=False)))
    return hu + (BONE_HU - SOFT_HU) * bone


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _ellipsoid(p: np.ndarray, center, axes, exact: bool) -> np.ndarray:
    """Signed distance to an axis-aligned ellipsoid.

    ``exact=False`` is the first-order estimate k0 (k0 - 1) / k1, accurate to O(d^2 / R) near the
    surface (enough for the occupancy ramp). ``exact=True`` solves for the closest point: with
    q = |p - c| per axis, the foot point is a_i^2 q_i / (a_i^2 + t) where t is the root of
    sum (a_i q_i / (a_i^2 + t))^2 = 1, found by bisection (monotone for t > -min a_i^2).
    """
    a = np.asarray(axes, dtype=np.float64)
    q = np.abs(p - np.asarray(center, dtype=np.float64))
    if not exact:
        k0 = np.linalg.norm(q / a, axis=1)
        k1 = np.linalg.norm(q / (a * a), axis=1)
        return np.where(k1 > 0, k0 * (k0 - 1.0) / np.maximum(k1, 1e-300), -a.min())
    q = np.maximum(q, 1e-9 * a.max())  # off the symmetry planes, where the root is unique
    a2 = a * a
    lo = np.full(len(q), -a2.min())
    hi = np.full(len(q), np.linalg.norm(q, axis=1) * a.max())
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        f = (((a * q) / (a2 + mid[:, None])) ** 2).sum(axis=1) - 1.0
        lo = np.where(f > 0, mid, lo)
        hi = np.where(f > 0, hi, mid)
    t = 0.5 * (lo + hi)
    foot = a2 * q / (a2 + t[:, None])
    dist = np.linalg.norm(q - foot, axis=1)
    inside = ((q / a) ** 2).sum(axis=1) < 1.0
    return np.where(inside, -dist, dist)
