"""Tests of flope.render: the numba kernel against the NumPy reference, and image-model facts."""

from __future__ import annotations

import numpy as np
import pytest

from flope.geometry import PinholeCamera, look_at_world_from_camera
from flope.render import PreparedGaussians, RenderOutput, prepare_gaussians, rasterize
from flope.testing.render import random_cloud
from flope.scene.gaussians import GaussianCloud, rgb_to_sh_dc

IDENTITY = np.eye(4)  # camera at the world origin looking down +z (OpenCV axes)


def _cloud(means, rgb, opacity, sigma, ids=None, sh_degree=0):
    means = np.atleast_2d(np.asarray(means, float))
    n = len(means)
    k = (sh_degree + 1) ** 2
    sh = np.zeros((n, k, 3), np.float32)
    sh[:, 0] = rgb_to_sh_dc(np.broadcast_to(np.asarray(rgb, float), (n, 3)))
    op = np.broadcast_to(np.asarray(opacity, float), (n,))
    sig = np.broadcast_to(np.asarray(sigma, float), (n,))
    return GaussianCloud(means=means, sh=sh, opacity_logit=np.log(op / (1 - op)),
                         log_scales=np.repeat(np.log(sig)[:, None], 3, axis=1),
                         quats_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
                         flower_id=None if ids is None else np.asarray(ids, np.int32))


def _compare(a: RenderOutput, b: RenderOutput, rgb_tol=1e-3, frac=0.005):
    err = np.abs(a.rgb - b.rgb).max(axis=2)
    assert np.mean(err > rgb_tol) <= frac, f"rgb: {np.mean(err > rgb_tol):.4f} of pixels off by > {rgb_tol}"
    assert np.quantile(err, 1 - frac) <= rgb_tol
    aerr = np.abs(a.alpha - b.alpha)
    assert np.mean(aerr > rgb_tol) <= frac
    # median depth / ids may legitimately differ at exact 0.5 crossings: allow a tiny fraction
    dbad = np.abs(a.depth - b.depth) > 1e-5
    assert np.mean(dbad) <= frac, f"depth differs at {np.mean(dbad):.4f} of pixels"
    assert np.mean(a.flower_id != b.flower_id) <= frac


@pytest.mark.parametrize("sh_degree", [0, 3])
def test_numba_matches_reference_tilted_rolled_camera(sh_degree):
    rng = np.random.default_rng(10 + sh_degree)
    cloud = random_cloud(rng, 400, sh_degree=3, spread=0.15, log_scale_range=(-4.5, -2.0))
    # a few big Gaussians crossing many tiles and the image border
    big = random_cloud(rng, 8, sh_degree=3, spread=0.3, log_scale_range=(-2.0, -1.2))
    cloud = GaussianCloud.concat([cloud, big])
    cam = PinholeCamera(70, 45, 62.0, 60.0, 34.3, 22.1)  # not a multiple of the tile size
    T = look_at_world_from_camera([0.25, -0.7, 0.35], [0.0, 0.02, 0.0], roll_rad=0.6)
    bg = (0.1, 0.5, 0.9)
    fast = rasterize(cloud, cam, T, backend="numba", sh_degree=sh_degree, background_rgb=bg)
    ref = rasterize(cloud, cam, T, backend="reference", sh_degree=sh_degree, background_rgb=bg)
    assert fast.rgb.shape == (45, 70, 3) and fast.rgb.dtype == np.float32
    assert fast.depth.dtype == np.float32 and fast.alpha.dtype == np.float32
    assert fast.flower_id.dtype == np.int32
    assert 0.2 < ref.alpha.mean() < 0.99 and (ref.flower_id >= 0).any() and (ref.depth > 0).any()
    _compare(fast, ref)
    assert fast.n_blends > 0 and {"project", "sort", "blend", "total"} <= set(fast.timings)


def test_numba_matches_reference_other_tile_sizes_and_prepared():
    rng = np.random.default_rng(3)
    cloud = random_cloud(rng, 250, sh_degree=2)
    cam = PinholeCamera(48, 40, 50.0, 50.0, 23.5, 19.5)
    T = look_at_world_from_camera([0.0, -0.8, -0.2], [0.0, 0.0, 0.0], roll_rad=-0.3)
    ref = rasterize(cloud, cam, T, backend="reference")
    prep = prepare_gaussians(cloud)
    assert isinstance(prep, PreparedGaussians) and prepare_gaussians(prep) is prep
    for ts in (8, 16, 32):
        _compare(rasterize(prep, cam, T, backend="numba", tile_size=ts), ref)


