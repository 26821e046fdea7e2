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


def _simulate_depth_whole_image(depth_z_m, rng, config):
    """The sensor model written plainly, every step over the whole image: the twin that
    :func:`simulate_depth` (which does the arithmetic only where it matters) must equal."""
    import cv2

    z = np.asarray(depth_z_m, dtype=np.float32)
    h, w = z.shape
    valid = (z >= config.min_depth_m) & (z <= config.max_depth_m)
    zz = np.where(z > 0, z, 10.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    zmax, zmin = cv2.dilate(zz, k), cv2.erode(zz, k)
    edges = (zmax - zmin) > config.edge_jump_rel * np.maximum(zmin, 1e-3)
    if config.edge_dilate_px > 0:
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((2 * config.edge_dilate_px + 1,) * 2, np.uint8)) > 0
    valid &= ~edges
    if config.dropout_prob > 0:
        seeds = rng.random((h, w)) < config.dropout_prob * config.far_factor(z, config.far_dropout_gain)
        valid &= ~(cv2.dilate(seeds.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    sigma = config.sigma_m(z)
    white = rng.standard_normal((h, w)).astype(np.float32)
    coarse = rng.standard_normal((max(2, h // 32), max(2, w // 32))).astype(np.float32)
    smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    a = config.lowfreq_fraction
    noise = sigma * (np.sqrt(1 - a * a) * white + a * smooth)
    with np.errstate(invalid="ignore"):  # inf depth: inf + noise where it is not kept anyway
        out = np.where(valid, z + noise, 0.0).astype(np.float32)
    out[out < 0] = 0
    return out


@pytest.mark.parametrize("config", [DepthSensorConfig(), DepthSensorConfig(max_depth_m=0.5, edge_dilate_px=0),
                                    DepthSensorConfig(dropout_prob=0.05, far_dropout_gain=6.0),
                                    DepthSensorConfig(dropout_prob=0.0), DepthSensorConfig().scaled_to(320)])
def test_depth_sensor_equals_its_whole_image_twin(config):
    """Bit for bit, on depth maps with objects near and far, empty pixels, a far background,
    and NaN and inf."""
    g = np.random.default_rng(5)
    h, w = 90, 131
    z = np.where(g.random((h, w)) < 0.3, 0.0, 0.08 + 1.6 * g.random((h, w))).astype(np.float32)
    z[10:40, 20:70] = 0.2 + 0.01 * g.random((30, 50))   # a flower-like patch
    z[50:80, 60:120] = 1.2                              # beyond the ideal range
    maps = [z, np.zeros((h, w), np.float32), np.full((h, w), 3.0, np.float32), z.copy(), z.copy()]
    maps[3][5, 5], maps[3][60, 7] = np.nan, np.nan
    maps[4][7, 9] = np.inf
    for i, zi in enumerate(maps):
        got = simulate_depth(zi, np.random.default_rng([2, i]), config)
        want = _simulate_depth_whole_image(zi, np.random.default_rng([2, i]), config)
        assert got.dtype == want.dtype == np.float32 and got.shape == zi.shape
        assert np.array_equal(got, want), (i, int((got != want).sum()))
