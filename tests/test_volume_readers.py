"""Volume readers: DICOM series (order, rescale, gaps, mixed series, privacy), NIfTI, NRRD,
MetaImage, .npy and raw, with their world geometry."""

from __future__ import annotations

import gzip
import json
import logging
import zipfile
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from pydicom.dataset import FileDataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from lattice_core.volume import Volume, VolumeError, read_nrrd, read_volume, write_nrrd
from lattice_core.volume.data import spacing_affine

PHI = {
    "PatientName": "Doe^Jane",
    "PatientID": "SECRET-4711",
    "PatientBirthDate": "19700101",
    "InstitutionName": "Saint Nobody Hospital",
    "ReferringPhysicianName": "House^Gregory",
    "AccessionNumber": "ACC-99887",
}


def write_series(
    folder: Path,
    volume: np.ndarray,
    *,
    spacing=(0.8, 0.9),
    step=2.5,
    origin=(-100.0, -120.0, 30.0),
    slope=1.0,
    intercept=-1024.0,
    series_uid: str | None = None,
    series_number: int = 3,
    order=None,
    skip=(),
    modality="CT",
    name="slice",
) -> list[Path]:
    """One DICOM file per slice of ``volume`` (I, J, K) in the LPS axial orientation.

    Stored values are (HU - intercept) / slope. ``order`` shuffles the file names, ``skip``
    leaves slices out. Every file carries patient-identifying fields (:data:`PHI`).
    """
    folder.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    study_uid = generate_uid()
    n = volume.shape[2]
    order = list(range(n)) if order is None else order
    paths = []
    for file_no, k in enumerate(order):
        if k in skip:
            continue
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        path = folder / f"{name}{file_no:03d}.dcm"
        ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
        for key, value in PHI.items():
            setattr(ds, key, value)
        ds.SOPClassUID = meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.SeriesNumber = series_number
        ds.InstanceNumber = file_no + 1  # deliberately unrelated to the position
        ds.Modality = modality
        ds.Rows, ds.Columns = volume.shape[1], volume.shape[0]
        ds.PixelSpacing = [spacing[0], spacing[1]]  # row spacing (j), column spacing (i)
        ds.SliceThickness = step
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.ImagePositionPatient = [origin[0], origin[1], origin[2] + k * step]
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 0
        ds.WindowCenter, ds.WindowWidth = 40, 400
        stored = np.rint((volume[:, :, k].T - intercept) / slope).astype(np.uint16)
        ds.PixelData = stored.tobytes()
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths


@pytest.fixture
def hu_volume() -> np.ndarray:
    rng = np.random.default_rng(7)
    # Even HU values, so that RescaleSlope 2 stores them exactly.
    return 2 * np.rint(rng.uniform(-500, 1000, size=(12, 10, 6))).astype(np.float32)


def assert_no_phi(*texts: str) -> None:
    for text in texts:
        for value in PHI.values():
            for part in value.split("^"):
                assert part not in text, f"{part!r} leaked into {text[:200]!r}"


# -- DICOM ------------------------------------------------------------------------------------


def test_dicom_series_in_shuffled_order_reads_hu_and_geometry(tmp_path, hu_volume, caplog):
    order = [3, 0, 5, 1, 4, 2]
    write_series(tmp_path / "ct", hu_volume, order=order, slope=2.0, intercept=-1024.0)
    with caplog.at_level(logging.DEBUG):
        volume = read_volume(tmp_path / "ct")
    np.testing.assert_array_equal(volume.data, hu_volume)
    assert volume.modality == "CT"
    expected = np.eye(4)
    expected[:3, :3] = np.diag([0.9, 0.8, 2.5])  # i: column spacing, j: row spacing, k: step
    expected[:3, 3] = [-100.0, -120.0, 30.0]
    np.testing.assert_allclose(volume.affine, expected, atol=1e-9)
    np.testing.assert_allclose(volume.index_to_world([[2, 3, 4]]), [[-98.2, -117.6, 40.0]])
    assert volume.metadata["space"] == "LPS"
    assert volume.metadata["rescaled"] is True
    assert volume.metadata["window"] == [40.0, 400.0]
    assert_no_phi(repr(volume), str(volume), json.dumps(dict(volume.metadata)), caplog.text)


