"""Edge-aware refinement of instance masks with the colour guided filter (He et al., 2013).

A YOLO-seg mask is a combination of prototypes at 1/4 of the network input: at imgsz 512 on a
1280×720 frame one prototype cell covers 10 × 10 image pixels, so a student mask's outline is a
blurred, rounded version of the flower's. The guided filter fits, in every window of radius r,
the mask as an affine function of the image colour (q = a·I + b), so the filtered mask follows
the colour edges (white petals against leaves) inside the blurred band; thresholded at 0.5 it
is the refined mask.

- :func:`guided_filter_rgb` — the fast path (OpenCV box filters, closed-form 3×3 inverse,
  optionally on a subsampled grid: the "fast guided filter", He & Sun 2015).
- :func:`guided_filter_rgb_reference` — the slow pure-NumPy twin (explicit windows, a 3×3
  solve per pixel) that tests it.
- :func:`refine_masks_guided` — applies it to each instance mask of one image in a window
  around its box, with a radius that grows with the mask (``radius_scale · sqrt(area)``).

Images are RGB ``uint8`` (H, W, 3); masks boolean (H, W) at the image's own resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class GuidedRefineConfig:
    """``radius = clip(round(radius_scale · sqrt(mask area px)), r_min, r_max)``; ``eps``: the
    filter's regulariser on colour variance (colours in [0, 1]); ``threshold`` on the filtered
    mask; the filter runs on a grid subsampled by ``max(1, radius // subsample_per)`` (0: full
    resolution). Chosen on a validation render of the training plant (val_default2, 40 views,
    349 matched flowers, DICE to the exact masks): raw 0.755, refined 0.851."""

    radius_scale: float = 0.5
    eps: float = 1e-4
    r_min: int = 3
    r_max: int = 16
    threshold: float = 0.5
    subsample_per: int = 3


def _box(x: np.ndarray, r: int) -> np.ndarray:
    """Mean over the (2r+1)² window, borders reflected (OpenCV ``BORDER_REFLECT``: ``cba|abc``)."""
    return cv2.boxFilter(x, -1, (2 * r + 1, 2 * r + 1), borderType=cv2.BORDER_REFLECT)


def _coefficients(I: np.ndarray, p: np.ndarray, r: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel window means of the affine coefficients (A (H, W, 3), B (H, W))."""
    mI = _box(I, r)
    mp = _box(p, r)
    cov = _box(I * p[..., None], r) - mI * mp[..., None]
    R, G, Bc = I[..., 0], I[..., 1], I[..., 2]
    vrr = _box(R * R, r) - mI[..., 0] ** 2 + eps
    vrg = _box(R * G, r) - mI[..., 0] * mI[..., 1]
    vrb = _box(R * Bc, r) - mI[..., 0] * mI[..., 2]
    vgg = _box(G * G, r) - mI[..., 1] ** 2 + eps
    vgb = _box(G * Bc, r) - mI[..., 1] * mI[..., 2]
    vbb = _box(Bc * Bc, r) - mI[..., 2] ** 2 + eps
    # inverse of the symmetric 3×3 covariance by cofactors
    i_rr, i_rg, i_rb = vgg * vbb - vgb * vgb, vgb * vrb - vrg * vbb, vrg * vgb - vgg * vrb
    i_gg, i_gb, i_bb = vrr * vbb - vrb * vrb, vrb * vrg - vrr * vgb, vrr * vgg - vrg * vrg
    det = vrr * i_rr + vrg * i_rg + vrb * i_rb
    c0, c1, c2 = cov[..., 0], cov[..., 1], cov[..., 2]
    a0 = (i_rr * c0 + i_rg * c1 + i_rb * c2) / det
    a1 = (i_rg * c0 + i_gg * c1 + i_gb * c2) / det
    a2 = (i_rb * c0 + i_gb * c1 + i_bb * c2) / det
    b = mp - a0 * mI[..., 0] - a1 * mI[..., 1] - a2 * mI[..., 2]
    return np.stack([_box(a0, r), _box(a1, r), _box(a2, r)], -1), _box(b, r)


