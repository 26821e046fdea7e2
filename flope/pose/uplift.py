"""Depth uplift: a pixel and a depth -> a 3D point in the camera frame, then the world.

Two depth conventions (docs/conventions.md), always named:

- **z-depth** (RealSense, flope's renderer and simulated D405): the point's camera-frame z,
  ``x = D · K^{-1} ũ``.
- **ray depth** (FloPE's Eq. 2): distance along the pixel's ray, ``x = D · K^{-1} ũ / ||K^{-1} ũ||``.

The depth of a flower is a robust statistic (median) of the valid depth pixels of its instance
mask, eroded (edges of a stereo depth map are unreliable) and restricted to the sensor range;
pixels near the flower's 2D centre are preferred (the flower origin is the pistil, the centre
of the mask). Fewer than ``min_pixels`` valid pixels give a ``"sparse"`` depth (their median,
from ``min_pixels_sparse`` on) and fewer still mark the depth **invalid** (``valid=False``);
nothing raises on bad depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DEPTH_CONVENTIONS = ("z", "ray")



def _median(a: np.ndarray):
    """``np.median`` of a 1-D array by one partition (the same value; numpy's generic median costs
    ~30 µs of overhead per call, and the uplift takes several per flower)."""
    n = len(a)
    k = n // 2
    if n == 0:
        return np.float64("nan")
    if n % 2:
        return np.partition(a, k)[k]
    return np.partition(a, (k - 1, k))[k - 1:k + 1].mean()


def _cov3(Q: np.ndarray) -> np.ndarray:
    """``np.cov(Q.T)`` of centred (N, 3) points."""
    return (Q.T @ Q) / max(len(Q) - 1, 1)


def pixel_rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 2) pixels -> (..., 3) ``K^{-1} ũ`` (z component 1)."""
    uv = np.asarray(uv, np.float64)
    K = np.asarray(K, np.float64)
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * (uv[..., 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def uplift(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, convention: str = "z") -> np.ndarray:
    """(..., 2) pixels and (...) depths (metres, ``convention`` "z" or "ray") -> (..., 3) camera points."""
    if convention not in DEPTH_CONVENTIONS:
        raise ValueError(f"depth convention must be one of {DEPTH_CONVENTIONS}, got {convention!r}")
    r = pixel_rays(uv, K)
    d = np.asarray(depth, np.float64)[..., None]
    if convention == "ray":
        r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    return d * r


def ray_depth_to_z(uv: np.ndarray, ray_depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    r = pixel_rays(uv, K)
    return np.asarray(ray_depth, np.float64) / np.linalg.norm(r, axis=-1)


def camera_to_world(world_from_camera: np.ndarray, p_camera: np.ndarray) -> np.ndarray:
    T = np.asarray(world_from_camera, np.float64)
    return np.asarray(p_camera, np.float64) @ T[:3, :3].T + T[:3, 3]


def box_window(box_xyxy, height: int, width: int, pad: int = 1) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the pixel columns ``x0:x1`` and rows ``y0:y1`` a pixel-edge box
    touches, grown by ``pad`` pixels on every side and clipped to a ``height`` × ``width`` image."""
    return (int(max(0, np.floor(box_xyxy[0]) - pad)), int(max(0, np.floor(box_xyxy[1]) - pad)),
            int(min(width, np.ceil(box_xyxy[2]) + pad)), int(min(height, np.ceil(box_xyxy[3]) + pad)))


@dataclass
class MaskDepth:
    """A flower's depth from its mask: ``depth_m`` (NaN when invalid), ``valid``, ``n_valid``
    pixels used, ``mad_m`` (median absolute deviation of those pixels), ``source``
    ("center", "mask", "sparse" or "none")."""

    depth_m: float
    valid: bool
    n_valid: int
    mad_m: float
    source: str


@dataclass(frozen=True)
class DepthConfig:
    """How a flower's depth is read from a depth image (metres)."""

    min_depth_m: float = 0.07
    max_depth_m: float = 1.5       # the sensor's (DepthSensorConfig.max_depth_m); beyond, depth invalid
    erode_px: int = 3            # at 1280×720; capped for small masks
    min_pixels: int = 15         # fewer valid pixels -> only a "sparse" depth, or invalid
    # from min_pixels_sparse to min_pixels valid pixels (a small far flower the stereo holes
    # mostly erased): their median, source "sparse" (the estimator trusts it less); 0: invalid
    min_pixels_sparse: int = 3
    center_radius_frac: float = 0.35  # the central disc: this fraction of the mask's equivalent radius
    min_center_pixels: int = 8
    convention: str = "z"


def mask_depth(depth_m: np.ndarray, mask: np.ndarray, center_uv: np.ndarray | None = None,
               config: DepthConfig = DepthConfig(), box_xyxy: np.ndarray | None = None) -> MaskDepth:
    """Robust depth of one flower (see module doc). ``depth_m``: H×W float metres, 0 = invalid,
    in ``config.convention``; ``mask``: H×W bool instance mask; ``center_uv``: its 2D centre;
    ``box_xyxy``: optional pixel-edge box known to contain the mask (only that region is read)."""
    h, w = mask.shape
    ox = oy = 0
    if box_xyxy is not None:
        bx0, by0, bx1, by1 = box_window(box_xyxy, h, w)
        mask, depth_m, ox, oy = mask[by0:by1, bx0:bx1], depth_m[by0:by1, bx0:bx1], bx0, by0
        if center_uv is not None:
            center_uv = np.asarray(center_uv, np.float64) - [ox, oy]
        h, w = mask.shape
    if box_xyxy is None:
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            return MaskDepth(float("nan"), False, 0, float("nan"), "none")
        x0, x1 = max(0, xs.min() - 1), min(w, xs.max() + 2)
        y0, y1 = max(0, ys.min() - 1), min(h, ys.max() + 2)
        mask, depth_m = mask[y0:y1, x0:x1], depth_m[y0:y1, x0:x1]
        if center_uv is not None:
            center_uv = np.asarray(center_uv, np.float64) - [x0, y0]
    n_px = int(np.count_nonzero(mask))
    if n_px == 0:
        return MaskDepth(float("nan"), False, 0, float("nan"), "none")
    m0 = mask.astype(np.uint8)
    d = np.asarray(depth_m, np.float32)
    in_range = (d >= config.min_depth_m) & (d <= config.max_depth_m)  # NaN fails both comparisons
    r_eq = np.sqrt(n_px / np.pi)
    # erode (stereo depth is unreliable at the edges), less when that would leave too few valid
    # pixels (a thin or ragged outline: a tight mask of the petals loses all to a 7×7 kernel)
    for k in range(int(min(config.erode_px, max(0, np.floor(r_eq / 4)))), -1, -1):
        m = cv2.erode(m0, np.ones((2 * k + 1, 2 * k + 1), np.uint8)) if k > 0 else m0
        ok = (m > 0) & in_range
        if np.count_nonzero(ok) >= config.min_pixels:
            break
    ys, xs = np.nonzero(ok)
    vals_all = d[ys, xs]
    if center_uv is not None and np.all(np.isfinite(center_uv)):
        rc = max(2.0, config.center_radius_frac * r_eq)
        near = ((xs - center_uv[0]) ** 2 + (ys - center_uv[1]) ** 2) <= rc * rc
        vals = vals_all[near]
        if len(vals) >= config.min_center_pixels:
            med = float(_median(vals))
            return MaskDepth(med, True, int(len(vals)), float(_median(np.abs(vals - med))), "center")
    vals = vals_all
    if len(vals) >= config.min_pixels:
        source = "mask"
    elif config.min_pixels_sparse and len(vals) >= config.min_pixels_sparse:
        source = "sparse"
    else:
        return MaskDepth(float("nan"), False, int(len(vals)), float("nan"), "none")
    med = float(_median(vals))
    return MaskDepth(med, True, int(len(vals)), float(_median(np.abs(vals - med))), source)


def ring_depth_range(depth_m: np.ndarray, mask: np.ndarray, box_xyxy: np.ndarray, K: np.ndarray, ring_px: int = 16,
                     config: DepthConfig = DepthConfig(), min_pixels: int = 5) -> tuple[float, float] | None:
    """(median, 90th percentile) z-depth (metres) of the valid depth pixels within ``ring_px``
    pixels around a mask, the mask itself excluded (``config``'s sensor range; a ray-length
    ``config.convention`` is turned into z-depth with ``K``; only the pixel-edge box grown by
    ``ring_px`` is read). None with fewer than ``min_pixels`` of them or an empty mask.

    For a flower whose own mask has no valid depth (mostly hidden, or too small for the stereo):
    it lies behind what hides it, which is mostly what the ring's median reads, and not far
    behind the scene around it."""
    h, w = mask.shape
    x0, y0, x1, y1 = box_window(box_xyxy, h, w, ring_px + 1)
    m = np.ascontiguousarray(mask[y0:y1, x0:x1], np.uint8)
    if not m.any():
        return None
    ring = (cv2.dilate(m, np.ones((2 * ring_px + 1, 2 * ring_px + 1), np.uint8)) > 0) & (m == 0)
    d = np.asarray(depth_m[y0:y1, x0:x1], np.float64)
    ys, xs = np.nonzero(ring & (d >= config.min_depth_m) & (d <= config.max_depth_m))
    if len(xs) < min_pixels:
        return None
    z = d[ys, xs]
    if config.convention == "ray":
        z = z / np.linalg.norm(pixel_rays(np.stack([xs + x0, ys + y0], 1), K), axis=1)
    return float(_median(z)), float(np.percentile(z, 90))


def point_covariance(uv: np.ndarray, z: float, K: np.ndarray, sigma_px: float, sigma_z: float) -> np.ndarray:
    """3×3 camera-frame covariance of ``x = z K^{-1} ũ`` from independent pixel noise
    ``sigma_px`` (both axes) and z-depth noise ``sigma_z`` (first-order propagation)."""
    r = pixel_rays(uv, K)
    J = np.stack([np.array([z / K[0, 0], 0.0, 0.0]), np.array([0.0, z / K[1, 1], 0.0]), r], axis=1)
    return J @ np.diag([sigma_px ** 2, sigma_px ** 2, sigma_z ** 2]) @ J.T


@dataclass
class PlaneFit:
    """The petal plane of a flower from its depth pixels: unit ``normal`` (camera frame, sign
    arbitrary), ``planarity`` = λ_min / λ_mid of the 3D points' covariance (0 = a perfect
    plane), ``extent_m`` = sqrt(λ_mid), ``n_points``; ``valid`` when well conditioned.

    ``cup_sign`` (±1) and ``cup_m``: the petals are cupped (their tips lean toward the facing
    direction), so the height above the plane grows with the distance from the flower's axis;
    the fitted ``h = a + b·u + c·v + k·(u² + v²)`` gives the facing direction
    ``sign(k) · normal``, trusted when ``cup_m = |k|·λ_mid`` (metres) is large enough."""

    normal: np.ndarray
    planarity: float
    extent_m: float
    n_points: int
    valid: bool
    cup_sign: float = 0.0
    cup_m: float = 0.0


def fit_petal_plane(depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray, config: DepthConfig = DepthConfig(),
                    box_xyxy: np.ndarray | None = None, min_points: int = 30, max_planarity: float = 0.2,
                    min_extent_m: float = 0.002, erode_px: int = 1, trim_m: float = 0.0,
                    trim_iters: int = 2, ransac_iters: int = 48, ransac_points: int = 256,
                    ransac_skip_frac: float = 0.97) -> PlaneFit:
    """PCA plane of a flower's valid depth pixels (eroded mask, sensor range, within 4 MAD +
    1 cm of the median depth), back-projected with ``K`` (z-depth, or ray depth per
    ``config.convention``). The flower frame's z axis is the petal plane's normal
    (docs/conventions.md), so this measures the facing axis up to its sign.

    ``trim_m`` > 0: the plane is the one (of the PCA plane and ``ransac_iters`` planes through
    random point triples, fixed seed, scored on at most ``ransac_points`` points; none when
    the PCA plane already holds ``ransac_skip_frac`` of them) with the most points within
    ``trim_m``, refit by PCA
    ``trim_iters`` times on the points within ``trim_m`` of it (a mask that bleeds onto the
    leaves behind the flower tilts a plain PCA plane; those points lie off the petals' plane
    by more than the cup of the petals)."""
    h, w = mask.shape
    ox = oy = 0
    if box_xyxy is not None:
        ox, oy, x1, y1 = box_window(box_xyxy, h, w)
        mask, depth_m = mask[oy:y1, ox:x1], depth_m[oy:y1, ox:x1]
    bad = PlaneFit(np.array([0.0, 0.0, -1.0]), float("nan"), 0.0, 0, False)
    m = mask.astype(np.uint8)
    n_px = int(m.sum())
    if n_px < min_points:
        return bad
    k = int(min(erode_px, max(0, np.floor(np.sqrt(n_px / np.pi) / 4))))
    if k > 0:
        m = cv2.erode(m, np.ones((2 * k + 1, 2 * k + 1), np.uint8))
    d = np.asarray(depth_m, np.float32)
    ok = (m > 0) & (d >= config.min_depth_m) & (d <= config.max_depth_m) & np.isfinite(d)
    ys, xs = np.nonzero(ok)
    if len(xs) < min_points:
        return bad
    z = d[ys, xs].astype(np.float64)
    med = _median(z)
    keep = np.abs(z - med) < 4 * _median(np.abs(z - med)) + 0.01
    if keep.sum() < min_points:
        return bad
    uv = np.stack([xs[keep] + ox, ys[keep] + oy], 1).astype(np.float64)
    r = pixel_rays(uv, K)
    if config.convention == "ray":
        r = r / np.linalg.norm(r, axis=1, keepdims=True)
    P = r * z[keep, None]
    Q = P - P.mean(axis=0)
    ev, V = np.linalg.eigh(_cov3(Q))
    if trim_m > 0:
        # RANSAC (the PCA plane and ``ransac_iters`` planes through random point triples; the
        # one with the most points within trim_m wins, counted on at most ``ransac_points``
        # points), then PCA refits on its inliers. Skipped when the PCA plane already holds
        # ``ransac_skip_frac`` of the points (a clean mask: nothing to reject)
        best_n = V[:, 0]
        inl = np.abs(Q @ best_n) < trim_m
        if inl.mean() < ransac_skip_frac:
            rng = np.random.default_rng(0)
            S = Q if len(Q) <= ransac_points else Q[rng.choice(len(Q), ransac_points, replace=False)]
            best_c = int((np.abs(S @ best_n) < trim_m).sum())
            tri = rng.integers(0, len(S), (ransac_iters, 3))
            nr = np.cross(S[tri[:, 1]] - S[tri[:, 0]], S[tri[:, 2]] - S[tri[:, 0]])
            ln = np.linalg.norm(nr, axis=1)
            ok_t = ln > 1e-12
            if ok_t.any():
                nr = nr[ok_t] / ln[ok_t, None]
                p0 = S[tri[ok_t, 0]]
                cnt = (np.abs(S @ nr.T - np.sum(p0 * nr, axis=1)[None, :]) < trim_m).sum(axis=0)
                k = int(np.argmax(cnt))
                if cnt[k] > best_c:
                    inl = np.abs((Q - p0[k]) @ nr[k]) < trim_m
        for _ in range(trim_iters):
            if inl.sum() < min_points or inl.all():
                break
            P = P[inl]
            Q = P - P.mean(axis=0)
            ev, V = np.linalg.eigh(_cov3(Q))
            inl = np.abs(Q @ V[:, 0]) < trim_m
    ev = np.maximum(ev, 0.0)
    planarity = float(ev[0] / max(ev[1], 1e-18))
    extent = float(np.sqrt(ev[1]))
    valid = planarity < max_planarity and extent >= min_extent_m
    n = V[:, 0]
    hgt, u, v = Q @ n, Q @ V[:, 1], Q @ V[:, 2]
    A = np.stack([np.ones_like(u), u, v, u * u + v * v], axis=1)
    kq = float(np.linalg.lstsq(A, hgt, rcond=None)[0][3])
    return PlaneFit(n, planarity, extent, int(len(P)), bool(valid), float(np.sign(kq)), abs(kq) * float(ev[1]))


@dataclass
class RimFit:
    """The flower's outline circle from its own (unoccluded) petal tips: ``center_uv`` (pixel,
    flope's pixel-centre convention), ``center_camera_m`` (the circle's centre in the petal
    plane, camera frame), ``radius_m``, ``span_deg`` (the arc of the circle the tips cover),
    ``silhouette_fraction`` (share of the mask's outline that is the flower's own edge, not an
    occluder's), ``n_tips`` (hull points fitted)."""

    center_uv: np.ndarray
    center_camera_m: np.ndarray
    radius_m: float
    span_deg: float
    silhouette_fraction: float
    n_tips: int


def fit_rim_circle(depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray, config: DepthConfig = DepthConfig(),
                   box_xyxy: np.ndarray | None = None, ring_px: int = 6, occluder_gap_m: float = 0.006,
                   min_outline_points: int = 8, min_tips: int = 5, min_span_deg: float = 180.0,
                   radius_range_m: tuple[float, float] = (0.008, 0.024), min_depth_points: int = 30) -> RimFit | None:
    """Amodal centre of a partly hidden flower: a circle fitted, in the petal plane, to the
    petal tips of the part of its outline that is its own edge. The visible mask's centre is
    pulled toward the visible side when a leaf hides part of the flower (training-plant
    validation views, exact masks: 5-8 px at 1280×720 for flowers 10-50 % visible); the
    circle through the remaining tips is not.

    An outline pixel is the flower's own edge unless the depth ``ring_px`` pixels outward (from
    the outline's centroid) is nearer than the flower's median depth by ``occluder_gap_m`` (an
    occluder in front) or the pixel lies on the image border. The petal plane is the PCA plane
    of the mask's valid depth points (within 3 cm of their median); tips = convex-hull vertices
    of the own-edge pixels, lifted onto the plane along their rays; the circle is the algebraic
    (Kåsa) fit. None when the depth, the tips (``min_tips``), their arc (``min_span_deg``) or
    the radius (``radius_range_m``) do not allow a trustworthy fit. ``depth_m`` in
    ``config.convention`` (z-depth or ray length)."""
    H, W = mask.shape
    pad = ring_px + 2
    if box_xyxy is not None:
        x0, y0, x1, y1 = box_window(box_xyxy, H, W, pad)
    else:
        x0, y0, x1, y1 = 0, 0, W, H
    m = np.ascontiguousarray(mask[y0:y1, x0:x1], np.uint8)
    d = np.asarray(depth_m[y0:y1, x0:x1], np.float64)
    ys, xs = np.nonzero(m)
    if len(xs) < min_depth_points:
        return None
    dz = d[ys, xs]
    ok = np.isfinite(dz) & (dz >= config.min_depth_m) & (dz <= config.max_depth_m)
    if ok.sum() < min_depth_points:
        return None
    med = float(_median(dz[ok]))
    ok &= np.abs(dz - med) < 0.03
    if ok.sum() < min_depth_points:
        return None
    uv_pts = np.stack([xs[ok] + x0, ys[ok] + y0], 1).astype(np.float64)
    rays = pixel_rays(uv_pts, K)
    zz = dz[ok]
    if config.convention == "ray":
        zz = zz / np.linalg.norm(rays, axis=1)
    P = rays * zz[:, None]
    mu = P.mean(0)
    _, evec = np.linalg.eigh(_cov3(P - mu))
    nrm, e1, e2 = evec[:, 0], evec[:, 2], evec[:, 1]
    cnts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cnts:
        return None
    pts = np.vstack([c[:, 0, :] for c in cnts]).astype(np.float64)   # (x, y) in the crop
    if len(pts) < min_outline_points:
        return None
    out = pts - pts.mean(0)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
    q = np.rint(pts + ring_px * out).astype(int)
    qx, qy = np.clip(q[:, 0], 0, m.shape[1] - 1), np.clip(q[:, 1], 0, m.shape[0] - 1)
    dq = d[qy, qx]
    gx, gy = pts[:, 0] + x0, pts[:, 1] + y0
    border = (gx < 1) | (gy < 1) | (gx > W - 2) | (gy > H - 2)
    occluded = border | (np.isfinite(dq) & (dq > 0) & (dq < med - occluder_gap_m))
    own = pts[~occluded]
    if len(own) < min_outline_points:
        return None
    tips = cv2.convexHull(own.astype(np.float32))[:, 0, :].astype(np.float64)
    if len(tips) < min_tips:
        return None
    r_t = pixel_rays(tips + [x0, y0], K)
    den = r_t @ nrm
    if np.any(np.abs(den) < 1e-6):
        return None
    V = r_t * ((mu @ nrm) / den)[:, None]
    uv = np.stack([(V - mu) @ e1, (V - mu) @ e2], 1)
    A = np.c_[2 * uv, np.ones(len(uv))]
    sol = np.linalg.lstsq(A, (uv ** 2).sum(1), rcond=None)[0]
    c2 = sol[:2]
    r2 = float(sol[2] + c2 @ c2)
    if r2 <= 0:
        return None
    radius = float(np.sqrt(r2))
    ang = np.sort(np.arctan2(uv[:, 1] - c2[1], uv[:, 0] - c2[0]))
    span = float(np.degrees(2 * np.pi - np.diff(np.r_[ang, ang[0] + 2 * np.pi]).max()))
    if not (radius_range_m[0] <= radius <= radius_range_m[1]) or span < min_span_deg:
        return None
    X = mu + c2[0] * e1 + c2[1] * e2
    if X[2] <= 0:
        return None
    c_uv = np.array([K[0, 0] * X[0] / X[2] + K[0, 1] * X[1] / X[2] + K[0, 2], K[1, 1] * X[1] / X[2] + K[1, 2]])
    return RimFit(c_uv, X, radius, span, float(1.0 - occluded.mean()), int(len(tips)))