def test_dicom_zip_reads_like_the_folder(tmp_path, hu_volume):
    paths = write_series(tmp_path / "ct", hu_volume, order=[5, 4, 3, 2, 1, 0])
    archive = tmp_path / "ct.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for p in paths:
            zf.write(p, f"export/{p.name}")
        zf.writestr("export/README.txt", "not a DICOM file")
    volume = read_volume(archive)
    np.testing.assert_array_equal(volume.data, hu_volume)
    assert volume.metadata["skipped_files"] == 1


def test_dicom_missing_slice_is_refused_or_interpolated(tmp_path, hu_volume):
    write_series(tmp_path / "ct", hu_volume, skip=(2,))
    with pytest.raises(VolumeError, match=r"1 slice\(s\) missing.*32\.500 and 37\.500 mm") as err:
        read_volume(tmp_path / "ct")
    assert_no_phi(str(err.value))
    volume = read_volume(tmp_path / "ct", fill_missing=True)
    assert volume.shape == hu_volume.shape
    assert volume.metadata["interpolated_slices"] == [2]
    np.testing.assert_allclose(volume.data[:, :, 2], (hu_volume[:, :, 1] + hu_volume[:, :, 3]) / 2)
    np.testing.assert_array_equal(
        volume.data[:, :, [0, 1, 3, 4, 5]], hu_volume[:, :, [0, 1, 3, 4, 5]]
    )
    assert volume.spacing[2] == pytest.approx(2.5)


def test_dicom_mixed_series_is_refused_with_series_numbers(tmp_path, hu_volume):
    write_series(tmp_path / "mix", hu_volume, series_number=3)
    write_series(tmp_path / "mix", hu_volume[:, :, :2], series_number=7, name="other")
    with pytest.raises(VolumeError, match=r"mixed series, 2 image series.*SeriesNumber 3: 6 files"):
        read_volume(tmp_path / "mix")
    try:
        read_volume(tmp_path / "mix")
    except VolumeError as exc:
        assert_no_phi(str(exc))
        assert "1.2." not in str(exc)  # no UIDs either
    assert read_volume(tmp_path / "mix", series=7).shape == (12, 10, 2)
    with pytest.raises(VolumeError, match="available SeriesNumbers: 3, 7"):
        read_volume(tmp_path / "mix", series=9)


def test_dicom_same_uid_with_different_geometry_is_refused(tmp_path, hu_volume):
    uid = generate_uid()
    write_series(tmp_path / "bad", hu_volume[:, :, :3], series_uid=uid)
    write_series(
        tmp_path / "bad", hu_volume[:, :, :3], series_uid=uid, spacing=(0.5, 0.5), name="b",
        origin=(-100.0, -120.0, 60.0),
    )  # fmt: skip
    with pytest.raises(VolumeError, match=r"mixed series: .* PixelSpacing"):
        read_volume(tmp_path / "bad")


def test_dicom_duplicate_positions_and_irregular_spacing(tmp_path, hu_volume):
    uid = generate_uid()
    write_series(tmp_path / "dup", hu_volume[:, :, :3], series_uid=uid)
    write_series(tmp_path / "dup", hu_volume[:, :, :1], series_uid=uid, name="echo2")
    with pytest.raises(VolumeError, match=r"same slice position 30\.000 mm"):
        read_volume(tmp_path / "dup")
    uid = generate_uid()
    write_series(tmp_path / "irr", hu_volume[:, :, :3], series_uid=uid)
    write_series(tmp_path / "irr", hu_volume[:, :, :1], series_uid=uid, name="x",
                 origin=(-100.0, -120.0, 30.0 + 3 * 2.5 + 1.1))  # fmt: skip
    with pytest.raises(VolumeError, match="irregular slice spacing"):
        read_volume(tmp_path / "irr")


