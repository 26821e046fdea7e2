"""Per-Gaussian projection in PyTorch (autograd gives its backward).

Same image model as :mod:`flope.render.reference` (standard 3DGS): camera transform
(OpenCV axes), near/far cull, Σ = R S Sᵀ Rᵀ from wxyz quaternions (normalised here) and
log standard deviations, EWA 2D covariance J W Σ Wᵀ Jᵀ with the Jacobian evaluated at the mean
clamped as :func:`flope.render.types.jacobian_clamp_limits` (no gradient through the clamp,
as INRIA), + EPS_2D px² on the diagonal, conic = inverse; colour from SH (INRIA constants)
with dir = normalise(mean - camera centre), + 0.5, clamped at 0; opacity = sigmoid(logit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...geometry.rotations import invert_rigid
from ..sh import SH_C0, SH_C1, SH_C2, SH_C3
from ..types import EPS_2D, jacobian_clamp_limits


@dataclass
class Projected:
    """Screen-space Gaussians: ``means2d`` (N, 2) px, ``conics`` (N, 3) (a, b, c) of Σ2D⁻¹,
    ``depths`` (N,) camera z, ``colours`` (N, 3), ``opacities`` (N,), ``valid`` (N,) bool
    (inside [near, far] with a positive-definite 2D covariance)."""

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    colours: torch.Tensor
    opacities: torch.Tensor
    valid: torch.Tensor


def quat_to_rotmat(quats_wxyz: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz quaternions (normalised here) -> (N, 3, 3) rotation matrices."""
    q = quats_wxyz / quats_wxyz.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=-1).reshape(-1, 3, 3)


def sh_to_colour(sh: torch.Tensor, dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """(N, K, 3) coefficients, (N, 3) unit directions -> (N, 3) colour (+0.5, clamped >= 0)."""
    x, y, z = dirs.unbind(-1)
    basis = [torch.full_like(x, SH_C0)]
    if degree > 0:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree > 1:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        basis += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz,
                  SH_C2[4] * (xx - yy)]
    if degree > 2:
        basis += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy),
                  SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                  SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    B = torch.stack(basis, dim=-1)  # (N, k)
    k = B.shape[-1]
    return (torch.einsum("nk,nkc->nc", B, sh[:, :k, :]) + 0.5).clamp_min(0.0)


def project_gaussians(means: torch.Tensor, quats_wxyz: torch.Tensor, log_scales: torch.Tensor,
                      opacity_logits: torch.Tensor, sh: torch.Tensor, camera, world_from_camera: np.ndarray,
                      sh_degree: int, near: float = 0.01, far: float = 100.0) -> Projected:
    """Project N Gaussians for one view (see the module docstring). Differentiable in all five
    parameter tensors; the dtype and device are those of ``means``."""
    dt, dev = means.dtype, means.device
    wfc = np.asarray(world_from_camera, dtype=np.float64)
    cfw = invert_rigid(wfc)
    Rcw = torch.as_tensor(cfw[:3, :3], dtype=dt, device=dev)
    tcw = torch.as_tensor(cfw[:3, 3], dtype=dt, device=dev)
    p = means @ Rcw.T + tcw
    z = p[:, 2]
    valid = (z >= near) & (z <= far)
    zs = torch.where(valid, z, torch.ones_like(z))
    xn, xp, yn, yp = jacobian_clamp_limits(camera)
    fx, fy = float(camera.fx), float(camera.fy)
    tx = (p[:, 0] / zs).clamp(-xn, xp) * zs
    ty = (p[:, 1] / zs).clamp(-yn, yp) * zs
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / (zs * zs), zero, fy / zs, -fy * ty / (zs * zs)],
                    dim=-1).reshape(-1, 2, 3)
    Tm = J @ Rcw  # (N, 2, 3)
    Rq = quat_to_rotmat(quats_wxyz)
    Ms = Rq * torch.exp(log_scales)[:, None, :]
    cov3 = Ms @ Ms.transpose(1, 2)
    cov2 = Tm @ cov3 @ Tm.transpose(1, 2)
    c00 = cov2[:, 0, 0] + EPS_2D
    c01 = cov2[:, 0, 1]
    c11 = cov2[:, 1, 1] + EPS_2D
    det = c00 * c11 - c01 * c01
    valid = valid & (det > 0)
    dets = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c11 / dets, -c01 / dets, c00 / dets], dim=-1)
    means2d = torch.stack([fx * p[:, 0] / zs + float(camera.cx), fy * p[:, 1] / zs + float(camera.cy)], dim=-1)
    campos = torch.as_tensor(wfc[:3, 3], dtype=dt, device=dev)
    d = means - campos
    dirs = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    colours = sh_to_colour(sh, dirs, int(sh_degree))
    return Projected(means2d, conics, z, colours, torch.sigmoid(opacity_logits), valid)
