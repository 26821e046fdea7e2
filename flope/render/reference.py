"""Slow, obviously-correct twin of the fast rasterizer (NumPy, float64, no tiles).

Same image model as :mod:`flope.render.numba_backend` (standard 3DGS, INRIA / gsplat):

1. project means with ``camera_from_world``; cull z < near or z > far;
2. Σ = R S S^T R^T; EWA 2D covariance J W Σ W^T J^T with the Jacobian evaluated at the mean
   clamped to |x/z| <= 1.3 tan(fov_x/2) (same for y); add 0.3 px² to the diagonal; cull if
   det <= 0; conic = inverse;
3. colour from SH (INRIA constants) with dir = normalise(mean - camera centre), + 0.5, clamp >= 0;
4. for every pixel (u = column, v = row, centres at integer coordinates) visit **all**
   Gaussians sorted by z (stable): alpha = min(0.99, o·exp(-½ dᵀ Σ2D⁻¹ d)); skip if
   alpha < 1/255; if T·(1-alpha) < 1e-4 the pixel stops (this Gaussian not blended);
   else C += T·alpha·colour, T *= 1-alpha. Median depth / flower id = the Gaussian at which
   1 - T first reaches >= 0.5. rgb = clip(C + T·background, 0, 1).

There is no bounding box or tile culling: the alpha threshold is the only support test, so
the result is independent of tiling (the fast kernel's exact culling must reproduce it).
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry.camera import PinholeCamera
from ..geometry.rotations import invert_rigid
from ..scene.gaussians import GaussianCloud
from .prepare import PreparedGaussians, covariance_3d
from .sh import sh_to_rgb
from .types import ALPHA_MAX, ALPHA_MIN, EPS_2D, T_MIN, RenderOutput, jacobian_clamp_limits


def project_reference(cloud: GaussianCloud, camera: PinholeCamera, world_from_camera: np.ndarray,
                      near: float, far: float, sh_degree: int):
    """Per-Gaussian screen-space quantities in float64.

    Returns (keep (N,) bool, mean2d (N,2), z (N,), conic (N,3) = (A00, A01, A11) of Σ2D⁻¹,
    rgb (N,3), opacity (N,)).
    """
    cfw = invert_rigid(np.asarray(world_from_camera, dtype=np.float64))
    R, t = cfw[:3, :3], cfw[:3, 3]
    means = cloud.means.astype(np.float64)
    p = means @ R.T + t
    z = p[:, 2]
    keep = (z >= near) & (z <= far)
    zs = np.where(keep, z, 1.0)
    xn, xp, yn, yp = jacobian_clamp_limits(camera)
    tx = np.clip(p[:, 0] / zs, -xn, xp) * zs
    ty = np.clip(p[:, 1] / zs, -yn, yp) * zs
    n = len(cloud)
    J = np.zeros((n, 2, 3))
    J[:, 0, 0] = camera.fx / zs
    J[:, 0, 2] = -camera.fx * tx / (zs * zs)
    J[:, 1, 1] = camera.fy / zs
    J[:, 1, 2] = -camera.fy * ty / (zs * zs)
    T = J @ R  # (n,2,3)
    cov3 = covariance_3d(cloud.log_scales, cloud.quats_wxyz)
    cov2 = T @ cov3 @ np.swapaxes(T, 1, 2)
    cov2[:, 0, 0] += EPS_2D
    cov2[:, 1, 1] += EPS_2D
    det = cov2[:, 0, 0] * cov2[:, 1, 1] - cov2[:, 0, 1] ** 2
    keep &= det > 0
    det = np.where(det > 0, det, 1.0)
    conic = np.stack([cov2[:, 1, 1] / det, -cov2[:, 0, 1] / det, cov2[:, 0, 0] / det], axis=1)
    mean2d = np.stack([camera.fx * p[:, 0] / zs + camera.cx, camera.fy * p[:, 1] / zs + camera.cy], axis=1)
    campos = np.asarray(world_from_camera, dtype=np.float64)[:3, 3]
    dirs = means - campos
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    rgb = sh_to_rgb(cloud.sh, dirs, sh_degree)
    opacity = 1.0 / (1.0 + np.exp(-cloud.opacity_logit.astype(np.float64)))
    return keep, mean2d, z, conic, rgb, opacity


def rasterize_reference(gaussians: GaussianCloud | PreparedGaussians, camera: PinholeCamera,
                        world_from_camera: np.ndarray, *, background_rgb=(0.0, 0.0, 0.0),
                        near: float = 0.01, far: float = 100.0, sh_degree: int | None = None,
                        tile_size: int = 16) -> RenderOutput:
    """Render with the slow twin (see the module docstring). ``tile_size`` is ignored.

    ``n_blends`` counts the (Gaussian, pixel) pairs with alpha >= 1/255 visited while the pixel
    was still active.
    """
    t0 = time.perf_counter()
    cloud = gaussians.cloud if isinstance(gaussians, PreparedGaussians) else gaussians
    deg = cloud.sh_degree if sh_degree is None else min(int(sh_degree), cloud.sh_degree)
    H, W = camera.height, camera.width
    keep, mean2d, z, conic, rgb, opacity = project_reference(cloud, camera, world_from_camera, near, far, deg)
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(z[idx], kind="stable")]
    fids = cloud.flower_id if cloud.flower_id is not None else np.full(len(cloud), -1, np.int32)
    t1 = time.perf_counter()

    v, u = np.mgrid[0:H, 0:W]
    u = u.ravel().astype(np.float64)
    v = v.ravel().astype(np.float64)
    npx = H * W
    T = np.ones(npx)
    C = np.zeros((npx, 3))
    depth = np.zeros(npx)
    ids = np.full(npx, -1, np.int32)
    active = np.ones(npx, bool)
    n_blends = 0
    for g in idx:
        if not active.any():
            break
        dx = u - mean2d[g, 0]
        dy = v - mean2d[g, 1]
        q = conic[g, 0] * dx * dx + 2.0 * conic[g, 1] * dx * dy + conic[g, 2] * dy * dy
        alpha = np.minimum(ALPHA_MAX, opacity[g] * np.exp(-0.5 * q))
        hit = active & (alpha >= ALPHA_MIN)
        if not hit.any():
            continue
        n_blends += int(hit.sum())
        test_T = T * (1.0 - alpha)
        stop = hit & (test_T < T_MIN)
        active &= ~stop
        blend = hit & ~stop
        w = np.where(blend, alpha * T, 0.0)
        C += w[:, None] * rgb[g][None, :]
        median = blend & (T > 0.5) & (test_T <= 0.5)
        depth[median] = z[g]
        ids[median] = fids[g]
        T = np.where(blend, test_T, T)
    bg = np.asarray(background_rgb, dtype=np.float64).reshape(1, 3)
    out_rgb = np.clip(C + T[:, None] * bg, 0.0, 1.0)
    t2 = time.perf_counter()
    return RenderOutput(
        rgb=out_rgb.reshape(H, W, 3).astype(np.float32),
        depth=depth.reshape(H, W).astype(np.float32),
        alpha=(1.0 - T).reshape(H, W).astype(np.float32),
        flower_id=ids.reshape(H, W),
        n_blends=n_blends,
        timings={"project": t1 - t0, "blend": t2 - t1, "total": t2 - t0},
    )
