"""Differentiable tile compositing: a :class:`torch.autograd.Function` over numba kernels.

    out = composite(means2d, conics, feats, opacities, depths, valid, camera, background)

Inputs per Gaussian (N of them, from :func:`flope.render.grad.project.project_gaussians`):
``means2d`` (N, 2) px, ``conics`` (N, 3) = (a, b, c) of Σ2D⁻¹, ``feats`` (N, F) channels to
blend (colour, and e.g. z and a constant 1 for depth and alpha), ``opacities`` (N,),
``depths`` (N,) camera z (sort keys only, no gradient), ``valid`` (N,) bool.
Output (H, W, F): Σᵢ Tᵢ·αᵢ·featᵢ + T_final·background (``background`` (F,)).

Image model (identical to :mod:`flope.render`): support q <= 2 ln(255·opacity) binned into
16 px tiles with flope.render's exact ellipse–tile test, Gaussians depth sorted (stable);
per pixel front to back: α = min(0.99, o·exp(-q/2)); skipped if α < 1/255; the pixel stops at
the first Gaussian that would push T below 1e-4 (not blended). The forward pass saves each
pixel's final T and last blended Gaussian; the backward pass walks back to front from there
(INRIA / gsplat), recovering T as T/(1-α). The clamp α = 0.99 passes no gradient. Gradients
flow to means2d, conics, feats and opacities.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .. import _kernels as RK
from ..numba_backend import sort_into_tiles
from . import _composite_kernels as CK

_LN255 = math.log(255.0)


@dataclass
class TileBinning:
    """Per-view tile lists (from :func:`bin_gaussians`) and, after backward, ``absgrad``
    (N, 2): Σ over tiles of |dL/dmeans2d| (gsplat's absgrad densification statistic)."""

    width: int
    height: int
    tile: int
    ntx: int
    tile_start: np.ndarray
    tile_gauss: np.ndarray
    qmax: np.ndarray
    ey: np.ndarray
    radius: np.ndarray  # (N,) px, max half extent of the support ellipse; 0 = culled
    absgrad: np.ndarray | None = field(default=None)

    @property
    def visible(self) -> np.ndarray:
        return self.radius > 0


def bin_gaussians(means2d: np.ndarray, conics: np.ndarray, opacities: np.ndarray, depths: np.ndarray,
                  valid: np.ndarray, camera, tile: int = 16) -> TileBinning:
    """Cull and bin Gaussians into tiles exactly as :mod:`flope.render.numba_backend` does
    (support ellipse q <= 2 ln(255·o), pixel bounding box on the image, exact tile test)."""
    W, H = int(camera.width), int(camera.height)
    n = means2d.shape[0]
    m = np.asarray(means2d, np.float64)
    a, b, c = (np.asarray(conics[:, i], np.float64) for i in range(3))
    o = np.asarray(opacities, np.float64)
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        qmax = 2.0 * (np.log(np.maximum(o, 1e-300)) + _LN255)
        keep = np.asarray(valid, bool) & (o > 0) & (qmax > 0) & (det > 0) & (a > 0)
        safe = np.where(keep, det, 1.0)
        ex = np.where(keep, np.sqrt(np.maximum(qmax * c / safe, 0.0)), 0.0)
        ey = np.where(keep, np.sqrt(np.maximum(qmax * a / safe, 0.0)), 0.0)
    mx, my = m[:, 0], m[:, 1]
    x0, x1 = np.ceil(mx - ex), np.floor(mx + ex)
    y0, y1 = np.ceil(my - ey), np.floor(my + ey)
    keep &= ~((x1 < 0) | (y1 < 0) | (x0 > W - 1) | (y0 > H - 1) | (x1 < x0) | (y1 < y0))
    keep &= np.isfinite(mx) & np.isfinite(my)
    x0, y0 = np.clip(x0, 0, W - 1), np.clip(y0, 0, H - 1)
    x1, y1 = np.clip(x1, 0, W - 1), np.clip(y1, 0, H - 1)
    params = np.zeros((n, RK.N_PARAMS), np.float32)
    params[:, RK.P_MX], params[:, RK.P_MY] = mx, my
    params[:, RK.P_A], params[:, RK.P_B], params[:, RK.P_C] = a, b, c
    params[:, RK.P_O] = o
    params[:, RK.P_QMAX] = np.where(keep, qmax, 0.0)
    params[:, RK.P_EY] = ey
    params[:, RK.P_DET] = det
    rect = np.full((n, 4), -1, np.int32)
    rect[:, 0] = np.where(keep, x0 // tile, 0)
    rect[:, 1] = np.where(keep, y0 // tile, 0)
    rect[keep, 2] = (x1[keep] // tile).astype(np.int32)
    rect[keep, 3] = (y1[keep] // tile).astype(np.int32)
    ntx = (W + tile - 1) // tile
    ntiles = np.zeros(n, np.int64)
    if n:
        CK.count_tiles_kernel(params, rect, int(tile), int(ntx), ntiles)
    z = np.where(keep, np.asarray(depths, np.float64), np.inf)
    tile_start, tile_gauss, ntx, _ = sort_into_tiles(params, z, rect, ntiles, camera, int(tile))
    radius = np.where(ntiles > 0, np.maximum(ex, ey), 0.0)
    return TileBinning(W, H, int(tile), int(ntx), tile_start, tile_gauss, np.where(keep, qmax, 0.0), ey, radius)


def _np64(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to("cpu", torch.float64).numpy())


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, feats, opacities, background, binning: TileBinning):
        m, cn, ft, op = _np64(means2d), _np64(conics), _np64(feats), _np64(opacities)
        bg = _np64(background).reshape(-1)
        H, W, F = binning.height, binning.width, ft.shape[1]
        acc = np.zeros((H, W, F))
        T = np.ones((H, W))
        last = np.full((H, W), -1, np.int64)
        if binning.tile_gauss.size:
            CK.forward_kernel(binning.tile_start, binning.tile_gauss, m, cn, op, ft, binning.qmax, binning.ey,
                              W, H, binning.tile, binning.ntx, acc, T, last)
        out = acc + T[..., None] * bg[None, None, :]
        ctx.saved = (m, cn, ft, op, bg, T, last, binning)
        ctx.meta = (means2d.dtype, means2d.device)
        return torch.from_numpy(out).to(dtype=feats.dtype, device=feats.device)

    @staticmethod
    def backward(ctx, grad_out):
        m, cn, ft, op, bg, T, last, bn = ctx.saved
        dtype, device = ctx.meta
        n, F = ft.shape
        go = _np64(grad_out)
        M = bn.tile_gauss.size
        gm, gc, gop, gf = np.zeros((M, 2)), np.zeros((M, 3)), np.zeros(M), np.zeros((M, F))
        if M:
            CK.backward_kernel(bn.tile_start, bn.tile_gauss, m, cn, op, ft, bn.qmax, bn.ey, bn.width, bn.height,
                               bn.tile, bn.ntx, bg, T, last, go, gm, gc, gop, gf)
        om, oc, oo, of, oabs = np.zeros((n, 2)), np.zeros((n, 3)), np.zeros(n), np.zeros((n, F)), np.zeros((n, 2))
        if M:
            CK.reduce_kernel(bn.tile_gauss, gm, gc, gop, gf, om, oc, oo, of, oabs)
        bn.absgrad = oabs if bn.absgrad is None else bn.absgrad + oabs

        def t(x):
            return torch.from_numpy(x).to(dtype=dtype, device=device)
        return t(om), t(oc), t(of), t(oo), None, None


def composite(means2d: torch.Tensor, conics: torch.Tensor, feats: torch.Tensor, opacities: torch.Tensor,
              depths: torch.Tensor, valid: torch.Tensor, camera, background, tile: int = 16,
              binning: TileBinning | None = None) -> tuple[torch.Tensor, TileBinning]:
    """Composite N projected Gaussians into an (H, W, F) image (see the module docstring).
    Returns (image, binning); ``binning`` (tile lists, radii, and after backward ``absgrad``)
    may be passed back in to reuse the tile lists for the same projected Gaussians."""
    if binning is None:
        binning = bin_gaussians(_np64(means2d), _np64(conics), _np64(opacities), _np64(depths),
                                valid.detach().cpu().numpy().astype(bool), camera, tile)
    bg = torch.as_tensor(background, dtype=feats.dtype).reshape(-1)
    if bg.numel() != feats.shape[1]:
        raise ValueError(f"background has {bg.numel()} channels, feats has {feats.shape[1]}")
    return _Composite.apply(means2d, conics, feats, opacities, bg, binning), binning
