"""Point-cloud filters."""

from __future__ import annotations

import numpy as np

from service.geometry.cloud import (
    box_mask,
    depth_range_mask,
    radius_outlier_mask,
    statistical_outlier_mask,
    voxel_downsample,
)


def plane_grid(n: int = 40, spacing: float = 0.002) -> np.ndarray:
    g = np.arange(n) * spacing
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.5)], axis=1).astype(np.float32)


def test_voxel_downsample_keeps_the_real_point_nearest_each_voxel_centre() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 0.05, size=(3000, 3)).astype(np.float32)
    voxel = 0.01
    keep = voxel_downsample(points, voxel)
    cells = np.floor(points.astype(np.float64) / voxel).astype(int)
    occupied = {tuple(c) for c in cells}
    assert len(keep) == len(occupied)
    assert np.all(np.diff(keep) > 0)
    kept_cells = {tuple(c) for c in cells[keep]}
    assert kept_cells == occupied
    dist = np.linalg.norm(points / voxel - cells - 0.5, axis=1)
    for idx in keep[:50]:
        same = np.all(cells == cells[idx], axis=1)
        assert dist[idx] <= dist[same].min() + 2e-3  # rank is quantised to 1/1023


def test_voxel_downsample_breaks_ties_by_input_order() -> None:
    # Points equally near their voxel's centre: the first of them in the input wins,
    # whatever the order, and the packed sort and its lexsort fallback agree.
    base = np.array([[0.0025, 0.0025, 0.5025]])
    offsets = np.array([[0.001, 0.0, 0.0], [-0.001, 0.0, 0.0], [0.0, 0.001, 0.0],
                        [0.0, 0.0, -0.001], [0.002, 0.002, 0.002]])
    points = base + offsets
    for perm in ([0, 1, 2, 3, 4], [3, 2, 1, 0, 4], [4, 2, 0, 3, 1]):
        keep = voxel_downsample(points[perm], 0.005)
        assert keep.tolist() == [perm.index(min(range(4), key=perm.index))]
    far = np.concatenate([points, [[4000.0, -3000.0, 2000.0]]])
    assert voxel_downsample(far, 0.005).tolist() == [0, 5]


def test_voxel_downsample_of_an_image_ordered_cloud_matches_the_per_voxel_rule() -> None:
    # Row-major image order puts runs of consecutive points in one voxel (the sort then
    # sees one key per run): the picks are still, per voxel, the nearest the centre at
    # the quantised rank, then the first in the input, as a plain lexsort finds them.
    rng = np.random.default_rng(3)
    grid = plane_grid(60, 0.001).astype(np.float64)
    grid[:, 2] += 0.0025 + rng.normal(0.0, 0.0005, len(grid))
    voxel = 0.005
    for points in (grid, grid[rng.permutation(len(grid))]):
        scaled = points / voxel
        cells = np.floor(scaled)
        rank = (np.sum((scaled - cells - 0.5) ** 2, axis=1) * (1023 / 0.75)).astype(np.int64)
        cell_id = np.unique(cells, axis=0, return_inverse=True)[1].ravel()
        order = np.lexsort((np.arange(len(points)), rank, cell_id))
        first = np.r_[True, cell_id[order][1:] != cell_id[order][:-1]]
        expected = np.sort(order[first])
        runs = np.count_nonzero(np.r_[True, cell_id[1:] != cell_id[:-1]])
        np.testing.assert_array_equal(voxel_downsample(points, voxel), expected)
        if points is grid:
            assert runs < len(points) / 2  # the case the runs shorten


def test_voxel_size_zero_keeps_everything() -> None:
    points = np.random.default_rng(1).normal(size=(10, 3))
    np.testing.assert_array_equal(voxel_downsample(points, 0.0), np.arange(10))
    assert voxel_downsample(np.zeros((0, 3)), 0.01).shape == (0,)


def test_box_mask_is_inclusive_axis_aligned() -> None:
    points = np.array([[0, 0, 0], [1, 1, 1], [0.5, 0.5, 1.01], [-0.1, 0.2, 0.2]])
    np.testing.assert_array_equal(box_mask(points, np.zeros(3), np.ones(3)), [1, 1, 0, 0])


def test_depth_range_mask_drops_invalid_and_out_of_range() -> None:
    depth = np.array([[0.0, np.nan, np.inf, 0.05], [0.2, 1.0, 3.0, 3.5]], np.float32)
    np.testing.assert_array_equal(
        depth_range_mask(depth, 0.1, 3.0), [[0, 0, 0, 0], [1, 1, 1, 0]]
    )


def test_outlier_filters_drop_isolated_points_and_keep_the_surface() -> None:
    surface = plane_grid()
    stray = np.array([[0.3, 0.3, 0.9], [-0.2, 0.1, 0.4], [0.04, 0.04, 0.7]], np.float32)
    points = np.concatenate([surface, stray])
    for keep in (
        statistical_outlier_mask(points, 12, 2.0),
        radius_outlier_mask(points, 0.01, 3),
    ):
        assert not keep[-3:].any()
        assert keep[: len(surface)].mean() > 0.95
