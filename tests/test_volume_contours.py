"""Slice contours (marching squares, character points) and the contour-stack surface."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lattice_core.volume import (
    Volume,
    VolumeError,
    character_point_contours,
    head_phantom,
    reconstruct_surface_with_info,
    segment,
    segmentation_contours,
    tile_contour_stack,
)
from lattice_core.volume.data import spacing_affine
from lattice_core.volume.phantom import SKIN_LEVEL
from lattice_core.volume.surface import check_closed, signed_volume

GRID = Volume(np.zeros((64, 64, 40), np.int16), spacing_affine((1.0, 1.0, 2.0), (-32, -32, 0)))


def circle(cx, cy, r, z, n=8, phase=0.0, clockwise=False):
    """``n`` clicked points on a circle in world mm (GRID: index z = world z / 2)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    t = t[::-1] if clockwise else t
    return [[cx + r * np.cos(a), cy + r * np.sin(a), z] for a in t]


def stack_surface(slices, volume=GRID):
    return tile_contour_stack(character_point_contours({"slices": slices}, volume))


def sphere_slices(radius=15.0, rng=None):
    rng = rng or np.random.default_rng(0)
    out = []
    for k in range(1, 20):
        z = 2.0 * k
        r2 = radius**2 - (z - 20.0) ** 2
        if r2 > 4:
            out.append({"contours": [circle(0, 0, np.sqrt(r2), z, 8, rng.uniform(0, 1))]})
    return out


def test_character_points_give_a_closed_sphere(tmp_path):
    vertices, faces = stack_surface(sphere_slices())
    info = check_closed(vertices, faces)
    assert info["closed"] and info["components"] == 1 and info["euler"] == 2
    # The stack ends half a slice beyond the first and last contours (at 6 and 34 mm).
    assert vertices[:, 2].min() == pytest.approx(5.0) and vertices[:, 2].max() == pytest.approx(
        35.0
    )
    assert signed_volume(vertices, faces) == pytest.approx(4 / 3 * np.pi * 15**3, rel=0.03)
    radius = np.linalg.norm(vertices[:, :2], axis=1)
    on_slices = np.isin(vertices[:, 2], 2.0 * np.arange(20))
    expected = np.sqrt(np.maximum(0, 225 - (vertices[on_slices, 2] - 20) ** 2))
    # Eight clicks per circle: the periodic spline stays within 1 % of the circle.
    np.testing.assert_allclose(radius[on_slices], expected, rtol=0.01)


def test_character_point_file_through_reconstruct(tmp_path):
    path = tmp_path / "points.json"
    path.write_text(json.dumps({"space": "world", "axis": "z", "slices": sphere_slices()}))
    dense = reconstruct_surface_with_info(GRID, contours=path)
    assert dense.info["method"] == "character_points"
    assert dense.info["mesh"]["closed"]
    assert dense.info["slices"] == 15


@pytest.mark.parametrize(
    ("name", "builder", "components", "euler"),
    [
        ("branching", lambda: [
            {"contours": [circle(0, 0, 10, 2 * k, 12)]} if k < 8
            else {"contours": [circle(-8, 0, 6, 2 * k, 10, clockwise=True), circle(8, 0, 6, 2 * k)]}
            for k in range(2, 16)], 1, 2),
        ("handle", lambda: [
            {"contours": [circle(0, 0, 10, 4)]},
            {"contours": [circle(-8, 0, 5, 6), circle(8, 0, 5, 6)]},
            {"contours": [circle(0, 0, 10, 8)]}], 1, 0),
        ("tube", lambda: [{"contours": [circle(0, 0, 12, 2 * k, 12), circle(0, 0, 6, 2 * k)]}
                          for k in range(2, 10)], 1, 0),
        ("cup", lambda: [{"contours": [circle(0, 0, 12, 2 * k, 12)]
                          + ([circle(0, 0, 6, 2 * k)] if k > 3 else [])} for k in range(2, 10)],
         1, 2),
        ("island-in-hole", lambda: [{"contours": [circle(0, 0, 14, 2 * k, 12),
                                                  circle(0, 0, 9, 2 * k, 10)]
                                     + ([circle(0, 0, 4, 2 * k)] if 4 <= k <= 7 else [])}
                                    for k in range(2, 10)], 2, 2),
        ("single-slice", lambda: [{"contours": [circle(0, 0, 5, 10)]}], 1, 2),
        ("merging-three", lambda: [
            {"contours": [circle(x, 0, 4, 2 * k) for x in (-12, 0, 12)]}
            if k < 6 else {"contours": [circle(0, 0, 18, 2 * k, 16)]} for k in range(2, 10)], 1, 2),
    ],
    ids=lambda v: v if isinstance(v, str) else "",
)  # fmt: skip
def test_contour_stack_topologies_are_closed(name, builder, components, euler):
    vertices, faces = stack_surface(builder())
    info = check_closed(vertices, faces)
    assert info["closed"], info
    assert (info["components"], info["euler"]) == (components, euler)
    assert signed_volume(vertices, faces) > 0