def test_dicom_errors_name_the_problem(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hello")
    with pytest.raises(VolumeError, match="no DICOM image"):
        read_volume(tmp_path / "empty")
    with pytest.raises(VolumeError, match="no such file or folder"):
        read_volume(tmp_path / "absent.nii")


# -- NIfTI ------------------------------------------------------------------------------------


def oblique_affine() -> np.ndarray:
    angle = np.deg2rad(20)
    rot = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([0.7, 0.8, 2.0])
    affine[:3, 3] = [10.0, -20.0, 5.0]
    return affine


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_nifti_round_trip(tmp_path, suffix):
    data = np.arange(5 * 6 * 7, dtype=np.int16).reshape(5, 6, 7)
    nib.save(nib.Nifti1Image(data, oblique_affine()), tmp_path / f"v{suffix}")
    volume = read_volume(tmp_path / f"v{suffix}")
    np.testing.assert_array_equal(volume.data, data)
    np.testing.assert_allclose(volume.affine, oblique_affine(), atol=1e-6)
    assert volume.metadata["space"] == "RAS"


def test_nifti_in_metres_is_scaled_to_mm(tmp_path):
    image = nib.Nifti1Image(np.zeros((3, 3, 3), np.float32), np.diag([0.001, 0.001, 0.002, 1]))
    image.header.set_xyzt_units("meter")
    nib.save(image, tmp_path / "m.nii")
    np.testing.assert_allclose(read_volume(tmp_path / "m.nii").spacing, [1.0, 1.0, 2.0])


def test_nifti_with_several_volumes_is_refused(tmp_path):
    nib.save(nib.Nifti1Image(np.zeros((3, 3, 3, 2), np.float32), np.eye(4)), tmp_path / "t.nii")
    with pytest.raises(VolumeError, match=r"shape \(3, 3, 3, 2\)"):
        read_volume(tmp_path / "t.nii")


# -- NRRD -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "encoding", "detached"),
    [("v.nrrd", "gzip", False), ("v.nrrd", "raw", False), ("v.nhdr", "raw", True),
     ("v.nhdr", "gzip", True)],
)  # fmt: skip
def test_nrrd_round_trip(tmp_path, name, encoding, detached):
    data = np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6) - 50
    volume = Volume(data, oblique_affine(), "CT", {"space": "LPS"})
    written = write_nrrd(tmp_path / name, volume, encoding=encoding, detached=detached)
    assert len(written) == (2 if detached else 1)
    back = read_volume(tmp_path / name)
    np.testing.assert_array_equal(back.data, data)
    np.testing.assert_allclose(back.affine, oblique_affine(), atol=1e-12)
    assert back.metadata["space"] == "left-posterior-superior"


def test_nrrd_detached_slice_files_like_headsq(tmp_path):
    data = np.arange(3 * 4 * 5, dtype="<i2").reshape(3, 4, 5)
    for k in range(5):  # one file per slice, first axis fastest, numbered from 1
        (tmp_path / f"q.{k + 1}").write_bytes(np.ascontiguousarray(data[:, :, k].T).tobytes())
    (tmp_path / "q.nhdr").write_text(
        "NRRD0004\n# a comment\ndimension: 3\nsizes: 3 4 5\nspacings: 3.2 3.2 1.5\n"
        "endian: little\ntype: short\nencoding: raw\nspace: 3D-left-handed\n"
        "data file: q.%d 1 5 1\n"
    )
    volume = read_nrrd(tmp_path / "q.nhdr")
    np.testing.assert_array_equal(volume.data, data)
    np.testing.assert_allclose(volume.spacing, [3.2, 3.2, 1.5])
    (tmp_path / "l.nhdr").write_text(
        "NRRD0004\ndimension: 3\nsizes: 3 4 5\ntype: int16\nendian: little\nencoding: raw\n"
        "space directions: (0,1,0) (2,0,0) (0,0,3)\nspace origin: (1,2,3)\ndata file: LIST\n"
        + "".join(f"q.{k + 1}\n" for k in range(5))
    )
    listed = read_nrrd(tmp_path / "l.nhdr")
    np.testing.assert_array_equal(listed.data, data)
    np.testing.assert_allclose(listed.index_to_world([[1, 1, 1]]), [[3.0, 3.0, 6.0]])


