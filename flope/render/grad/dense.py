"""Pure-PyTorch dense compositing (no tiles): the slow twin of :mod:`.composite`, for tests and
the benchmark. Every pixel visits every valid Gaussian in stable depth order with the same
rules (α = min(0.99, o·exp(-q/2)), skip α < 1/255, stop before T < 1e-4); autograd does the
backward."""

from __future__ import annotations

import torch

from ..types import ALPHA_MAX, ALPHA_MIN, T_MIN


def composite_dense(means2d: torch.Tensor, conics: torch.Tensor, feats: torch.Tensor, opacities: torch.Tensor,
                    depths: torch.Tensor, valid: torch.Tensor, width: int, height: int,
                    background: torch.Tensor) -> torch.Tensor:
    """(H, W, F) = Σ T·α·feat + T_final·background, differentiable by autograd."""
    dt = feats.dtype
    v, u = torch.meshgrid(torch.arange(height, dtype=dt), torch.arange(width, dtype=dt), indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    idx = torch.nonzero(valid).reshape(-1)
    idx = idx[torch.argsort(depths.detach()[idx], stable=True)]
    T = torch.ones_like(u)
    active = torch.ones_like(u, dtype=torch.bool)
    acc = torch.zeros(u.shape[0], feats.shape[1], dtype=dt)
    for g in idx.tolist():
        dx = u - means2d[g, 0]
        dy = v - means2d[g, 1]
        q = conics[g, 0] * dx * dx + 2.0 * conics[g, 1] * dx * dy + conics[g, 2] * dy * dy
        alpha = torch.clamp(opacities[g] * torch.exp(-0.5 * q), max=ALPHA_MAX)
        hit = active & (alpha.detach() >= ALPHA_MIN)
        test_T = T * (1.0 - alpha)
        stop = hit & (test_T.detach() < T_MIN)
        active = active & ~stop
        blend = hit & ~stop
        w = torch.where(blend, alpha * T, torch.zeros_like(T))
        acc = acc + w[:, None] * feats[g][None, :]
        T = torch.where(blend, test_T, T)
    out = acc + T[:, None] * background.reshape(1, -1).to(dt)
    return out.reshape(height, width, -1)
