"""Differentiable CPU Gaussian-splatting rasterizer (gsplat-style split, PyTorch + numba).

    out = render_differentiable(params, camera, world_from_camera, background=(0, 0, 0), sh_degree=3)
    loss(out["rgb"], target).backward()

Two stages: :func:`~flope.render.grad.project.project_gaussians` (PyTorch; autograd does its
backward) and :func:`~flope.render.grad.composite.composite` (a torch.autograd.Function whose
forward and backward are numba tile kernels). Same image model and conventions as
:func:`flope.render.rasterize` (OpenCV axes, pixel centres at integer coordinates,
``world_from_camera`` 4×4, wxyz quaternions, metres); its ``rgb`` equals rasterize's before
the final clip to [0, 1].
"""

from __future__ import annotations

import numpy as np
import torch

from .composite import TileBinning, bin_gaussians, composite
from .project import Projected, project_gaussians, quat_to_rotmat, sh_to_colour

__all__ = ["render_differentiable", "project_gaussians", "composite", "bin_gaussians", "TileBinning",
           "Projected", "quat_to_rotmat", "sh_to_colour", "PARAM_KEYS"]

#: the tensors of ``params``: means (N,3), quats wxyz (N,4), log_scales (N,3),
#: opacity_logits (N,), sh (N,K,3) (or sh_dc (N,1,3) + sh_rest (N,K-1,3))
PARAM_KEYS = ("means", "quats", "log_scales", "opacity_logits", "sh")


def _sh(params: dict) -> torch.Tensor:
    if "sh" in params:
        return params["sh"]
    return torch.cat([params["sh_dc"], params["sh_rest"]], dim=1)


def render_differentiable(params: dict, camera, world_from_camera: np.ndarray, background=(0.0, 0.0, 0.0),
                          sh_degree: int = 3, near: float = 0.01, far: float = 100.0, tile: int = 16) -> dict:
    """Render one view differentiably.

    Returns a dict of torch tensors: ``rgb`` (H, W, 3) composited over ``background`` (not
    clipped), ``alpha`` (H, W) accumulated opacity 1 - T, ``depth`` (H, W) **expected z-depth**
    Σ wᵢ zᵢ / alpha (0 where alpha is 0; differentiable, unlike rasterize's median depth),
    ``means2d`` (N, 2) the projected means (call ``retain_grad()`` on it before backward to
    read the screen-space gradient), and ``binning`` (the :class:`TileBinning`: radii in px,
    visibility, and after backward the per-Gaussian absgrad).
    """
    sh = _sh(params)
    deg = min(int(sh_degree), int(round(np.sqrt(sh.shape[1]))) - 1)
    pr = project_gaussians(params["means"], params["quats"], params["log_scales"], params["opacity_logits"], sh,
                           camera, world_from_camera, deg, near=near, far=far)
    ones = torch.ones_like(pr.depths)[:, None]
    feats = torch.cat([pr.colours, pr.depths[:, None], ones], dim=1)
    bg = torch.cat([torch.as_tensor(background, dtype=feats.dtype).reshape(3), torch.zeros(2, dtype=feats.dtype)])
    img, binning = composite(pr.means2d, pr.conics, feats, pr.opacities, pr.depths, pr.valid, camera, bg, tile)
    alpha = img[..., 4]
    solid = alpha > 1e-8
    depth = torch.where(solid, img[..., 3] / torch.where(solid, alpha, torch.ones_like(alpha)), torch.zeros_like(alpha))
    return {"rgb": img[..., :3], "alpha": alpha, "depth": depth, "means2d": pr.means2d, "binning": binning}