def test_index_space_and_other_axes():
    # The same ring given in voxel indices, stacked along x.
    slices = [
        {"contours": [[[k, 32 + 8 * np.cos(t), 20 + 8 * np.sin(t)] for t in np.linspace(0, 6, 9)]]}
        for k in range(20, 30)
    ]
    stack = character_point_contours({"space": "index", "axis": "x", "slices": slices}, GRID)
    assert stack.axis == 0
    vertices, faces = tile_contour_stack(stack)
    assert check_closed(vertices, faces)["closed"]
    assert vertices[:, 0].min() == pytest.approx(20 - 0.5 - 32)  # world x = i - 32


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"slices": []}, "'slices' is empty"),
        ({"contours": []}, "'slices' list"),
        ({"slices": [{"contours": [[[0, 0, 4], [1, 0, 4]]]}]}, "at least 3 distinct points"),
        ({"slices": [{"contours": [[[0, 0, 4], [1, 1, 4], [2, 2, 4]]]}]}, "collinear"),
        ({"slices": [{"contours": [[[0, 0, 4], [1, 0, 4], [1, 1, 9]]]}]}, "one slice"),
        ({"slices": [{"contours": [[["a", 0, 4], [1, 0, 4], [1, 1, 4]]]}]}, "not numbers"),
        ({"slices": [{"contours": [[[0, 0], [1, 0], [1, 1]]]}]}, r"finite \[x, y, z\]"),
        ({"axis": "w", "slices": [{"contours": []}]}, "axis='w'"),
        ({"space": "voxel", "slices": [{"contours": []}]}, "space='voxel'"),
        ({"slices": [{"contours": [circle(0, 0, 5, 10)]}, {"contours": [circle(0, 0, 4, 10)]}]},
         "both at index 5.00"),
        ({"slices": [{"contours": [[[-6, -3, 4], [6, 4, 4], [6, -2, 4], [-6, 2, 4]]]}]},
         "crosses itself"),
        ({"slices": [{"contours": [circle(0, 0, 5, 10), circle(4, 0, 5, 10)]}]},
         "contours 0 and 1 cross each other"),
    ],
    ids=["empty", "no-slices", "two-points", "collinear", "two-planes", "text", "2d", "axis",
         "space", "same-slice", "figure-eight", "overlap"],
)  # fmt: skip
def test_character_points_reject_bad_specs(spec, message):
    with pytest.raises(VolumeError, match=message):
        character_point_contours(spec, GRID)


def test_bad_json_file_is_reported(tmp_path):
    path = tmp_path / "points.json"
    path.write_text("{not json")
    with pytest.raises(VolumeError, match="cannot read character-point JSON"):
        reconstruct_surface_with_info(GRID, contours=path)
    with pytest.raises(VolumeError, match="apply to thresholds"):
        reconstruct_surface_with_info(GRID, contours={"slices": []}, seed=(0, 0, 0))


def test_marching_squares_finds_outer_and_inner_loops():
    data = np.zeros((40, 40, 6), np.float32)
    ii, jj = np.meshgrid(np.arange(40), np.arange(40), indexing="ij")
    radius = np.hypot(ii - 20, jj - 20)
    ring = (radius > 6) & (radius < 14)
    data[:, :, 1:5] = np.where(ring, 100.0, 0.0)[..., None]
    volume = Volume(data, spacing_affine((0.5, 0.5, 3.0), (10.0, 0.0, 0.0)), "CT")
    stack = segmentation_contours(volume, segment(volume, threshold=50))
    assert [s.position for s in stack.slices] == [1.0, 2.0, 3.0, 4.0]
    for s in stack.slices:
        assert s.outer == (True, False) and s.parent == (-1, 0)
        outer, inner = s.loops
        area = [0.5 * np.sum(l[:, 0] * np.roll(l[:, 1], -1) - np.roll(l[:, 0], -1) * l[:, 1])
                for l in (outer, inner)]  # fmt: skip
        assert area[0] > 0 > area[1]  # outer counter-clockwise, hole clockwise
        assert np.hypot(*(outer - 20).T).mean() == pytest.approx(14, abs=0.6)
        assert np.hypot(*(inner - 20).T).mean() == pytest.approx(6, abs=0.6)
    world = stack.to_world(stack.slices[0].loops[0], 1.0)
    assert world[:, 0].min() == pytest.approx(10 + 0.5 * 6, abs=0.3)
    assert np.allclose(world[:, 2], 3.0)


def test_contour_method_on_the_phantom_is_closed_and_close():
    volume, geometry = head_phantom((60, 72, 36), field_of_view=(200.0, 240.0, 240.0))
    dense = reconstruct_surface_with_info(
        volume, threshold=SKIN_LEVEL, fill_cavities=True, method="contours"
    )
    assert dense.info["mesh"]["closed"] and dense.info["mesh"]["components"] == 1
    side = dense.vertices[np.abs(dense.vertices[:, 2]) < 90]  # away from the flat end caps
    d = np.abs(geometry.distance("skin", side))
    assert np.sqrt((d**2).mean()) < 1.0 and d.max() < 3.4  # 3.33 mm pixels, 6.67 mm slices
