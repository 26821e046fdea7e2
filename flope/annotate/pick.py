"""Where a viewing ray meets the splats (for "add at clicked point")."""

from __future__ import annotations

import numpy as np

from ..scene import GaussianCloud


def pick_point(g: GaussianCloud, ray_origin: np.ndarray, ray_direction: np.ndarray,
               min_sigma: float = 0.001, max_sigma: float = 0.02, opacity_threshold: float = 0.5) -> np.ndarray | None:
    """First surface along a ray, in world metres: the point where the opacity accumulated
    front to back (each Gaussian contributing ``opacity · exp(-d²/2σ²)`` at its perpendicular
    distance ``d`` from the ray, σ its largest axis, clipped to [min_sigma, max_sigma])
    reaches ``opacity_threshold`` — the renderer's median-depth rule. None if it never does.
    """
    o = np.asarray(ray_origin, np.float64)
    d = np.asarray(ray_direction, np.float64)
    d = d / np.linalg.norm(d)
    M = g.means.astype(np.float64) - o
    t = M @ d
    sig = np.clip(g.scales.max(axis=1).astype(np.float64), min_sigma, max_sigma)
    front = t > 0
    perp2 = np.einsum("ij,ij->i", M, M) - t * t
    cand = front & (perp2 <= (3 * sig) ** 2)
    if not cand.any():
        return None
    idx = np.flatnonzero(cand)
    alpha = g.opacities[idx].astype(np.float64) * np.exp(-0.5 * perp2[idx] / sig[idx] ** 2)
    order = np.argsort(t[idx])
    a = np.clip(alpha[order], 0.0, 0.99)
    acc = 1.0 - np.cumprod(1.0 - a)
    hit = np.flatnonzero(acc >= opacity_threshold)
    if len(hit) == 0:
        return None
    return o + d * t[idx][order][hit[0]]
