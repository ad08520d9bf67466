"""Slice images and their placement in world (model) coordinates."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from lattice_core.volume import Volume, VolumeError, extract_slice, write_slice_png


@pytest.fixture
def volume() -> Volume:
    data = np.arange(6 * 5 * 4, dtype=np.float32).reshape(6, 5, 4)
    affine = np.array(
        [[0.0, 0.8, 0.0, -10.0], [0.7, 0.0, 0.0, 5.0], [0.0, 0.0, 2.5, 30.0], [0, 0, 0, 1]]
    )
    return Volume(data, affine, "CT", {"space": "LPS", "window": [40.0, 400.0]})


def pixel_world(image, col, row):
    return image.pixel_to_world @ np.array([col, row, 0.0, 1.0])


def test_axial_slice_pixels_and_placement(volume):
    image = extract_slice(volume, axis="z", index=2, window=(50.0, 100.0))
    assert image.values.shape == (5, 6)  # rows along j, columns along i
    np.testing.assert_array_equal(image.values, volume.data[:, :, 2].T)
    for col, row in [(0, 0), (5, 0), (3, 4)]:
        np.testing.assert_allclose(
            pixel_world(image, col, row)[:3], volume.index_to_world([[col, row, 2]])[0]
        )
    np.testing.assert_allclose(image.pixel_to_world[:3, 2], [0, 0, 1])
    assert image.position_mm == pytest.approx(35.0)
    np.testing.assert_allclose(image.corners[0], volume.index_to_world([[-0.5, -0.5, 2]])[0])
    np.testing.assert_allclose(image.corners[2], volume.index_to_world([[5.5, 4.5, 2]])[0])
    # Window (50, 100): 0 -> black, 100 -> white, linear between.
    expected = np.clip(np.rint((image.values - 0.0) / 100.0 * 255), 0, 255)
    np.testing.assert_array_equal(image.pixels, expected.astype(np.uint8))


def test_coronal_slice_has_superior_up(volume):
    image = extract_slice(volume, axis="y", index=1)
    assert image.values.shape == (4, 6)  # rows along k, columns along i
    top, bottom = pixel_world(image, 0, 0)[2], pixel_world(image, 0, 3)[2]
    assert top > bottom
    np.testing.assert_array_equal(image.values, volume.data[:, 1, ::-1].T)
    assert image.window == (40.0, 400.0)  # from the file's metadata


def test_slice_by_position_takes_the_nearest(volume):
    assert extract_slice(volume, axis="z", position_mm=35.9).index == 2
    assert extract_slice(volume, axis="k", position_mm=29.0).index == 0
    with pytest.raises(VolumeError, match=r"outside the volume along z \(slices from 30.000"):
        extract_slice(volume, axis="z", position_mm=50.0)


def test_png_and_sidecar(volume, tmp_path):
    image = extract_slice(volume, axis="x", index=3)
    png, sidecar = write_slice_png(image, tmp_path / "s.png", volume)
    np.testing.assert_array_equal(np.asarray(Image.open(png)), image.pixels)
    record = json.loads(sidecar.read_text())
    assert record["image"] == "s.png" and record["axis"] == "x" and record["index"] == 3
    assert (record["width"], record["height"]) == (5, 4)
    np.testing.assert_allclose(record["pixel_to_world"], image.pixel_to_world)
    np.testing.assert_allclose(record["corners_mm"]["bottom_left"], image.corners[3])
    assert record["space"] == "LPS" and record["modality"] == "CT"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"index": 4}, r"index=4 is outside 0..3"),
        ({"index": 1, "position_mm": 3.0}, "exactly one of index and position_mm"),
        ({}, "exactly one of index and position_mm"),
        ({"index": 1, "window": (0.0, 0.0)}, "width > 0"),
        ({"index": 1, "axis": "t"}, "axis='t'"),
    ],
    ids=["index", "both", "neither", "window", "axis"],
)
def test_slice_rejects_bad_requests(volume, kwargs, message):
    with pytest.raises(VolumeError, match=message):
        extract_slice(volume, **{"axis": "z", **kwargs})


def test_only_png_is_written(volume, tmp_path):
    with pytest.raises(VolumeError, match=r"written as \.png"):
        write_slice_png(extract_slice(volume, index=0), tmp_path / "s.jpg", volume)