def test_single_isotropic_gaussian_centre_and_peak():
    cam = PinholeCamera(64, 48, 80.0, 80.0, 31.3, 22.6)
    z, sigma, op = 2.0, 0.05, 0.8
    cloud = _cloud([[0.0, 0.0, z]], [1.0, 1.0, 1.0], op, sigma)
    out = rasterize(cloud, cam, IDENTITY, backend="numba")
    var = (cam.fx * sigma / z) ** 2 + 0.3  # on the optical axis: J Σ J^T = (f σ / z)^2 I, + dilation
    v, u = np.mgrid[0:48, 0:64]
    expected = np.minimum(0.99, op * np.exp(-0.5 * ((u - cam.cx) ** 2 + (v - cam.cy) ** 2) / var))
    expected = np.where(expected >= 1 / 255, expected, 0.0)
    np.testing.assert_allclose(out.alpha, expected, atol=2e-5)
    iv, iu = np.unravel_index(np.argmax(out.alpha), out.alpha.shape)
    assert (iu, iv) == (31, 23)
    w = out.alpha
    assert abs((w * u).sum() / w.sum() - cam.cx) < 0.02 and abs((w * v).sum() / w.sum() - cam.cy) < 0.02
    # opacity 0.8 reaches alpha >= 0.5 near the centre only; there depth = z
    assert out.depth[23, 31] == pytest.approx(z, rel=1e-6)
    assert (out.depth[out.alpha < 0.5] == 0).all()
    assert (out.flower_id == -1).all()  # no ids in the cloud


def test_off_axis_gaussian_projects_to_its_pixel():
    cam = PinholeCamera(80, 60, 70.0, 75.0, 39.5, 29.5)
    p = np.array([0.31, -0.23, 1.5])  # projects to (53.97, 18.0)
    u, v = cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy
    T = look_at_world_from_camera([1.0, 2.0, 0.5], [0.0, 0.0, 0.3], roll_rad=0.2)  # p in camera frame -> world
    pw = T[:3, :3] @ p + T[:3, 3]
    out = rasterize(_cloud([pw], [0.2, 0.9, 0.3], 0.9, 0.01), cam, T, backend="numba")
    iv, iu = np.unravel_index(np.argmax(out.alpha), out.alpha.shape)
    assert (iu, iv) == (int(round(u)), int(round(v)))


def test_compositing_order_near_red_hides_far_blue():
    cam = PinholeCamera(40, 30, 40.0, 40.0, 19.5, 14.5)
    # blue listed first: order must come from depth, not from the array
    cloud = _cloud([[0.0, 0.0, 3.0], [0.0, 0.0, 1.5]], [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], 0.999, [0.5, 0.3],
                   ids=[7, 3])
    for backend in ("numba", "reference"):
        out = rasterize(cloud, cam, IDENTITY, backend=backend)
        c = out.rgb[14, 19]
        assert c[0] > 0.95 and c[2] < 0.05, (backend, c)
        assert out.depth[14, 19] == pytest.approx(1.5, rel=1e-6)
        assert out.flower_id[14, 19] == 3
        assert out.alpha[14, 19] > 0.98


def test_termination_transmittance_floor():
    cam = PinholeCamera(16, 16, 20.0, 20.0, 7.5, 7.5)
    zs = np.linspace(1.0, 2.0, 10)
    op, sigma = 0.8, 1.0
    cloud = _cloud(np.stack([np.zeros(10), np.zeros(10), zs], 1), [0.5, 0.5, 0.5], op, sigma)
    # expected at pixel (8, 8), 0.5 px from the centre in u and v, INRIA semantics: the Gaussian
    # that would push T below 1e-4 is not blended and the pixel stops (6th layer here)
    T, n = 1.0, 0
    for z in zs:
        var = (cam.fx * sigma / z) ** 2 + 0.3
        al = min(0.99, op * np.exp(-0.5 * 0.5 / var))
        if T * (1 - al) < 1e-4:
            break
        T *= 1 - al
        n += 1
    assert n == 5
    for backend in ("numba", "reference"):
        out = rasterize(cloud, cam, IDENTITY, backend=backend, background_rgb=(1.0, 1.0, 1.0))
        assert out.alpha[8, 8] == pytest.approx(1 - T, abs=1e-6)
        assert out.rgb[8, 8, 0] == pytest.approx(0.5 * (1 - T) + T, abs=1e-5)
        assert out.depth[8, 8] == pytest.approx(1.0)


