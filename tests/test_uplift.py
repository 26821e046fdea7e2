"""Depth uplift: both depth conventions against hand-computed points; invalid depth flagged."""

import cv2
import numpy as np
import pytest

from flope.pose.uplift import (DepthConfig, camera_to_world, mask_depth, point_covariance, ray_depth_to_z,
                               ring_depth_range, uplift)

K = np.array([[600.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def test_z_depth_hand_computed():
    # pixel (920, 740) at z = 0.5: x = (920-320)/600*0.5 = 0.5, y = (740-240)/500*0.5 = 0.5
    np.testing.assert_allclose(uplift(np.array([920.0, 740.0]), 0.5, K, "z"), [0.5, 0.5, 0.5])
    np.testing.assert_allclose(uplift(np.array([320.0, 240.0]), 0.3, K, "z"), [0.0, 0.0, 0.3])


def test_ray_depth_hand_computed():
    # same ray (1, 1, 1)/sqrt(3); ray depth sqrt(3)*0.5 is the point (0.5, 0.5, 0.5)
    np.testing.assert_allclose(uplift(np.array([920.0, 740.0]), np.sqrt(3) * 0.5, K, "ray"), [0.5, 0.5, 0.5])
    # ray depth 1 along (3, 4, 12)/13: pixel u = 320 + 600*3/12 = 470, v = 240 + 500*4/12
    p = uplift(np.array([470.0, 240.0 + 500 * 4 / 12]), 1.0, K, "ray")
    np.testing.assert_allclose(p, np.array([3.0, 4.0, 12.0]) / 13.0)
    assert np.isclose(ray_depth_to_z(np.array([470.0, 240.0 + 500 * 4 / 12]), 1.0, K), 12 / 13)
    with pytest.raises(ValueError):
        uplift(np.array([0.0, 0.0]), 1.0, K, "euclid")


def test_world_frame():
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(camera_to_world(T, np.array([1.0, 0.0, 0.5])), [1.0, 3.0, 3.5])


def _disc(h=120, w=160, c=(80, 60), r=20):
    yy, xx = np.mgrid[:h, :w]
    return (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r * r


def test_mask_depth_robust_and_invalid_flagged():
    rng = np.random.default_rng(0)
    m = _disc()
    d = np.zeros(m.shape, np.float32)
    d[m] = 0.3 + rng.normal(0, 0.001, m.sum())
    d[m & (rng.random(m.shape) < 0.1)] = 0.05          # outliers below range
    d[m & (rng.random(m.shape) < 0.05)] = 2.0          # outliers beyond range (1.5 m)
    md = mask_depth(d, m, np.array([80.0, 60.0]))
    assert md.valid and md.source == "center" and abs(md.depth_m - 0.3) < 0.002
    md = mask_depth(d, m, None)
    assert md.valid and md.source == "mask" and abs(md.depth_m - 0.3) < 0.002
    # all depth beyond the sensor range (the D405 model's 1.5 m) -> invalid, never a crash
    md = mask_depth(np.full(m.shape, 1.8, np.float32), m, np.array([80.0, 60.0]))
    assert not md.valid and np.isnan(md.depth_m) and md.source == "none"
    # too few valid pixels -> a "sparse" depth (their median) from min_pixels_sparse on, else invalid
    d2 = np.zeros(m.shape, np.float32)
    d2[60, 78:83] = 0.3
    d2[60, 78] = 0.9                                   # one stray pixel: the median ignores it
    sp = mask_depth(d2, m, np.array([80.0, 60.0]), DepthConfig(min_pixels=15, min_center_pixels=8))
    assert sp.valid and sp.source == "sparse" and sp.n_valid == 5 and sp.depth_m == pytest.approx(0.3)
    assert not mask_depth(d2, m, np.array([80.0, 60.0]), DepthConfig(min_pixels=15, min_center_pixels=8,
                                                                     min_pixels_sparse=6)).valid
    assert not mask_depth(d2, m, np.array([80.0, 60.0]), DepthConfig(min_pixels=15, min_center_pixels=8,
                                                                     min_pixels_sparse=0)).valid
    # empty mask, NaN centre: invalid, no crash
    assert not mask_depth(d, np.zeros_like(m), np.array([np.nan, np.nan])).valid
    d3 = d.copy()
    d3[m] = np.nan
    assert not mask_depth(d3, m, np.array([80.0, 60.0])).valid


def test_mask_depth_of_a_thin_ragged_mask_erodes_less_instead_of_failing():
    """Five 2-px-wide petals (a tight mask of a flower's outline): the 7×7 erosion a mask of
    that area gets would leave no pixel; the depth is read with less erosion, not flagged invalid."""
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    ang = np.arctan2(yy - 60, xx - 80)
    rad = np.hypot(xx - 80, yy - 60)
    m = (rad < 40) & (np.abs(((ang * 5 / (2 * np.pi)) % 1.0) - 0.5) * rad * 2 * np.pi / 5 < 1.0)
    assert 300 < m.sum() < 600
    d = np.where(m, 0.3, 0.0).astype(np.float32)
    md = mask_depth(d, m, np.array([80.0, 60.0]))
    assert md.valid and abs(md.depth_m - 0.3) < 1e-6 and md.n_valid >= DepthConfig().min_center_pixels
    # the erosion still applies where it leaves enough: a disc's rim pixels are not read
    disc = _disc()
    d2 = np.where(disc, 0.3, 0.0).astype(np.float32)
    d2[disc & ~cv2.erode(disc.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)] = 0.45
    assert abs(mask_depth(d2, disc, None).depth_m - 0.3) < 1e-6


def _hidden_flower(h=120, w=160):
    """A flower disc with no valid depth of its own (stereo holes), a leaf at 0.40 m over its
    left side and the plant behind it at 0.70 m."""
    yy, xx = np.mgrid[:h, :w]
    mask = (xx - 80) ** 2 + (yy - 60) ** 2 <= 8 ** 2
    depth = np.full((h, w), 0.70, np.float32)
    depth[:, :76] = 0.40
    depth[mask] = 0.0
    return mask, depth, np.array([72.0, 52.0, 89.0, 69.0])


def test_ring_depth_range_reads_the_depth_around_a_mask():
    mask, depth, box = _hidden_flower()
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    ring_px = 6
    lo, hi = ring_depth_range(depth, mask, box, K, ring_px)
    # by hand: the pixels within 6 px (dilated square kernel) of the disc, outside it
    m = mask.astype(np.uint8)
    ring = (cv2.dilate(m, np.ones((13, 13), np.uint8)) > 0) & ~mask
    vals = depth[ring]
    assert lo == pytest.approx(float(np.median(vals))) and hi == pytest.approx(float(np.percentile(vals, 90)))
    assert hi == pytest.approx(0.70) and 0.40 <= lo <= 0.70
    # nothing valid around the mask (beyond the sensor range), or an empty mask: None
    far = np.where(mask, 0.0, 2.0).astype(np.float32)
    assert ring_depth_range(far, mask, box, K, ring_px) is None
    assert ring_depth_range(depth, np.zeros_like(mask), box, K, ring_px) is None
    # ray-length depth comes back as z-depth
    yy, xx = np.mgrid[:depth.shape[0], :depth.shape[1]]
    rays = np.stack([(xx - K[0, 2]) / K[0, 0], (yy - K[1, 2]) / K[1, 1], np.ones_like(xx, float)], -1)
    ray_depth = (depth * np.linalg.norm(rays, axis=-1)).astype(np.float32)
    lo_r, hi_r = ring_depth_range(ray_depth, mask, box, K, ring_px, DepthConfig(convention="ray"))
    assert lo_r == pytest.approx(lo, abs=1e-5) and hi_r == pytest.approx(hi, abs=1e-5)


def test_estimator_clips_the_size_prior_to_the_depth_around_a_depthless_flower():
    from flope.detect.types import Detections
    from flope.estimator import Estimator, EstimatorConfig
    from tests.test_estimator import StubOrienter

    mask, depth, box = _hidden_flower()
    depth[depth == 0.70] = 0.95                      # the plant behind, farther than the size says
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    rgb = np.repeat(np.where(mask[..., None], 230, 0).astype(np.uint8), 3, axis=2)
    det = Detections(box[None], np.array([0.9]), np.array([[80.0, 60.0]]), mask[None], mask.shape)
    cfg = EstimatorConfig(orientation="net", ring_fallback_px=6)
    m = Estimator(StubOrienter(), config=cfg).estimate(rgb, depth, K, np.eye(4), detections=det).measurements[0]
    m0 = Estimator(StubOrienter(), config=EstimatorConfig(orientation="net", ring_fallback_px=0)).estimate(
        rgb, depth, K, np.eye(4), detections=det).measurements[0]
    # the size prior alone: radius 8 px at f = 200 -> z = 200 * 0.0149 / 8 = 0.37 m, in front of the
    # leaf that hides it; clipped, it lies within the ring's [median, p90] = [0.95, 0.95]
    assert m0.depth_source == "size" and m0.depth_m < 0.40
    lo, hi = ring_depth_range(depth, mask, box, K, 6)
    assert m.depth_source == "ring" and not m.depth_valid and lo <= m.depth_m <= hi
    assert m.x_camera_m[2] == pytest.approx(m.depth_m)
    assert m.position_cov_camera[2, 2] == pytest.approx((cfg.size_rel_sigma * m.depth_m) ** 2, rel=1e-6)


def test_point_covariance_grows_with_depth():
    c1 = point_covariance(np.array([320.0, 240.0]), 0.2, K, 2.0, 0.001)
    c2 = point_covariance(np.array([320.0, 240.0]), 0.4, K, 2.0, 0.004)
    assert np.allclose(c1, c1.T) and np.all(np.linalg.eigvalsh(c1) > 0)
    assert np.isclose(c1[0, 0], (0.2 * 2 / 600) ** 2) and np.isclose(c1[2, 2], 0.001 ** 2)
    assert c2[0, 0] > c1[0, 0] and c2[2, 2] > c1[2, 2]


def _plane_depth(h, w, normal, p0):
    """(unit normal, (h, w) z-depth image of the plane through ``p0``: ray-plane intersection)."""
    from flope.pose.uplift import pixel_rays

    n = np.asarray(normal, float) / np.linalg.norm(normal)
    yy, xx = np.mgrid[:h, :w]
    r = pixel_rays(np.stack([xx, yy], -1).astype(float), K)
    return n, (np.asarray(p0, float) @ n) / (r @ n)


def test_petal_plane_fit_recovers_a_tilted_plane():
    from flope.pose.uplift import fit_petal_plane

    h, w = 240, 320
    n, z = _plane_depth(h, w, [0.3, -0.2, -1.0], [0.0, 0.0, 0.3])
    m = _disc(h, w, c=(160, 120), r=40)
    rng = np.random.default_rng(0)
    depth = np.where(m, z + rng.normal(0, 0.0005, z.shape), 0).astype(np.float32)
    pf = fit_petal_plane(depth, m, K)
    assert pf.valid and pf.planarity < 0.05
    assert abs(abs(pf.normal @ n) - 1) < 1e-3
    # no valid depth: not valid, no crash
    assert not fit_petal_plane(np.zeros_like(depth), m, K).valid


def test_petal_plane_trim_ignores_a_mask_bleeding_onto_the_leaf_behind():
    """A student mask spills past the petals onto a leaf behind: the plain PCA plane tilts,
    the trimmed refit (EstimatorConfig.plane_trim_m) recovers the petals' normal."""
    from flope.pose.uplift import fit_petal_plane

    h, w = 240, 320
    n, z_petals = _plane_depth(h, w, [0.4, -0.1, -1.0], [0.0, 0.0, 0.3])
    z_leaf = np.full_like(z_petals, z_petals[120, 160] + 0.018)   # a leaf facing the camera, 1.8 cm behind
    petals = _disc(h, w, c=(160, 120), r=30)
    mask = _disc(h, w, c=(172, 120), r=34)        # the mask: the petals and a crescent of leaf
    rng = np.random.default_rng(0)
    depth = np.where(petals, z_petals, z_leaf) + rng.normal(0, 0.0003, z_petals.shape)
    depth = np.where(mask, depth, 0).astype(np.float32)
    err = lambda pf: np.degrees(np.arccos(min(1.0, abs(float(pf.normal @ n)))))  # noqa: E731
    plain, trimmed = fit_petal_plane(depth, mask, K), fit_petal_plane(depth, mask, K, trim_m=0.003)
    assert err(plain) > 4.0
    assert trimmed.valid and err(trimmed) < 1.0 and trimmed.n_points < plain.n_points


def _hidden_disc(cover_frac=0.4, W=640, H=360, f=500.0, z=0.20, r=0.015, occluder_z=0.15):
    """Depth image of a flat flower disc facing the camera, a nearer occluder covering its
    left ``cover_frac`` of width; returns depth, visible mask, K, the true centre pixel."""
    K = np.array([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]])
    c = np.array([W / 2 + 20.3, H / 2 - 10.7])
    rp = f * r / z
    yy, xx = np.mgrid[0:H, 0:W]
    disc = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= rp ** 2
    depth = np.zeros((H, W))
    depth[disc] = z
    occ = (xx < c[0] - rp + 2 * rp * cover_frac) & (np.abs(yy - c[1]) < 2 * rp)
    depth[occ] = occluder_z
    return depth, disc & ~occ, K, c


def test_rim_circle_finds_the_centre_of_a_half_hidden_flower():
    """A leaf in front hides 40 % of the disc: the visible mask's centre is pulled several
    pixels to the visible side; the circle through the flower's own outline is on the centre."""
    from flope.detect.centers import mask_center
    from flope.pose.uplift import fit_rim_circle

    depth, mask, K, c = _hidden_disc(0.4)
    hull = mask_center(mask, "hull")
    assert np.hypot(*(hull - c)) > 5.0
    fit = fit_rim_circle(depth, mask, K, min_span_deg=120, min_tips=4)
    assert fit is not None
    assert np.hypot(*(fit.center_uv - c)) < 1.0
    assert fit.radius_m == pytest.approx(0.015, rel=0.05)
    assert 0.4 < fit.silhouette_fraction < 0.9 and fit.span_deg > 180
    # nothing measurable: no depth at all
    assert fit_rim_circle(np.zeros_like(depth), mask, K) is None


def test_estimator_uses_the_rim_centre_for_a_hidden_flower():
    """The estimator's centre (and so its 3D point) for the half-hidden disc comes from the
    outline circle, not from the visible mask's middle."""
    from types import SimpleNamespace

    from flope.detect.centers import mask_center
    from flope.estimator.estimator import Estimator, EstimatorConfig

    depth, mask, K, c = _hidden_disc(0.4)
    rgb = np.zeros(depth.shape + (3,), np.uint8)
    rgb[mask] = 230
    ys, xs = np.nonzero(mask)
    det = SimpleNamespace(boxes=np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], float),
                          scores=np.ones(1), centers=mask_center(mask, "hull")[None], masks=mask[None])
    for rim, close in ((True, True), (False, False)):
        est = Estimator.default(config=EstimatorConfig(center_rim=rim))
        (m,) = est(rgb, depth, K, np.eye(4), detections=det).measurements
        assert bool(np.hypot(*(m.center_px - c)) < 1.0) is close
        assert m.center_source == ("rim" if rim else "detector")


def test_fast_median_and_covariance_equal_numpy():
    """The uplift's one-partition median and centred 3×3 covariance give numpy's values (the
    estimator's depths and plane fits must not change with the speed-up)."""
    from flope.pose.uplift import _cov3, _median

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 8, 15, 100, 101):
        for dt in (np.float32, np.float64):
            a = rng.normal(0.4, 0.05, n).astype(dt)
            assert _median(a) == np.median(a)
            assert _median(a).dtype == np.median(a).dtype
    assert np.isnan(_median(np.zeros(0, np.float32)))
    P = rng.normal(size=(50, 3))
    Q = P - P.mean(0)
    np.testing.assert_allclose(_cov3(Q), np.cov(Q.T), rtol=1e-12, atol=1e-15)
