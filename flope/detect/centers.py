"""The 2D centre of a flower instance from its mask.

The truth is ``GtFlower.center_px``: the projection of the flower origin, the top of the
pistil dome on the flower axis (docs/conventions.md). Candidate estimates from a mask:

- ``"centroid"``: mean of the mask pixels.
- ``"box"``: centre of the mask's bounding box.
- ``"core"``: centroid of the mask's *central region*, the pixels whose distance to the
  mask border is at least ``core_fraction`` of the largest such distance. Robust to ragged
  petal tips and to a petal cut off by an occluder, and it follows the thick middle of the
  flower where the pistil sits.
- ``"peak"``: the pixel farthest from the mask border (the inscribed circle's centre).
- ``"hull"`` (default): centroid of the mask's convex hull (filled). Fills the notches between
  petals and the bites an occluding leaf takes out of the outline, so it sits nearer the
  flower axis than the plain centroid, and unlike the box centre it uses the whole outline.

Measured on the embedded plant (57 views of the training render, 497 true flowers, exact
masks, px at 1280x720; mean / median / p95): hull 3.91 / 2.73 / 11.5, box 4.22 / 3.39 / 10.9,
(box + centroid) / 2 4.16 / 2.95 / 12.4, centroid 4.89 / 3.22 / 14.1, core 6.97 / 4.85 / 19.1,
peak 11.3 / 9.65 / 25.5; a pistil-colour centroid did not beat these (5.3 / 3.9 / 13.5). The
residual is mostly parallax: the pistil top stands above the petal plane, so oblique close
flowers project their origin off the petals' middle (flowers > 3000 px: 6-8 px for every method).

All return ``(u, v)`` in flope's pixel-centre convention. :func:`compare_center_methods`
measures them against the truth on a dataset (see ``flope eval detector --centers``).
"""

from __future__ import annotations

import cv2
import numpy as np

CENTER_METHODS = ("hull", "centroid", "box", "core", "peak")
DEFAULT_CENTER_METHOD = "hull"


def mask_center(mask: np.ndarray, method: str = DEFAULT_CENTER_METHOD, core_fraction: float = 0.5) -> np.ndarray:
    """(u, v) of one bool (H, W) mask by ``method`` (see module doc); NaN for an empty mask."""
    if method not in CENTER_METHODS:
        raise ValueError(f"center method must be one of {CENTER_METHODS}, got {method!r}")
    m8 = np.ascontiguousarray(mask, dtype=np.uint8)
    x0, y0, bw, bh = cv2.boundingRect(m8)
    if bw == 0 or bh == 0:
        return np.array([np.nan, np.nan])
    x1, y1 = x0 + bw - 1, y0 + bh - 1
    crop = m8[y0:y1 + 1, x0:x1 + 1]
    if method == "centroid":
        mo = cv2.moments(crop, binaryImage=True)
        return np.array([x0 + mo["m10"] / mo["m00"], y0 + mo["m01"] / mo["m00"]])
    if method == "box":
        return np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
    if method == "hull":
        contours, _ = cv2.findContours(crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        hull = cv2.convexHull(np.concatenate(contours, axis=0))
        filled = np.zeros_like(crop)
        cv2.fillPoly(filled, [hull.reshape(-1, 2)], 1)
        mo = cv2.moments(filled, binaryImage=True)
        return np.array([x0 + mo["m10"] / mo["m00"], y0 + mo["m01"] / mo["m00"]])
    # distance transform on the bounding-box crop (1 px zero border so edges count as border)
    pad = np.zeros((bh + 2, bw + 2), np.uint8)
    pad[1:-1, 1:-1] = crop
    dist = cv2.distanceTransform(pad, cv2.DIST_L2, 5)
    dmax = float(dist.max())
    if method == "peak":
        cy, cx = np.unravel_index(int(np.argmax(dist)), dist.shape)
        return np.array([x0 + cx - 1.0, y0 + cy - 1.0])
    w = np.where(dist >= core_fraction * dmax, dist, 0).astype(np.float32)
    mo = cv2.moments(w)
    return np.array([x0 - 1.0 + mo["m10"] / mo["m00"], y0 - 1.0 + mo["m01"] / mo["m00"]])


def mask_centers(masks: np.ndarray, method: str = DEFAULT_CENTER_METHOD) -> np.ndarray:
    """(N, 2) centres of (N, H, W) masks."""
    return np.array([mask_center(m, method) for m in masks], dtype=np.float64).reshape(len(masks), 2)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """(N, 4) ``x1, y1, x2, y2`` pixel-edge boxes of (N, H, W) bool masks (zeros when empty)."""
    out = np.zeros((len(masks), 4), np.float32)
    for i, m in enumerate(masks):
        cols = np.flatnonzero(m.any(axis=0))
        rows = np.flatnonzero(m.any(axis=1))
        if len(cols):
            out[i] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    return out