@pytest.mark.parametrize("backend", ["numba", "reference"])
def test_culling_and_empty_views_give_background(backend):
    cam = PinholeCamera(32, 24, 30.0, 30.0, 15.5, 11.5)
    bg = (0.25, 0.5, 0.75)
    behind = _cloud([[0.0, 0.0, -1.0], [0.0, 0.0, 0.005], [0.0, 0.0, 150.0]], [1, 0, 0], 0.99, 0.2, ids=[1, 2, 3])
    empty = GaussianCloud(np.zeros((0, 3)), np.zeros((0, 1, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)),
                          np.zeros(0, np.int32))
    for cloud in (behind, empty):
        out = rasterize(cloud, cam, IDENTITY, backend=backend, background_rgb=bg, near=0.01, far=100.0)
        np.testing.assert_allclose(out.rgb, np.broadcast_to(np.float32(bg), (24, 32, 3)), atol=1e-7)
        assert (out.alpha == 0).all() and (out.depth == 0).all() and (out.flower_id == -1).all()
        assert out.n_blends == 0
    # the one at z = 150 reappears with a larger far plane, the one at z = 0.005 with a smaller near
    out = rasterize(behind, cam, IDENTITY, backend=backend, far=200.0)
    assert out.alpha.max() > 0 and (out.flower_id[out.alpha >= 0.5] == 3).all()
    out = rasterize(behind, cam, IDENTITY, backend=backend, near=0.001)
    assert (out.flower_id[out.alpha >= 0.5] == 2).all() and out.depth.max() == pytest.approx(0.005)


def test_background_composited():
    cam = PinholeCamera(32, 32, 40.0, 40.0, 15.5, 15.5)
    col = np.array([0.9, 0.2, 0.1])
    bg = np.array([0.0, 0.3, 1.0])
    out = rasterize(_cloud([[0.0, 0.0, 2.0]], col, 0.7, 0.2), cam, IDENTITY, backend="numba", background_rgb=bg)
    a = out.alpha[..., None]
    np.testing.assert_allclose(out.rgb, a * col + (1 - a) * bg, atol=2e-6)
    assert (out.alpha == 0).any() and 0.6 < out.alpha.max() <= 0.7 + 1e-6


def test_sh_view_dependence_and_degree_clip():
    # a degree-1 coefficient on the camera-to-mean direction changes colour; sh_degree=0 ignores it
    cloud = _cloud([[0.0, 0.0, 2.0]], [0.5, 0.5, 0.5], 0.9, 0.3, sh_degree=1)
    cloud.sh[0, 2] = [1.0, 0.0, 0.0]  # Y_1^0 ∝ z (world z here = the viewing direction)
    cam = PinholeCamera(16, 16, 16.0, 16.0, 7.5, 7.5)
    c1 = rasterize(cloud, cam, IDENTITY, backend="numba").rgb[8, 8]
    c0 = rasterize(cloud, cam, IDENTITY, backend="numba", sh_degree=0).rgb[8, 8]
    c9 = rasterize(cloud, cam, IDENTITY, backend="numba", sh_degree=3).rgb[8, 8]  # clipped to 1
    assert c1[0] > c0[0] + 0.3 and c1[1] == pytest.approx(c0[1], abs=1e-6)
    np.testing.assert_allclose(c9, c1)
    with pytest.raises(ValueError):
        rasterize(cloud, cam, IDENTITY, sh_degree=4)


def test_bad_arguments():
    cloud = _cloud([[0.0, 0.0, 2.0]], [0.5, 0.5, 0.5], 0.9, 0.3)
    cam = PinholeCamera(16, 16, 16.0, 16.0, 7.5, 7.5)
    with pytest.raises(ValueError):
        rasterize(cloud, cam, IDENTITY, backend="cuda")
    with pytest.raises(ValueError):
        rasterize(cloud, cam, np.eye(3))
    with pytest.raises(ValueError):
        rasterize(cloud, cam, IDENTITY, near=1.0, far=0.5)


def test_gsplat_backend_errors_clearly_without_cuda():
    from flope.render.gsplat_backend import gsplat_available
    if gsplat_available():
        pytest.skip("CUDA + gsplat present: see test_gsplat_backend_matches_numba")
    cloud = _cloud([[0.0, 0.0, 2.0]], [0.5, 0.5, 0.5], 0.9, 0.3)
    cam = PinholeCamera(16, 16, 16.0, 16.0, 7.5, 7.5)
    with pytest.raises(RuntimeError, match="gsplat|CUDA"):
        rasterize(cloud, cam, IDENTITY, backend="gsplat")
    assert rasterize(cloud, cam, IDENTITY, backend="auto").alpha.max() > 0.5  # falls back to numba


