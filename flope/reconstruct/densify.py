"""Adaptive density control of 3DGS training (Kerbl et al. 2023, INRIA's recipe).

Every ``densify_every`` iterations in the densification window, Gaussians whose mean
screen-space positional gradient (NDC units, averaged over the views that saw them) exceeds
``grad_threshold`` are **cloned** when small (max scale <= ``percent_dense`` × scene extent)
or **split** into two samples drawn from themselves with scales / 1.6 when large. Then
Gaussians with opacity < ``min_opacity``, and (after the first opacity reset) those wider than
``max_screen_px`` on screen or ``0.1`` × extent in the world, are pruned. The Adam moments of
surviving Gaussians are kept, new ones start at zero.
"""

from __future__ import annotations

import math

import torch

from ..render.grad import quat_to_rotmat

#: parameter tensors trained per Gaussian (first dimension N), in optimizer-group order
PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")


def inverse_sigmoid(x: float) -> float:
    return math.log(x / (1.0 - x))


class DensifyStats:
    """Per-Gaussian accumulators: Σ‖∇means2d‖ (NDC), number of views seen, max radius (px)."""

    def __init__(self, n: int, device=None):
        self.grad = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)
        self.max_radii = torch.zeros(n, device=device)

    def add(self, grad_px: torch.Tensor, visible: torch.Tensor, radii: torch.Tensor, width: int, height: int):
        """``grad_px`` (N, 2) dL/dmeans2d in pixels of a W×H view."""
        g = grad_px.detach().to(self.grad.dtype) * torch.tensor([0.5 * width, 0.5 * height], device=grad_px.device)
        n = g.norm(dim=-1)
        self.grad[visible] += n[visible]
        self.count[visible] += 1
        self.max_radii[visible] = torch.maximum(self.max_radii[visible], radii[visible].to(self.max_radii.dtype))

    def reset(self, n: int) -> None:
        """Zero the accumulators for ``n`` Gaussians (after each densification, as INRIA)."""
        dev = self.grad.device
        self.grad = torch.zeros(n, device=dev)
        self.count = torch.zeros(n, device=dev)
        self.max_radii = torch.zeros(n, device=dev)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"grad": self.grad, "count": self.count, "max_radii": self.max_radii}


def _edit(optimizer: torch.optim.Optimizer, params: dict, keep: torch.Tensor, new: dict[str, torch.Tensor]) -> None:
    """Keep the rows ``keep`` of every parameter and append ``new[name]``; Adam moments follow
    (zeros for the appended rows)."""
    for group in optimizer.param_groups:
        name = group["name"]
        old = group["params"][0]
        add = new[name].to(old.dtype)
        st = optimizer.state.pop(old, None)
        p = torch.nn.Parameter(torch.cat([old.detach()[keep], add], dim=0))
        if st:
            for key in ("exp_avg", "exp_avg_sq"):
                st[key] = torch.cat([st[key][keep], torch.zeros_like(add)], dim=0)
            optimizer.state[p] = st
        group["params"][0] = p
        params[name] = p


def densify_and_prune(params: dict, optimizer, stats: DensifyStats, *, grad_threshold: float, percent_dense: float,
                      extent: float, min_opacity: float, max_screen_px: float | None, max_gaussians: int,
                      generator: torch.Generator) -> dict[str, int]:
    """One densification step (see the module docstring). Returns counts cloned/split/pruned."""
    with torch.no_grad():
        n = params["means"].shape[0]
        avg = stats.grad / stats.count.clamp_min(1)
        cand = avg >= grad_threshold
        room = max(0, int(max_gaussians) - n)
        scale_max = params["log_scales"].exp().max(dim=1).values
        small = scale_max <= percent_dense * extent
        clone = cand & small
        split = cand & ~small
        # each clone adds one Gaussian, each split a net one: keep the strongest within the cap
        n_add = int(clone.sum() + split.sum())
        if n_add > room:
            score = torch.where(cand, avg, torch.full_like(avg, -1.0))
            top = torch.topk(score, room).indices if room > 0 else torch.zeros(0, dtype=torch.long, device=avg.device)
            sel = torch.zeros_like(cand)
            sel[top] = True
            clone &= sel
            split &= sel
        new = {k: params[k].detach()[clone] for k in PARAM_NAMES}
        # split: two samples from the Gaussian, scales / 1.6, the original removed
        si = torch.nonzero(split).reshape(-1)
        if si.numel():
            s = params["log_scales"].detach()[si].exp().repeat(2, 1)
            R = quat_to_rotmat(params["quats"].detach()[si]).repeat(2, 1, 1)
            eps = torch.randn(s.shape, generator=generator, dtype=s.dtype).to(s.device) * s
            xyz = (R @ eps[..., None])[..., 0] + params["means"].detach()[si].repeat(2, 1)
            parts = {"means": xyz, "log_scales": torch.log(s / 1.6)}
            for k in PARAM_NAMES:
                v = parts.get(k)
                if v is None:
                    v = params[k].detach()[si].repeat(2, *([1] * (params[k].dim() - 1)))
                new[k] = torch.cat([new[k], v], dim=0)
        # prune (originals of splits, transparent, too big)
        op = torch.sigmoid(params["opacity_logits"].detach())
        prune = op < min_opacity
        if max_screen_px is not None:
            prune |= (stats.max_radii > max_screen_px) | (scale_max > 0.1 * extent)
        keep = ~(prune | split)
        new_op = torch.sigmoid(new["opacity_logits"])
        keep_new = new_op >= min_opacity
        for k in PARAM_NAMES:
            new[k] = new[k][keep_new]

        _edit(optimizer, params, keep, new)
        stats.reset(int(params["means"].shape[0]))
        return {"cloned": int(clone.sum()), "split": int(split.sum()), "pruned": int((prune & ~split).sum()),
                "n": int(params["means"].shape[0])}


def reset_opacity(params: dict, optimizer, value: float = 0.01) -> None:
    """Clamp every opacity to at most ``value`` and zero its Adam moments (INRIA's reset)."""
    with torch.no_grad():
        p = params["opacity_logits"]
        p.copy_(torch.minimum(p, torch.full_like(p, inverse_sigmoid(value))))
        st = optimizer.state.get(p)
        if st:
            st["exp_avg"].zero_()
            st["exp_avg_sq"].zero_()
