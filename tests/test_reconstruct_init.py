"""The training's initial points: depth back-projection, voxel subsampling, the point cap."""

from __future__ import annotations

import numpy as np
import pytest

from flope.errors import FlopeError
from flope.geometry import look_at_world_from_camera
from flope.reconstruct.init import backproject_depth, init_points, voxel_subsample


def test_backprojected_depth_projects_back_to_its_pixels():
    K = np.array([[80.0, 0, 31.5], [0, 82.0, 23.5], [0, 0, 1]])
    T = look_at_world_from_camera(np.array([0.5, -0.3, 0.4]), np.zeros(3))
    depth = np.full((48, 64), 0.7, np.float32)
    depth[:, :8] = 0.0                     # no reading: no point
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 1] = np.arange(64, dtype=np.uint8)[None, :]
    p, c = backproject_depth(rgb, depth, K, T, stride=2)
    assert len(p) == 24 * 28
    cfw = np.linalg.inv(T)
    q = p @ cfw[:3, :3].T + cfw[:3, 3]
    assert np.allclose(q[:, 2], 0.7, atol=1e-6)          # z-depth, not ray length
    u = K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]
    assert np.allclose(u, np.round(u), atol=1e-6) and abs(u.min() - 8) < 1e-6
    assert np.allclose(c[:, 1] * 255, u, atol=1e-6)      # each point has its own pixel's colour


def test_voxel_subsample_averages_each_voxel():
    xyz = np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.011, 0.0, 0.0]])
    rgb = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
    x, c = voxel_subsample(xyz, rgb, 0.005)
    order = np.argsort(x[:, 0])
    assert np.allclose(x[order], [[0.002, 0.002, 0.002], [0.011, 0, 0]])
    assert np.allclose(c[order], [[0.5, 0, 0.5], [0, 1, 0]])


def test_init_points_cap_and_far_points(rng):
    xyz = rng.uniform(-0.3, 0.3, (50_000, 3))
    far = np.array([[30.0, 0, 0]])
    x, c, info = init_points(sparse_xyz=np.concatenate([xyz, far]), sparse_rgb=rng.uniform(0, 1, (50_001, 3)),
                             centre=np.zeros(3), camera_distance_m=0.8, voxel_m=0.004, max_points=5_000)
    assert len(x) <= 5_000 and info["voxel_m"] > 0.004 and info["source"] == "sparse"
    assert np.abs(x).max() < 0.31 and c.min() >= 0 and c.max() <= 1
    with pytest.raises(FlopeError, match="no points"):
        init_points(centre=np.zeros(3), camera_distance_m=1.0)
