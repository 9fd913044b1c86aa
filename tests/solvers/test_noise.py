"""Label noise (deepi2p.solvers.noise): random, boundary and far-edge flips, shifted and nearest grid cells."""

import math

import pytest
import torch

from deepi2p.geometry import frustum_labels, grid_labels, nearest_grid_cells, project_points_masked, transform_points
from deepi2p.solvers import (
    corrupt_labels,
    flip_far_edges,
    flip_near_boundary,
    flip_random,
    frustum_boundary_distance,
    grid_from_frustum,
    shift_cells,
)
from tests.solvers.helpers import K_SYNTH, SIZE, synthetic_scene

# The 2 cores are shared: one thread avoids OpenMP spin-waits under load.
torch.set_num_threads(1)


def test_nearest_grid_cells_match_grid_labels_inside_and_clamp_outside():
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=14)
    cells = grid_labels(points, G_gt, K, SIZE)
    nearest = nearest_grid_cells(points, G_gt, K, SIZE)
    assert torch.equal(nearest[labels], cells[labels])
    assert ((nearest >= 0) & (nearest < (SIZE[0] // 32) * (SIZE[1] // 32))).all()


def test_random_flips_hit_the_requested_rate():
    labels = torch.zeros(4, 50000, dtype=torch.bool)
    flipped = flip_random(labels, 0.05, torch.Generator().manual_seed(0))
    assert abs(flipped.float().mean().item() - 0.05) < 0.005
    assert torch.equal(flip_random(labels, 0.0), labels)


def test_boundary_distance_and_flips():
    # One point on the optical axis, one on the left side plane, one far outside.
    points = torch.tensor([[[0.0, 0.0, 10.0], [-256 / 360 * 10, 0.0, 10.0], [50.0, 0.0, 1.0]]])
    G = torch.eye(4)[None]
    distance = frustum_boundary_distance(points, G, K_SYNTH[None], SIZE)
    # Axis point: the nearest sides are the top / bottom planes (80 px of 360 px focal).
    assert distance[0, 0] == pytest.approx(-10 * 80 / math.hypot(360, 80), rel=1e-5)
    assert distance[0, 1] == pytest.approx(0.0, abs=1e-5)
    assert distance[0, 2] > 10
    labels = frustum_labels(points, G, K_SYNTH[None], SIZE)
    always = flip_near_boundary(labels, points, G, K_SYNTH[None], SIZE, distance=1.0, probability=1.0)
    assert always.tolist() == [[True, not labels[0, 1].item(), False]]


def test_boundary_distance_is_the_distance_to_the_side_faces():
    g = torch.Generator().manual_seed(0)
    points = (torch.rand(1, 400, 3, generator=g) - 0.5) * torch.tensor([30.0, 10.0, 30.0])
    distance = frustum_boundary_distance(points, torch.eye(4)[None], K_SYNTH[None], SIZE)[0]
    # Brute force: the faces sampled densely, out to 60 m along the corner rays.
    H, W = SIZE
    corners = torch.tensor([[0.0, 0.0, 1.0], [W, 0.0, 1.0], [W, H, 1.0], [0.0, H, 1.0]]) @ torch.linalg.inv(K_SYNTH).T
    t = torch.linspace(0, 1, 300)
    faces = []
    for j in range(4):
        a, b = corners[j], corners[(j + 1) % 4]
        edge = a[None] * (1 - t[:, None]) + b[None] * t[:, None]  # image-border rays at depth 1
        faces.append((edge[:, None] * torch.linspace(0, 60, 600)[None, :, None]).reshape(-1, 3))
    faces = torch.cat(faces)
    brute = torch.cdist(points[0], faces).amin(1)
    assert torch.allclose(distance.abs(), brute, atol=0.06)
    assert ((distance < 0) == frustum_labels(points, torch.eye(4)[None], K_SYNTH[None], SIZE)[0]).all()
    # behind the camera the nearest point of the frustum is the camera centre
    behind = frustum_boundary_distance(torch.tensor([[[0.3, -0.4, -1.2]]]), torch.eye(4)[None], K_SYNTH[None], SIZE)
    assert behind.item() == pytest.approx(1.3, rel=1e-5)


def test_far_edge_pattern_only_adds_far_inside_labels():
    points, G_gt, K, labels = synthetic_scene(2, seed=6)
    noisy = flip_far_edges(labels, points, G_gt, K, SIZE, probability=1.0, min_depth=20.0)
    added = noisy & ~labels
    assert (noisy | ~labels).all()  # nothing labelled inside was removed
    assert added.any()
    depth = (points @ G_gt[:, :3, :3].transpose(1, 2) + G_gt[:, None, :3, 3])[..., 2]
    assert (depth[added] > 20).all()


def test_corrupt_labels_needs_geometry_for_geometric_noise():
    labels = torch.zeros(1, 10, dtype=torch.bool)
    with pytest.raises(ValueError):
        corrupt_labels(labels, boundary_distance=1.0)
    assert corrupt_labels(labels, flip_rate=1.0).all()


def test_shift_cells_moves_to_a_neighbouring_cell_at_the_given_rate():
    # 160 x 512 in 32 px cells: 5 rows x 16 columns; cell 35 is row 2, column 3 (interior)
    cells = torch.full((1, 20000), 35)
    cells[0, :1000] = -1
    moved = shift_cells(cells, SIZE, 0.4, generator=torch.Generator().manual_seed(0))
    assert (moved[0, :1000] == -1).all()
    changed = moved[0, 1000:] != 35
    assert 0.38 < changed.float().mean() < 0.42
    row, col = torch.div(moved[0, 1000:][changed], 16, rounding_mode="floor"), moved[0, 1000:][changed] % 16
    assert ((row - 2).abs() <= 1).all() and ((col - 3).abs() <= 1).all()
    assert len(set(zip(row.tolist(), col.tolist()))) == 8  # every neighbour is drawn
    # a corner cell moves only onto the grid
    corner = shift_cells(torch.zeros(1, 500, dtype=torch.long), SIZE, 1.0, generator=torch.Generator().manual_seed(1))
    assert set(corner[0].tolist()) <= {0, 1, 16, 17}
    assert (shift_cells(cells, SIZE, 0.0) == cells).all()


def test_grid_from_frustum_keeps_true_cells_and_gives_flipped_points_the_nearest():
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=5)
    truth = grid_labels(points, G_gt, K, SIZE)
    noisy = flip_random(labels, 0.1, torch.Generator().manual_seed(2))
    grid = grid_from_frustum(noisy, truth, points, G_gt, K, SIZE)
    assert ((grid >= 0) == noisy).all()
    kept, flipped_in = noisy & labels, noisy & ~labels
    assert (grid[kept] == truth[kept]).all()
    assert flipped_in.sum() > 50 and (grid[flipped_in] >= 0).all() and (grid[flipped_in] < 80).all()
    # the nearest cell of a point flipped in lies on the image border when it projects outside
    uv, front = project_points_masked(transform_points(G_gt, points), K)
    beside = flipped_in & front & (uv[..., 0] > 512) & (uv[..., 1] > 0) & (uv[..., 1] < 160)
    assert beside.any() and (grid[beside] % 16 == 15).all()


def test_coherent_shift_moves_every_cell_of_an_item_the_same_way():
    cells = torch.full((6, 3000), 35)  # interior: no clamping
    moved = shift_cells(cells, SIZE, 0.5, generator=torch.Generator().manual_seed(4), coherent=True)
    directions = []
    for item in moved:
        changed = item[item != 35]
        assert 0.45 < len(changed) / 3000 < 0.55 and len(set(changed.tolist())) == 1
        directions.append(changed[0].item())
    assert len(set(directions)) > 1  # drawn per item
