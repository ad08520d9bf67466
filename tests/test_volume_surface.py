"""Dense surfaces from the head phantom against its analytic surfaces; segmentation options;
Taubin smoothing; refusal of grids too coarse for marching cubes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lattice_core.volume import (
    Volume,
    VolumeError,
    head_phantom,
    reconstruct_surface,
    reconstruct_surface_with_info,
    segment,
    taubin_smooth,
)
from lattice_core.volume.data import spacing_affine
from lattice_core.volume.phantom import BONE_LEVEL, SKIN_LEVEL
from lattice_core.volume.reconstruct import check_sampling
from lattice_core.volume.surface import check_closed, signed_volume

VOXEL = 2.0  # mm, isotropic phantom grid below


@pytest.fixture(scope="module")
def phantom():
    return head_phantom((100, 120, 120), field_of_view=(200.0, 240.0, 240.0), seed=3)


def distances(geometry, surface, vertices):
    return np.abs(geometry.distance(surface, vertices))


@pytest.mark.parametrize(
    ("surface", "options", "components", "euler", "rms_voxels"),
    [
        ("skin", {"threshold": SKIN_LEVEL, "fill_cavities": True}, 1, 2, 0.1),
        ("skin_with_cavity", {"threshold": SKIN_LEVEL}, 2, 4, 0.1),
        ("bone", {"threshold": BONE_LEVEL, "largest": False}, 2, 4, 0.1),
        # Presets are not the phantom's mid levels: the surface sits a fraction of a voxel off.
        ("skin", {"preset": "skin", "fill_cavities": True}, 1, 2, 0.5),
        ("bone", {"preset": "bone", "largest": False}, 2, 4, 0.5),
    ],
    ids=["skin-filled", "skin-cavity", "bone", "skin-preset", "bone-preset"],
)
def test_phantom_surface_within_a_voxel_of_the_analytic_surface(
    phantom, surface, options, components, euler, rms_voxels
):
    volume, geometry = phantom
    dense = reconstruct_surface_with_info(volume, **options)
    d = distances(geometry, surface, dense.vertices)
    rms = np.sqrt((d**2).mean())
    assert d.max() <= VOXEL, f"max distance {d.max():.3f} mm"
    assert rms <= rms_voxels * VOXEL, f"RMS {rms:.3f} mm"
    mesh = dense.info["mesh"]
    assert mesh["closed"]
    assert (mesh["components"], mesh["euler"]) == (components, euler)
    assert signed_volume(dense.vertices, dense.faces) > 0


def test_skin_encloses_the_ellipsoid_volume(phantom):
    volume, geometry = phantom
    vertices, faces = reconstruct_surface(volume, threshold=SKIN_LEVEL, fill_cavities=True)
    a, b, c = geometry.skin_axes
    assert signed_volume(vertices, faces) == pytest.approx(4 / 3 * np.pi * a * b * c, rel=0.005)


def test_smoothing_keeps_the_surface_on_the_analytic_one(phantom):
    volume, geometry = phantom
    raw = reconstruct_surface(volume, threshold=SKIN_LEVEL, fill_cavities=True, smoothing=0)
    smooth = reconstruct_surface(volume, threshold=SKIN_LEVEL, fill_cavities=True)
    assert len(raw[0]) == len(smooth[0])
    # Smoothing must not pull the surface off the analytic one (Taubin does not shrink).
    rms_raw = np.sqrt((distances(geometry, "skin", raw[0]) ** 2).mean())
    rms_smooth = np.sqrt((distances(geometry, "skin", smooth[0]) ** 2).mean())
    assert rms_smooth <= rms_raw * 1.1


def test_seed_selects_the_mandible_and_largest_the_skull(phantom):
    volume, geometry = phantom
    tooth = geometry.teeth[5][:3]
    mandible = reconstruct_surface_with_info(volume, threshold=BONE_LEVEL, seed=tooth)
    assert mandible.info["kept"] == "seed"
    assert distances(geometry, "mandible", mandible.vertices).max() <= VOXEL
    skull = reconstruct_surface_with_info(volume, threshold=BONE_LEVEL)
    assert skull.info["kept"] == "largest" and skull.info["components_found"] == 2
    assert distances(geometry, "skull", skull.vertices).max() <= VOXEL
    assert skull.info["voxels"] > mandible.info["voxels"]


def test_oblique_mirrored_grid_gives_an_outward_surface_in_world_mm():
    angle = np.deg2rad(25)
    rot = np.array(
        [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    )
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([2.5, -2.5, 2.5])  # negative determinant: mirrored indices
    affine[:3, 3] = rot @ np.array([-120.0, 120.0, -120.0])
    volume, geometry = head_phantom((96, 96, 96), affine=affine, seed=1)
    assert volume.mirrored
    vertices, faces = reconstruct_surface(volume, threshold=SKIN_LEVEL, fill_cavities=True)
    assert signed_volume(vertices, faces) > 0
    d = distances(geometry, "skin", vertices)
    assert d.max() <= 2.5 and np.sqrt((d**2).mean()) <= 1.25


def test_structure_cut_by_the_volume_border_still_gives_a_closed_surface():
    # 120 mm along z: the head (220 mm tall) runs through the top and bottom of the field.
    volume, geometry = head_phantom((80, 96, 48), field_of_view=(200.0, 240.0, 120.0))
    dense = reconstruct_surface_with_info(volume, threshold=SKIN_LEVEL, fill_cavities=True)
    assert dense.info["mesh"]["closed"]
    assert dense.info["mesh"]["components"] == 1
    lo, hi = dense.info["bounds_mm"]
    # The caps lie on the edges of the scanned field (half a voxel beyond the last samples).
    assert lo[2] == pytest.approx(-60.0, abs=0.3) and hi[2] == pytest.approx(60.0, abs=0.3)
    side = dense.vertices[np.abs(dense.vertices[:, 2]) < 55]
    assert distances(geometry, "skin", side).max() <= 2.5


def test_anisotropic_grid_stays_within_a_slice(phantom):
    volume, geometry = head_phantom((100, 120, 60), field_of_view=(200.0, 240.0, 240.0))
    vertices, _ = reconstruct_surface(volume, threshold=BONE_LEVEL, largest=False)
    d = distances(geometry, "bone", vertices)
    assert d.max() <= 4.0 and np.sqrt((d**2).mean()) <= 1.0


def test_taubin_keeps_the_size_of_a_noisy_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    rng = np.random.default_rng(0)
    noisy = sphere.vertices + rng.normal(0, 0.2, sphere.vertices.shape)
    smoothed = taubin_smooth(noisy, sphere.faces, iterations=10)
    radius = np.linalg.norm(smoothed, axis=1)
    assert radius.mean() == pytest.approx(10.0, rel=0.01)
    assert radius.std() < 0.5 * np.linalg.norm(noisy, axis=1).std()
    fixed = np.zeros(len(noisy), dtype=bool)
    fixed[:10] = True
    held = taubin_smooth(noisy, sphere.faces, iterations=3, fixed=fixed)
    np.testing.assert_array_equal(held[:10], noisy[:10])
    with pytest.raises(VolumeError, match="0 < lam < -mu"):
        taubin_smooth(noisy, sphere.faces, lam=0.6, mu=-0.5)


def test_sparse_slices_are_refused_for_marching_cubes():
    volume = Volume(np.zeros((64, 64, 3), np.float32), spacing_affine((0.977, 0.977, 12.0)), "MR")
    with pytest.raises(VolumeError, match=r"3 slices 12 mm apart.*0\.977 mm pixels") as err:
        check_sampling(volume)
    assert "--method contours" in str(err.value)
    with pytest.raises(VolumeError, match="only 3 slices"):
        reconstruct_surface(volume, threshold=1.0)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({}, "exactly one of threshold, preset and contours"),
        ({"threshold": 1.0, "preset": "bone"}, r"\(got threshold, preset\)"),
        ({"threshold": 1.0, "method": "voxels"}, "method='voxels'"),
        ({"threshold": 5000.0}, "no voxel reaches the level 5000"),
        ({"threshold": 0.0, "seed": (900.0, 0.0, 0.0)}, "outside the volume"),
        ({"threshold": BONE_LEVEL, "seed": (0.0, 0.0, 0.0)}, "is not in the structure"),
        ({"preset": "lung"}, "preset='lung'"),
        ({"threshold": float("nan")}, "not finite"),
    ],
    ids=["none", "two", "method", "empty", "seed-out", "seed-miss", "preset", "nan"],
)
def test_reconstruct_surface_rejects_bad_options(phantom, options, message):
    with pytest.raises(VolumeError, match=message):
        reconstruct_surface(phantom[0], **options)


def test_presets_need_a_modality():
    volume = Volume(np.zeros((8, 8, 8), np.int16), np.eye(4))
    with pytest.raises(VolumeError, match="modality is unknown"):
        segment(volume, preset="bone")
    mr = Volume(np.arange(512, dtype=np.float32).reshape(8, 8, 8), np.eye(4), "MR")
    assert segment(mr, preset="skin").level == pytest.approx(0.2 * np.percentile(mr.data, 99))


def test_check_closed_sees_holes_and_flips():
    box = trimesh.creation.box()
    assert check_closed(box.vertices, box.faces)["closed"]
    assert check_closed(box.vertices, box.faces[1:])["boundary_edges"] == 3
    flipped = box.faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert not check_closed(box.vertices, flipped)["closed"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("surface", "options"),
    [
        ("skin", {"threshold": SKIN_LEVEL, "fill_cavities": True}),
        ("mandible", {"threshold": BONE_LEVEL, "seed": (0.0, -65.0, -55.0)}),
    ],
    ids=["skin", "mandible"],
)
def test_reconstructed_lattice_surface_within_a_voxel_of_the_analytic_surface(
    phantom, surface, options
):
    import lattice_core as lc
    from lattice_core.volume.reconstruct import reconstruct

    volume, geometry = phantom
    mesh = reconstruct(volume, tolerance=0.001, **options)
    assert not mesh.topology.edge_boundary.any()  # a closed lattice
    tri = lc.round_mesh(mesh).tessellate(8)
    d = distances(geometry, surface, tri.vertices)
    assert d.max() <= VOXEL, f"max distance {d.max():.3f} mm"
    assert np.sqrt((d**2).mean()) <= 0.5 * VOXEL
