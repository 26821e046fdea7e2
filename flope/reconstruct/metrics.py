"""Image metrics for reconstruction: PSNR and SSIM (Wang et al. 2004; 11×11 Gaussian window,
σ = 1.5, C1 = 0.01², C2 = 0.03², zero padding, as INRIA 3DGS's training and evaluation code).

Images are (H, W, 3) in [0, 1], NumPy arrays or torch tensors; :func:`ssim_torch` is the
differentiable form the training loss uses."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


def psnr(a, b, mask=None) -> float:
    """Peak signal-to-noise ratio in dB of two images in [0, 1] (optionally over ``mask`` (H, W))."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"psnr: shapes differ, {a.shape} vs {b.shape}")
    d = (a - b) ** 2
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    mse = float(d.mean()) if d.size else 0.0
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)


def gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2
    g = np.exp(-x * x / (2 * sigma * sigma))
    return g / g.sum()


@njit(parallel=True, fastmath=True, cache=True)
def _blur_kernel(z, g, out):
    """Separable blur of (C, H, W) with the symmetric 1D kernel ``g``, zero padding ("same")."""
    C, H, W = z.shape
    p = g.size // 2
    tmp = np.zeros_like(z)
    for ch in prange(C * H):
        c = ch // H
        y = ch - c * H
        for i in range(g.size):
            gi = g[i]
            for x in range(max(0, p - i), min(W, W + p - i)):
                tmp[c, y, x] += gi * z[c, y, x + i - p]
    for ch in prange(C * H):
        c = ch // H
        y = ch - c * H
        for x in range(W):
            out[c, y, x] = 0.0
        for i in range(g.size):
            yy = y + i - p
            if 0 <= yy < H:
                gi = g[i]
                for x in range(W):
                    out[c, y, x] += gi * tmp[c, yy, x]


def _blur_np(z: np.ndarray, g: np.ndarray) -> np.ndarray:
    out = np.empty_like(z)
    _blur_kernel(z, g.astype(z.dtype), out)
    return out


def _blur_function():
    import torch

    class _Blur(torch.autograd.Function):
        """Zero-padded separable Gaussian blur of (C, H, W) on the CPU (numba); a symmetric
        kernel with zero padding is self-adjoint, so the backward pass is the same blur."""

        @staticmethod
        def forward(ctx, z, g):
            ctx.g = g
            return torch.from_numpy(_blur_np(np.ascontiguousarray(z.detach().numpy()), g))

        @staticmethod
        def backward(ctx, grad):
            return torch.from_numpy(_blur_np(np.ascontiguousarray(grad.detach().numpy()), ctx.g)), None
    return _Blur


_BLUR = None


def _blur(z, size: int):
    """Blur (C, H, W) with the SSIM window: numba on CPU tensors, conv2d elsewhere."""
    global _BLUR
    import torch
    import torch.nn.functional as Fn
    g = gaussian_window(size)
    if z.device.type == "cpu":
        if _BLUR is None:
            _BLUR = _blur_function()
        return _BLUR.apply(z.contiguous(), g)
    C = z.shape[0]
    gt = torch.as_tensor(g, dtype=z.dtype, device=z.device)
    p = size // 2
    x = Fn.conv2d(z[None], gt.reshape(1, 1, 1, size).expand(C, 1, 1, size), padding=(0, p), groups=C)
    return Fn.conv2d(x, gt.reshape(1, 1, size, 1).expand(C, 1, size, 1), padding=(p, 0), groups=C)[0]


def ssim_torch(a, b, size: int = 11):
    """Mean SSIM of two (H, W, C) torch images (differentiable)."""
    import torch
    if a.shape != b.shape:
        raise ValueError(f"ssim: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
    C = a.shape[-1]
    x = a.permute(2, 0, 1)
    y = b.permute(2, 0, 1).to(a.dtype)
    st = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=0), size)
    mx, my = st[:C], st[C:2 * C]
    sxx = st[2 * C:3 * C] - mx * mx
    syy = st[3 * C:4 * C] - my * my
    sxy = st[4 * C:] - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return m.mean()


def ssim(a, b) -> float:
    """Mean SSIM of two (H, W, 3) images in [0, 1] (NumPy or torch)."""
    import torch
    ta = torch.as_tensor(np.asarray(a, np.float64))
    tb = torch.as_tensor(np.asarray(b, np.float64))
    with torch.no_grad():
        return float(ssim_torch(ta, tb))