def guided_filter_rgb(guide: np.ndarray, src: np.ndarray, radius: int, eps: float, subsample: int = 1) -> np.ndarray:
    """Colour guided filter. ``guide`` (H, W, 3) float32 in [0, 1], ``src`` (H, W) float32 →
    (H, W) float32. ``subsample`` > 1: coefficients computed on a grid ``subsample`` times
    coarser (radius divided too) and upsampled bilinearly (the fast guided filter)."""
    I = np.ascontiguousarray(guide, np.float32)
    p = np.ascontiguousarray(src, np.float32)
    if I.ndim != 3 or I.shape[2] != 3 or p.shape != I.shape[:2]:
        raise ValueError(f"guide must be (H, W, 3) and src (H, W); got {I.shape} and {p.shape}")
    H, W = p.shape
    s = int(subsample)
    if s > 1 and min(H, W) >= 2 * s:
        size = (max(W // s, 1), max(H // s, 1))
        A, B = _coefficients(cv2.resize(I, size, interpolation=cv2.INTER_AREA),
                             cv2.resize(p, size, interpolation=cv2.INTER_AREA), max(1, int(round(radius / s))), eps)
        A = cv2.resize(A, (W, H), interpolation=cv2.INTER_LINEAR)
        B = cv2.resize(B, (W, H), interpolation=cv2.INTER_LINEAR)
    else:
        A, B = _coefficients(I, p, int(radius), eps)
    return (A * I).sum(-1) + B


def guided_filter_rgb_reference(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """Slow pure-NumPy twin of :func:`guided_filter_rgb` (``subsample`` 1): for every pixel the
    window statistics are gathered explicitly (reflected borders, as ``BORDER_REFLECT``) and the
    3×3 system solved with ``np.linalg.solve``. For tests on small images."""
    I = np.asarray(guide, np.float64)
    p = np.asarray(src, np.float64)
    H, W = p.shape
    r = int(radius)
    Ip = np.pad(I, ((r, r), (r, r), (0, 0)), mode="symmetric")
    pp = np.pad(p, r, mode="symmetric")
    a = np.zeros((H, W, 3))
    b = np.zeros((H, W))
    for y in range(H):
        for x in range(W):
            wI = Ip[y:y + 2 * r + 1, x:x + 2 * r + 1].reshape(-1, 3)
            wp = pp[y:y + 2 * r + 1, x:x + 2 * r + 1].reshape(-1)
            mu, mp_ = wI.mean(0), wp.mean()
            cov = (wI * wp[:, None]).mean(0) - mu * mp_
            sigma = (wI[:, :, None] * wI[:, None, :]).mean(0) - np.outer(mu, mu)
            a[y, x] = np.linalg.solve(sigma + eps * np.eye(3), cov)
            b[y, x] = mp_ - a[y, x] @ mu
    ap = np.pad(a, ((r, r), (r, r), (0, 0)), mode="symmetric")
    bp = np.pad(b, r, mode="symmetric")
    q = np.zeros((H, W))
    for y in range(H):
        for x in range(W):
            ma = ap[y:y + 2 * r + 1, x:x + 2 * r + 1].reshape(-1, 3).mean(0)
            mb = bp[y:y + 2 * r + 1, x:x + 2 * r + 1].mean()
            q[y, x] = ma @ I[y, x] + mb
    return q


def box_pixel_bounds(box_xyxy, height: int, width: int) -> tuple[int, int, int, int]:
    """``(u0, v0, u1, v1)``: the pixel rows ``v0:v1`` and columns ``u0:u1`` a pixel-edge box
    ``x1, y1, x2, y2`` touches, clipped to the image."""
    x1, y1, x2, y2 = [float(v) for v in box_xyxy]
    return (int(max(np.floor(x1), 0)), int(max(np.floor(y1), 0)),
            int(min(np.ceil(x2), width)), int(min(np.ceil(y2), height)))


def refine_mask_window(rgb: np.ndarray, mask: np.ndarray, box_xyxy=None,
                       config: GuidedRefineConfig | None = None) -> tuple[tuple[int, int], np.ndarray] | None:
    """The refined mask in the window it was computed in: ``((x0, y0), window)``, the window a
    boolean array whose pixel (0, 0) is image pixel (x0, y0); None for an empty mask. The filter
    runs in the mask's box (``box_xyxy``, pixels; default the mask's extent) widened by twice the
    radius. Avoids full-image arrays (see :func:`refine_mask_guided`)."""
    cfg = config or GuidedRefineConfig()
    H, W = mask.shape
    if box_xyxy is None:
        ys, xs = np.nonzero(mask)
        if len(ys) == 0:
            return None
        box_xyxy = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    u0, v0, u1, v1 = box_pixel_bounds(box_xyxy, H, W)
    area = int(np.count_nonzero(mask[v0:v1, u0:u1])) if (u1 > u0 and v1 > v0) else 0
    if area == 0:
        return None
    r = int(np.clip(round(cfg.radius_scale * np.sqrt(area)), cfg.r_min, cfg.r_max))
    pad = 2 * r
    y0, y1_ = max(v0 - pad, 0), min(v1 + pad, H)
    x0, x1_ = max(u0 - pad, 0), min(u1 + pad, W)
    guide = rgb[y0:y1_, x0:x1_].astype(np.float32) * np.float32(1 / 255)
    src = mask[y0:y1_, x0:x1_].astype(np.float32)
    s = max(1, r // cfg.subsample_per) if cfg.subsample_per > 0 else 1
    q = guided_filter_rgb(guide, src, r, cfg.eps, subsample=s)
    return (x0, y0), q > cfg.threshold


def refine_mask_guided(rgb: np.ndarray, mask: np.ndarray, box_xyxy=None,
                       config: GuidedRefineConfig | None = None) -> np.ndarray:
    """One instance mask refined on the image's colour edges (see the module docstring). The
    filter runs in the mask's box (``box_xyxy``, pixels; default the mask's extent) widened by
    twice the radius; the refined mask may grow into that margin. An empty mask is returned as is."""
    got = refine_mask_window(rgb, mask, box_xyxy, config)
    if got is None:
        return mask.copy()
    (x0, y0), win = got
    out = np.zeros_like(mask, dtype=bool)
    out[y0:y0 + win.shape[0], x0:x0 + win.shape[1]] = win
    return out


def refine_masks_guided(rgb: np.ndarray, masks: np.ndarray, boxes_xyxy: np.ndarray | None = None,
                        config: GuidedRefineConfig | None = None) -> np.ndarray:
    """(N, H, W) boolean instance masks of one RGB image → refined (N, H, W) (each on its own,
    :func:`refine_mask_guided`)."""
    rgb = np.asarray(rgb)
    masks = np.asarray(masks, bool)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[:2] != masks.shape[1:]:
        raise ValueError(f"rgb must be (H, W, 3) matching masks (N, H, W); got {rgb.shape} and {masks.shape}")
    out = np.zeros_like(masks)
    for i in range(len(masks)):
        got = refine_mask_window(rgb, masks[i], None if boxes_xyxy is None else boxes_xyxy[i], config)
        if got is None:
            out[i] = masks[i]
            continue
        (x0, y0), win = got
        out[i, y0:y0 + win.shape[0], x0:x0 + win.shape[1]] = win
    return out
