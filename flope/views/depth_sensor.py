"""A RealSense D405-like depth sensor model applied to a rendered z-depth image.

The D405 is a short-range active-IR-free stereo camera (18 mm baseline) tuned for 7–50 cm
(its "ideal range"). Stereo depth error grows with the square of distance:
``σ_z(z) = σ_0 + z² · subpixel(z) / (f_px · baseline)``. Beyond the ideal range the camera
still returns depth (the SDK does not clip it; the FloPE authors' code reads depth out to
2.5–3 m), but it becomes unreliable, as the paper found: its optics are focused near, so the
far image blurs and the stereo match worsens — ``subpixel(z)`` grows by ``far_subpixel_gain``
per ideal range beyond ``ideal_max_m`` (σ_z 1.9 mm at 0.5 m, 14 mm at 1 m, 46 mm at 1.5 m
with the defaults; half of it a smooth field that does not average out over a flower), and
more pixels drop out (``far_dropout_gain``). Too close, too far (``max_depth_m``) and at
depth discontinuities (where the two views disagree) it returns no depth. This model
reproduces those effects:

- invalid (0) outside ``[min_depth_m, max_depth_m]`` and where the renderer saw nothing;
- holes at depth edges: pixels whose 3×3 neighbourhood spans more than ``edge_jump_m``
  (relative to depth), grown by ``edge_dilate_px``;
- random dropouts: ``dropout_prob`` of the pixels, in small blobs (more beyond the ideal range);
- noise: per-pixel Gaussian plus a smooth low-frequency field, both scaled by ``σ_z(z)``;
- quantisation to ``depth_scale_mm`` on disk.

All depths here are **z-depth** in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.camera import REF_WIDTH_PX

@dataclass(frozen=True)
class DepthSensorConfig:
    min_depth_m: float = 0.07
    max_depth_m: float = 1.5       # no depth beyond (0.5: only the ideal range)
    ideal_max_m: float = 0.50      # the D405's ideal range ends here; beyond it the error grows faster
    far_subpixel_gain: float = 1.0  # subpixel × (1 + gain·(z − ideal_max)/ideal_max) beyond ideal_max
    far_dropout_gain: float = 2.0   # dropout_prob × (1 + gain·(z − ideal_max)/ideal_max) beyond ideal_max
    baseline_m: float = 0.018
    focal_px: float = 645.0        # at the depth image's resolution (1280×720 D405)
    subpixel: float = 0.08         # stereo matching error in pixels (RealSense typical 0.05-0.1)
    sigma0_m: float = 0.0002
    lowfreq_fraction: float = 0.5  # share of σ that is spatially smooth (a wavy surface bias)
    edge_jump_rel: float = 0.04    # relative depth jump inside a 3×3 window that makes a hole
    edge_dilate_px: int = 1
    dropout_prob: float = 0.003
    depth_scale_mm: float = 0.1    # BOP depth_scale: stored uint16 × depth_scale = mm

    def sigma_m(self, z_m: np.ndarray) -> np.ndarray:
        """Standard deviation of depth noise at z-depth ``z_m`` (metres)."""
        return self.sigma0_m + np.square(z_m) * self.subpixel * self.far_factor(z_m, self.far_subpixel_gain) / (
            self.focal_px * self.baseline_m)

    def far_factor(self, z_m, gain: float):
        """1 within the ideal range, ``1 + gain · (z − ideal_max) / ideal_max`` beyond it."""
        return 1.0 + gain * np.maximum(0.0, np.asarray(z_m) - self.ideal_max_m) / self.ideal_max_m

    def scaled_to(self, width: int, ref_width: int = REF_WIDTH_PX) -> "DepthSensorConfig":
        from dataclasses import replace

        return replace(self, focal_px=self.focal_px * width / ref_width)


def simulate_depth(depth_z_m: np.ndarray, rng: np.random.Generator,
                   config: DepthSensorConfig = DepthSensorConfig()) -> np.ndarray:
    """Clean rendered z-depth (metres, 0 = nothing) -> D405-like measured z-depth (0 = invalid).

    The random draws are whole images, in a fixed order (dropout uniforms, white noise, the
    coarse field), so a seed gives the same measurement whatever the scene; the arithmetic on
    them is done only where it can change the result (the few dropout candidates, the valid
    pixels)."""
    z = np.asarray(depth_z_m, dtype=np.float32)
    h, w = z.shape
    valid = (z >= config.min_depth_m) & (z <= config.max_depth_m)
    # Depth edges: where a 3×3 window's range is a large fraction of the depth.
    zz = np.where(z > 0, z, np.float32(10.0))
    k = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(zz, k)
    zmin = cv2.erode(zz, k)
    edges = (zmax - zmin) > config.edge_jump_rel * np.maximum(zmin, 1e-3)
    if config.edge_dilate_px > 0:
        edges = cv2.dilate(edges.view(np.uint8), np.ones((2 * config.edge_dilate_px + 1,) * 2, np.uint8)).view(np.bool_)
    valid &= ~edges
    if config.dropout_prob > 0:
        u = rng.random((h, w))
        # a pixel is a seed when u < dropout_prob · far_factor(z); far_factor is largest at the
        # largest depth, so only pixels under that bound are candidates
        zmax = float(np.fmax.reduce(z, axis=None))   # NaN ignored
        bound = config.dropout_prob * float(config.far_factor(zmax, config.far_dropout_gain))
        cand = np.flatnonzero(u < bound)
        seeds = np.zeros(h * w, np.uint8)
        zc = z.reshape(-1)[cand]
        seeds[cand[u.reshape(-1)[cand] < config.dropout_prob * config.far_factor(zc, config.far_dropout_gain)]] = 1
        blobs = cv2.dilate(seeds.reshape(h, w), np.ones((3, 3), np.uint8)).view(np.bool_)
        valid &= ~blobs
    white = rng.standard_normal((h, w)).astype(np.float32)
    coarse = rng.standard_normal((max(2, h // 32), max(2, w // 32))).astype(np.float32)
    smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    a = config.lowfreq_fraction
    idx = np.flatnonzero(valid)
    zv = z.reshape(-1)[idx]
    noise = config.sigma_m(zv) * (np.sqrt(1 - a * a) * white.reshape(-1)[idx] + a * smooth.reshape(-1)[idx])
    out = np.zeros(h * w, np.float32)
    out[idx] = np.maximum((zv + noise).astype(np.float32), np.float32(0.0))
    return out.reshape(h, w)


def depth_to_uint16(depth_m: np.ndarray, depth_scale_mm: float = 0.1) -> np.ndarray:
    """Metres -> uint16 with BOP ``depth_scale`` (mm per unit). Values beyond range -> 0."""
    v = np.round(np.asarray(depth_m, np.float64) * 1000.0 / depth_scale_mm)
    v[(v < 0) | (v > 65535) | ~np.isfinite(v)] = 0
    return v.astype(np.uint16)


def depth_from_uint16(depth_u16: np.ndarray, depth_scale_mm: float) -> np.ndarray:
    """uint16 with BOP ``depth_scale`` (mm per unit) -> float32 metres (0 stays 0 = invalid)."""
    return (np.asarray(depth_u16, np.float32) * np.float32(depth_scale_mm / 1000.0)).astype(np.float32)
