"""GPU backend: :func:`gsplat.rasterization` (CUDA only) with flope's conventions.

Conversions:

- ``viewmats`` = camera_from_world (OpenCV axes, as gsplat);
- gsplat puts pixel centres at (j + 0.5, i + 0.5) while flope (OpenCV) puts them at integer
  coordinates, so ``K`` gets cx + 0.5, cy + 0.5;
- colours: SH coefficients (N, K, 3) with ``sh_degree``; ``eps2d = 0.3``, classic mode;
- depth: gsplat has no median depth, so this backend returns gsplat's **expected** depth
  ("RGB+ED": Σ w z / Σ w) where alpha >= 0.5 and 0 elsewhere. Where the numba backend's median
  depth is exact, this one blends z across edges;
- flower ids: a second pass renders one-hot id channels (64 per pass) and takes the id with
  the largest accumulated weight where alpha >= 0.5 (the Gaussian-weighted majority, not the
  median Gaussian's id; the two agree away from edges).

Untested here (no CUDA on the development machine); tests skip it.
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry.camera import PinholeCamera
from ..geometry.rotations import invert_rigid
from .prepare import PreparedGaussians
from .types import EPS_2D, RenderOutput


def gsplat_available() -> bool:
    try:
        import torch
        if not torch.cuda.is_available():
            return False
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def _require():
    try:
        import torch
    except Exception as e:  # pragma: no cover
        raise RuntimeError(f"backend='gsplat' needs PyTorch with CUDA: {e}") from None
    if not torch.cuda.is_available():
        raise RuntimeError("backend='gsplat' needs a CUDA GPU (torch.cuda.is_available() is False); "
                           "use backend='numba'")
    try:
        import gsplat
    except Exception as e:
        raise RuntimeError(f"backend='gsplat' needs the gsplat package (pip install gsplat): {e}") from None
    return torch, gsplat


def rasterize_gsplat(gaussians: PreparedGaussians, camera: PinholeCamera, world_from_camera: np.ndarray, *,
                     background_rgb=(0.0, 0.0, 0.0), near: float = 0.01, far: float = 100.0,
                     sh_degree: int = 0, tile_size: int = 16) -> RenderOutput:
    torch, gsplat = _require()
    t0 = time.perf_counter()
    dev = torch.device("cuda")
    cloud = gaussians.cloud
    k = (sh_degree + 1) ** 2
    means = torch.as_tensor(cloud.means, device=dev)
    quats = torch.nn.functional.normalize(torch.as_tensor(cloud.quats_wxyz, device=dev), dim=-1)
    scales = torch.exp(torch.as_tensor(cloud.log_scales, device=dev))
    opac = torch.as_tensor(gaussians.opacity, device=dev)
    sh = torch.as_tensor(np.ascontiguousarray(cloud.sh[:, :k, :]), device=dev)
    cfw = invert_rigid(np.asarray(world_from_camera, dtype=np.float64))
    viewmats = torch.as_tensor(cfw, dtype=torch.float32, device=dev)[None]
    Km = torch.tensor([[camera.fx, 0.0, camera.cx + 0.5], [0.0, camera.fy, camera.cy + 0.5], [0.0, 0.0, 1.0]],
                      dtype=torch.float32, device=dev)[None]
    W, H = camera.width, camera.height
    common = dict(means=means, quats=quats, scales=scales, opacities=opac, viewmats=viewmats, Ks=Km,
                  width=W, height=H, near_plane=float(near), far_plane=float(far), eps2d=EPS_2D,
                  packed=False, tile_size=int(tile_size), rasterize_mode="classic")
    bg = torch.tensor(background_rgb, dtype=torch.float32, device=dev).reshape(1, 1, 3)
    colors, alphas, meta = gsplat.rasterization(colors=sh, sh_degree=int(sh_degree), render_mode="RGB+ED",
                                                **common)
    alpha = alphas[0, ..., 0]
    # composite over the background here (RGB channels only; "ED" is already normalised)
    rgb = (colors[0, ..., :3] + (1.0 - alpha)[..., None] * bg).clamp(0.0, 1.0)
    solid = alpha >= 0.5
    depth = torch.where(solid, colors[0, ..., 3], torch.zeros_like(alpha))
    ids = torch.full((H, W), -1, dtype=torch.int32, device=dev)
    if gaussians.has_ids:
        fid = torch.as_tensor(gaussians.flower_id.astype(np.int64), device=dev)
        uniq = torch.unique(fid[fid >= 0])
        best = torch.zeros((H, W), device=dev)
        for s in range(0, int(uniq.numel()), 64):
            chunk = uniq[s:s + 64]
            onehot = (fid[:, None] == chunk[None, :]).float()
            acc, _, _ = gsplat.rasterization(colors=onehot, sh_degree=None, render_mode="RGB", **common)
            val, arg = acc[0].max(dim=-1)
            better = val > best
            ids = torch.where(better, chunk[arg].to(torch.int32), ids)
            best = torch.where(better, val, best)
        ids = torch.where(solid & (best > 0), ids, torch.full_like(ids, -1))
    torch.cuda.synchronize()
    t1 = time.perf_counter()
    n_blends = 0
    if isinstance(meta, dict) and "flatten_ids" in meta:
        n_blends = int(meta["flatten_ids"].numel())  # Gaussian-tile pairs (gsplat does not count pixels)
    return RenderOutput(rgb=rgb.cpu().numpy().astype(np.float32), depth=depth.cpu().numpy().astype(np.float32),
                        alpha=alpha.cpu().numpy().astype(np.float32), flower_id=ids.cpu().numpy(),
                        n_blends=n_blends, timings={"total": t1 - t0})