def test_nrrd_big_endian_and_byte_skip(tmp_path):
    data = np.arange(24, dtype=">u2").reshape(2, 3, 4)  # (I, J, K); the file runs I fastest
    payload = b"JUNK" + np.ascontiguousarray(data.transpose(2, 1, 0)).tobytes()
    header = "NRRD0004\ndimension: 3\nsizes: 2 3 4\ntype: ushort\nendian: big\nencoding: raw\n"
    (tmp_path / "b.nhdr").write_text(header + "byte skip: 4\ndata file: b.raw\n")
    (tmp_path / "b.raw").write_bytes(payload)
    np.testing.assert_array_equal(read_nrrd(tmp_path / "b.nhdr").data, data)
    (tmp_path / "c.nhdr").write_text(header + "byte skip: -1\ndata file: b.raw\n")
    np.testing.assert_array_equal(read_nrrd(tmp_path / "c.nhdr").data, data)


GOOD = "NRRD0004\ndimension: 3\nsizes: 2 2 2\ntype: float\nendian: little\nencoding: raw\n\n"


@pytest.mark.parametrize(
    ("header", "payload", "message"),
    [
        ("NRRX0004\n", b"", "not a NRRD file"),
        (GOOD.replace("sizes: 2 2 2\n", ""), b"\0" * 32, "'sizes' is missing"),
        (GOOD.replace("float", "complex"), b"\0" * 32, "not a supported sample type"),
        (GOOD.replace("raw", "jpeg"), b"\0" * 32, "'encoding: jpeg' is not supported"),
        (GOOD, b"\0" * 20, "holds 5 samples where 'sizes' needs 8"),
        (GOOD.replace("raw", "gzip"), b"not gzip", "cannot be decompressed"),
        (GOOD.replace("dimension: 3", "dimension: 2").replace("2 2 2", "2 2"), b"", "dimension 2"),
        (GOOD.replace("\n\n", "\nspace directions: (1,0,0) (0,1,0)\n\n"), b"\0" * 32,
         "three 3-vectors"),
        (GOOD.replace("\n\n", "\nbadline\n\n"), b"\0" * 32, "malformed header line"),
    ],
    ids=["magic", "no-sizes", "type", "encoding", "short", "gzip", "2d", "directions", "line"],
)  # fmt: skip
def test_nrrd_rejects_bad_files(tmp_path, header, payload, message):
    path = tmp_path / "bad.nrrd"
    path.write_bytes(header.encode() + payload)
    with pytest.raises(VolumeError, match=message):
        read_nrrd(path)


# -- MetaImage, npy, raw ----------------------------------------------------------------------


def test_metaimage_geometry_follows_itk_transform_matrix(tmp_path):
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    np.ascontiguousarray(data.transpose(2, 1, 0)).tofile(tmp_path / "d.raw")
    (tmp_path / "d.mhd").write_text(
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
        "CompressedData = False\nTransformMatrix = 0 1 0 -1 0 0 0 0 1\nOffset = 10 20 30\n"
        "AnatomicalOrientation = RAI\nElementSpacing = 0.5 0.7 2\nDimSize = 4 5 6\n"
        "ElementType = MET_SHORT\nElementDataFile = d.raw\n"
    )
    for path in (tmp_path / "d.mhd", tmp_path / "d.raw"):
        volume = read_volume(path)
        np.testing.assert_array_equal(volume.data, data)
        # Row r of TransformMatrix is the world direction of index axis r (ITK's convention).
        np.testing.assert_allclose(volume.index_to_world([[1, 0, 0]]), [[10.0, 20.5, 30.0]])
        np.testing.assert_allclose(volume.index_to_world([[0, 1, 0]]), [[9.3, 20.0, 30.0]])
        np.testing.assert_allclose(volume.index_to_world([[0, 0, 1]]), [[10.0, 20.0, 32.0]])