def test_gsplat_backend_matches_numba():
    from flope.render.gsplat_backend import gsplat_available
    if not gsplat_available():
        pytest.skip("needs CUDA and gsplat")
    rng = np.random.default_rng(5)
    cloud = random_cloud(rng, 2000, sh_degree=3)
    cam = PinholeCamera(128, 96, 120.0, 120.0, 63.5, 47.5)
    T = look_at_world_from_camera([0.2, -0.8, 0.3], [0.0, 0.0, 0.0], roll_rad=0.3)
    a = rasterize(cloud, cam, T, backend="numba")
    b = rasterize(cloud, cam, T, backend="gsplat")
    assert np.abs(a.rgb - b.rgb).mean() < 0.01 and np.abs(a.alpha - b.alpha).mean() < 0.01
    solid = (a.alpha > 0.9) & (b.alpha > 0.9)
    assert np.mean(a.flower_id[solid] == b.flower_id[solid]) > 0.8


@pytest.mark.parametrize("backend", ["numba", "reference"])
def test_crop_camera_renders_the_same_pixels_as_the_full_image(backend):
    """A camera whose principal point is shifted (a crop of the image) sees exactly what the
    full camera sees there: the EWA Jacobian clamp follows the image's own extent (gsplat)."""
    rng = np.random.default_rng(5)
    cloud = random_cloud(rng, 300, sh_degree=1, spread=0.3)
    full = PinholeCamera(96, 72, 80.0, 80.0, 47.5, 35.5)
    T = look_at_world_from_camera([0.0, -0.9, 0.3], [0.0, 0.0, 0.0], roll_rad=0.3)
    x0, y0, w, h = 50, 8, 40, 50
    crop = PinholeCamera(w, h, full.fx, full.fy, full.cx - x0, full.cy - y0)
    # Gaussians centred inside the crop (those far outside it are clamped differently, as in gsplat)
    uv, z = full.project_world(cloud.means.astype(np.float64), T)
    inside = (uv[:, 0] > x0) & (uv[:, 0] < x0 + w - 1) & (uv[:, 1] > y0) & (uv[:, 1] < y0 + h - 1) & (z > 0.05)
    cloud = cloud.subset(inside)
    assert len(cloud) > 30
    a = rasterize(cloud, full, T, backend=backend)
    b = rasterize(cloud, crop, T, backend=backend)
    np.testing.assert_allclose(b.rgb, a.rgb[y0:y0 + h, x0:x0 + w], atol=1e-5)
    np.testing.assert_array_equal(b.flower_id, a.flower_id[y0:y0 + h, x0:x0 + w])
    np.testing.assert_allclose(b.depth, a.depth[y0:y0 + h, x0:x0 + w], atol=1e-6)


@pytest.mark.parametrize("tile_size", [16, 8])
def test_count_alone_equals_each_flower_rendered_alone(tile_size):
    """count_alone: each flower's pixel count when rendered by itself, taken from the one pass
    of the whole scene. Two flowers overlap (one half hides the other) behind a leaf that
    covers part of both: rendered together, the front flower would steal pixels of the back one
    and the leaf would hide both, so only a per-flower alone composite gives these counts."""
    from conftest import disc_flower_cloud
    from flope.render import count_alone_by_rendering

    rng = np.random.default_rng(5)
    back = disc_flower_cloud([0.0, 0.0, 0.5], [0, 0, -1], 0.03, n=600, rng=rng, fid=3)
    front = disc_flower_cloud([0.02, 0.0, 0.45], [0, 0, -1], 0.03, n=600, rng=rng, fid=7)
    leaf = disc_flower_cloud([-0.03, 0.01, 0.4], [0, 0, -1], 0.03, n=800, rng=rng, fid=-1, rgb=(0.2, 0.5, 0.1))
    cloud = GaussianCloud.concat([back, front, leaf])
    cam = PinholeCamera(150, 110, 180.0, 180.0, 74.3, 55.1)
    out = rasterize(cloud, cam, IDENTITY, backend="numba", tile_size=tile_size, count_alone=True)
    alone = count_alone_by_rendering(prepare_gaussians(cloud), cam, IDENTITY, backend="numba", tile_size=tile_size)
    assert out.px_count_alone == alone
    assert set(alone) == {3, 7}
    for fid in (3, 7):  # occluded in the scene: fewer pixels visible than alone
        assert (out.flower_id == fid).sum() < alone[fid]
    # rendering both flowers together (no leaf) gives the back one fewer pixels than alone
    both = rasterize(GaussianCloud.concat([back, front]), cam, IDENTITY, backend="numba", tile_size=tile_size)
    assert (both.flower_id == 3).sum() < alone[3]
    # the reference backend agrees on the definition (its own float rounding: within a few px)
    ref = rasterize(cloud, cam, IDENTITY, backend="reference", count_alone=True).px_count_alone
    assert set(ref) == {3, 7} and all(abs(ref[f] - alone[f]) <= max(3, 0.01 * alone[f]) for f in ref)
