"""Cameras, view sampling and the D405 depth model."""

import numpy as np
import pytest

from flope.geometry import PinholeCamera, d405_color_camera, look_at_world_from_camera
from flope.geometry.rotations import frame_from_z, invert_rigid, project_to_so3
from flope.views import DepthSensorConfig, depth_from_uint16, depth_to_uint16, simulate_depth


def test_look_at_is_opencv_and_points_at_target():
    eye, target = np.array([0.3, -0.2, 0.5]), np.array([0.0, 0.1, 0.4])
    T = look_at_world_from_camera(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0
    fwd = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(R[:, 2], fwd, atol=1e-12)       # z forward
    assert R[:, 1] @ np.array([0, 0, 1.0]) < 0                  # y down (image up = world up)
    cam = d405_color_camera()
    uv, z = cam.project_world(target, T)
    np.testing.assert_allclose(uv, [cam.cx, cam.cy], atol=1e-9)
    assert z == pytest.approx(np.linalg.norm(target - eye))


def test_roll_rotates_image_about_centre():
    eye, target = np.zeros(3), np.array([1.0, 0, 0])
    cam = d405_color_camera()
    p = np.array([1.0, 0.0, 0.1])  # above the target
    uv0, _ = cam.project_world(p, look_at_world_from_camera(eye, target))
    uv1, _ = cam.project_world(p, look_at_world_from_camera(eye, target, roll_rad=np.pi / 2))
    assert uv0[1] < cam.cy and abs(uv0[0] - cam.cx) < 1e-6
    assert abs(uv1[1] - cam.cy) < 1e-6 and abs(uv1[0] - cam.cx) > 10


def test_camera_scaling_keeps_field_of_view():
    cam = d405_color_camera()
    small = d405_color_camera(640, 360)
    p = np.array([0.05, -0.03, 0.3])
    np.testing.assert_allclose(small.project(p), (cam.project(p) + 0.5) / 2 - 0.5, atol=1e-9)
    K = cam.K
    assert PinholeCamera.from_K(K, 1280, 720) == cam


def test_project_to_so3_and_frames(rng):
    M = rng.normal(size=(100, 3, 3))
    R = project_to_so3(M)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
    assert np.all(np.linalg.det(R) > 0)
    z = rng.normal(size=(50, 3))
    F = frame_from_z(z)
    np.testing.assert_allclose(F[:, :, 2], z / np.linalg.norm(z, axis=1, keepdims=True), atol=1e-12)
    assert np.all(np.linalg.det(F) > 0)
    T = look_at_world_from_camera([1, 2, 3], [0, 0, 0])
    np.testing.assert_allclose(invert_rigid(T) @ T, np.eye(4), atol=1e-12)


def test_depth_sensor_range_holes_and_noise(rng):
    h, w = 120, 160
    z = np.full((h, w), 0.3, np.float32)
    z[:, :40] = 0.05     # too close
    z[:, 120:] = 1.8     # too far (beyond max_depth_m 1.5)
    z[:10, :] = 0.0      # renderer saw nothing
    z[60:, 60:100] = 0.2  # a step: edge holes along its border
    cfg = DepthSensorConfig(dropout_prob=0.0)
    d = simulate_depth(z, rng, cfg)
    assert np.all(d[:, :40] == 0) and np.all(d[:, 121:] == 0) and np.all(d[:10] == 0)
    assert np.all(d[59:62, 62:98] == 0)                     # hole at the depth edge
    inner = d[20:55, 45:115]
    assert np.all(inner > 0)
    assert abs(float(inner.mean()) - 0.3) < 1e-3
    s_near = np.std(simulate_depth(np.full((h, w), 0.1, np.float32), rng, cfg)[20:-20, 20:-20])
    s_far = np.std(simulate_depth(np.full((h, w), 0.45, np.float32), rng, cfg)[20:-20, 20:-20])
    assert s_far > 5 * s_near                               # noise grows ~ z²
    assert s_far == pytest.approx(cfg.sigma_m(0.45), rel=0.5)


def test_depth_sensor_beyond_ideal_range_is_noisier_but_present(rng):
    """Past the D405's 50 cm ideal range depth is still returned, with faster-growing error and
    more dropouts; ``max_depth_m=0.5`` gives the ideal-range-only sensor."""
    cfg = DepthSensorConfig()
    assert cfg.sigma_m(0.5) == pytest.approx(DepthSensorConfig(far_subpixel_gain=0.0).sigma_m(0.5))
    assert cfg.sigma_m(1.0) == pytest.approx(2.0 * DepthSensorConfig(far_subpixel_gain=0.0).sigma_m(1.0) - cfg.sigma0_m)
    z = np.full((200, 200), 0.9, np.float32)
    d = simulate_depth(z, rng, cfg)
    inner = d[20:-20, 20:-20]
    valid = inner > 0
    assert 0.9 < valid.mean() < 1.0                        # present, with more holes than near
    near = simulate_depth(np.full((200, 200), 0.3, np.float32), rng, cfg)[20:-20, 20:-20] > 0
    assert valid.mean() < near.mean()
    assert np.std(inner[valid]) == pytest.approx(cfg.sigma_m(0.9), rel=0.5)
    assert abs(float(np.median(inner[valid])) - 0.9) < 3 * cfg.sigma_m(0.9)
    assert np.all(simulate_depth(z, rng, DepthSensorConfig(max_depth_m=0.5)) == 0)


def test_depth_uint16_roundtrip():
    d = np.array([[0.0, 0.07, 0.5, 6.0, 7.0]], np.float32)
    u = depth_to_uint16(d, 0.1)
    assert u.dtype == np.uint16 and u[0, 0] == 0 and u[0, 4] == 0   # out of uint16 range -> invalid
    np.testing.assert_allclose(depth_from_uint16(u, 0.1)[0, :4], d[0, :4], atol=1e-4)