def test_metaimage_mha_written_by_vtk(tmp_path):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    data = np.arange(3 * 4 * 5, dtype=np.float32).reshape(3, 4, 5)
    image = vtk.vtkImageData()
    image.SetDimensions(3, 4, 5)
    image.SetSpacing(1.5, 2.0, 2.5)
    image.SetOrigin(-1.0, 0.0, 4.0)
    image.GetPointData().SetScalars(numpy_to_vtk(data.transpose(2, 1, 0).ravel(), deep=True))
    writer = vtk.vtkMetaImageWriter()
    writer.SetFileName(str(tmp_path / "v.mha"))
    writer.SetInputData(image)
    writer.Write()
    volume = read_volume(tmp_path / "v.mha")
    np.testing.assert_array_equal(volume.data, data)
    np.testing.assert_allclose(volume.affine[:3, :3], np.diag([1.5, 2.0, 2.5]))
    np.testing.assert_allclose(volume.origin, [-1.0, 0.0, 4.0])


def test_npy_and_raw_need_spacing(tmp_path):
    data = np.random.default_rng(1).normal(size=(4, 5, 6)).astype(np.float32)
    np.save(tmp_path / "v.npy", data)
    with pytest.raises(VolumeError, match="give spacing"):
        read_volume(tmp_path / "v.npy")
    volume = read_volume(tmp_path / "v.npy", spacing=(0.5, 0.5, 2.0), modality="MR")
    np.testing.assert_array_equal(volume.data, data)
    assert volume.modality == "MR"
    np.testing.assert_allclose(volume.spacing, [0.5, 0.5, 2.0])
    np.ascontiguousarray(data.transpose(2, 1, 0)).tofile(tmp_path / "bare.raw")
    with pytest.raises(VolumeError, match="needs shape"):
        read_volume(tmp_path / "bare.raw", spacing=(1, 1, 1))
    raw = read_volume(tmp_path / "bare.raw", spacing=(1, 1, 1), shape=(4, 5, 6), dtype="float32")
    np.testing.assert_array_equal(raw.data, data)
    with pytest.raises(VolumeError, match="spacing is only for"):
        nib.save(nib.Nifti1Image(data, np.eye(4)), tmp_path / "v.nii")
        read_volume(tmp_path / "v.nii", spacing=(1, 1, 1))


# -- the Volume value -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"data": np.zeros((3, 3))}, "must be 3D"),
        ({"affine": np.zeros((4, 4))}, "last row"),
        ({"affine": np.diag([1.0, 0.0, 1.0, 1.0])}, "singular"),
        ({"affine": np.diag([np.nan, 1.0, 1.0, 1.0])}, "non-finite"),
        ({"modality": "PET"}, "modality='PET'"),
        ({"metadata": {"PatientName": "x"}}, "may identify a patient"),
        ({"metadata": {"series_uid": "1.2.3"}}, "may identify"),
        ({"metadata": {"when": object()}}, "not JSON-serialisable"),
    ],
    ids=["2d", "last-row", "singular", "nan", "modality", "patient", "uid", "json"],
)
def test_volume_rejects_bad_values(kwargs, message):
    args = {"data": np.zeros((2, 2, 2)), "affine": np.eye(4), "modality": "CT", "metadata": {}}
    args.update(kwargs)
    with pytest.raises(VolumeError, match=message):
        Volume(**args)


def test_volume_is_read_only_and_maps_both_ways():
    volume = Volume(np.zeros((2, 3, 4)), spacing_affine((1.0, 2.0, 3.0), (5.0, 6.0, 7.0)))
    with pytest.raises(ValueError, match="read-only"):
        volume.data[0, 0, 0] = 1
    points = np.array([[0.5, 1.0, 2.5], [1.0, 2.0, 3.0]])
    np.testing.assert_allclose(volume.world_to_index(volume.index_to_world(points)), points)
    np.testing.assert_allclose(volume.world_bounds(), [[5, 6, 7], [6, 10, 16]])


def test_gzip_payload_is_deterministic(tmp_path):
    volume = Volume(np.ones((2, 2, 2), np.uint8), np.eye(4))
    write_nrrd(tmp_path / "a.nrrd", volume)
    write_nrrd(tmp_path / "b.nrrd", volume)
    assert (tmp_path / "a.nrrd").read_bytes() == (tmp_path / "b.nrrd").read_bytes()
    assert gzip.decompress((tmp_path / "a.nrrd").read_bytes().split(b"\n\n", 1)[1]) == b"\1" * 8
