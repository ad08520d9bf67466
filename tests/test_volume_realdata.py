"""Real volumes from ../shared/data/volumes (skipped when absent): headsq and a 3-slice MR."""

from __future__ import annotations

import numpy as np
import pytest

from lattice_core.volume import VolumeError, read_volume, reconstruct_surface_with_info

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def headsq(shared_data):
    return read_volume(shared_data / "volumes" / "headsq" / "quarter.nhdr")


def test_headsq_reads_with_its_geometry(headsq, shared_data):
    import pyvista as pv

    assert headsq.shape == (64, 64, 93) and headsq.data.dtype == np.int16
    np.testing.assert_allclose(headsq.spacing, [3.2, 3.2, 1.5])
    assert headsq.metadata["space"] == "3D-left-handed"
    assert (int(headsq.data.min()), int(headsq.data.max())) == (0, 3926)
    reference = pv.read(shared_data / "volumes" / "headsq" / "quarter.nhdr")
    values = np.asarray(reference.point_data[reference.point_data.keys()[0]])
    # VTK's image readers put the first row at the bottom (FileLowerLeft off): j is mirrored.
    np.testing.assert_array_equal(
        values.reshape(93, 64, 64).transpose(2, 1, 0)[:, ::-1], headsq.data
    )


@pytest.mark.parametrize(
    ("level", "min_faces"), [(500, 50_000), (1150, 60_000)], ids=["skin", "bone"]
)
def test_headsq_skin_and_bone_surfaces(headsq, level, min_faces):
    dense = reconstruct_surface_with_info(headsq, threshold=level, largest=False)
    mesh = dense.info["mesh"]
    assert mesh["closed"] and mesh["faces"] >= min_faces
    lo, hi = np.array(dense.info["bounds_mm"])
    # The scan's voxel extent is 64*3.2 x 64*3.2 x 93*1.5 mm starting half a voxel before 0.
    box_lo = np.array([-1.6, -1.6, -0.75])
    box_hi = box_lo + np.array([64 * 3.2, 64 * 3.2, 93 * 1.5])
    assert (lo >= box_lo - 1e-6).all() and (hi <= box_hi + 1e-6).all()
    # The head runs through the top and bottom of the scan: capped exactly at the field's edge.
    assert lo[2] == pytest.approx(box_lo[2]) and hi[2] == pytest.approx(box_hi[2])
    extent = hi - lo
    assert (extent[:2] > 0.6 * 64 * 3.2).all()
    if level == 500:  # the skin is the outer hull of the head
        bone = reconstruct_surface_with_info(headsq, threshold=1150, largest=False)
        b_lo, b_hi = np.array(bone.info["bounds_mm"])
        assert (lo[:2] <= b_lo[:2]).all() and (hi[:2] >= b_hi[:2]).all()


def test_three_slice_mr_geometry_and_refusal(shared_data):
    volume = read_volume(shared_data / "volumes" / "tcia_cptac_sar_mr_3slices.zip")
    assert volume.shape == (512, 512, 3) and volume.modality == "MR"
    np.testing.assert_allclose(volume.spacing, [0.9765625, 0.9765625, 12.0])
    np.testing.assert_allclose(volume.index_to_world([[0, 0, 0]]), [[-250.0, -250.0, -12.0]])
    np.testing.assert_allclose(volume.index_to_world([[0, 0, 2]]), [[-250.0, -250.0, 12.0]])
    assert volume.metadata["slice_thickness_mm"] == 8.0
    with pytest.raises(VolumeError, match=r"3 slices 12 mm apart.*0\.9766 mm pixels"):
        reconstruct_surface_with_info(volume, preset="skin")
    # Tiling the slice contours is the way for such a stack: 3 slabs, each 12 mm thick.
    dense = reconstruct_surface_with_info(volume, preset="skin", method="contours")
    assert dense.info["mesh"]["closed"] and dense.info["slices"] == 3
    lo, hi = dense.info["bounds_mm"]
    assert lo[2] == pytest.approx(-18.0) and hi[2] == pytest.approx(18.0)
