"""Per-scene preprocessing shared by every backend: activations and 3D covariances.

Conventions (docs/conventions.md): world metres, wxyz quaternions, pre-activation
GaussianCloud fields (sigmoid opacity, exp scales = standard deviations in metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.rotations import unitquat_wxyz_to_rotmat
from ..scene.gaussians import GaussianCloud, sh_degree_from_k


@dataclass
class PreparedGaussians:
    """Activated, render-ready Gaussians (computed once per scene by :func:`prepare_gaussians`).

    Fields (N Gaussians, K = (sh_degree+1)^2 SH coefficients per channel):

    - ``means`` (N, 3) float32, world metres
    - ``cov3d`` (N, 6) float32, world covariance Σ = R S S^T R^T packed as
      (xx, xy, xz, yy, yz, zz)
    - ``opacity`` (N,) float32, sigmoid(opacity_logit)
    - ``sh`` (N, K, 3) float32, SH coefficients (INRIA layout, sh[:, 0] = f_dc)
    - ``flower_id`` (N,) int32, -1 = not a flower (all -1 when the cloud has no ids)
    - ``has_ids``: whether the source cloud carried flower ids
    - ``cloud``: the source :class:`GaussianCloud` (used by the reference renderer and gsplat)
    """

    means: np.ndarray
    cov3d: np.ndarray
    opacity: np.ndarray
    sh: np.ndarray
    flower_id: np.ndarray
    has_ids: bool
    cloud: GaussianCloud

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return sh_degree_from_k(self.sh.shape[1])


def covariance_3d(log_scales: np.ndarray, quats_wxyz: np.ndarray) -> np.ndarray:
    """(N,3) log std-devs + (N,4) wxyz quats -> (N,3,3) float64 world covariances R S S^T R^T."""
    R = unitquat_wxyz_to_rotmat(np.asarray(quats_wxyz, dtype=np.float64))
    s = np.exp(np.asarray(log_scales, dtype=np.float64))
    M = R * s[:, None, :]  # R @ diag(s)
    return M @ np.swapaxes(M, -1, -2)


def prepare_gaussians(cloud: GaussianCloud | PreparedGaussians) -> PreparedGaussians:
    """Activate a :class:`GaussianCloud` once (opacity sigmoid, 3D covariances, id array).

    Returns the input unchanged when it is already a :class:`PreparedGaussians`.
    """
    if isinstance(cloud, PreparedGaussians):
        return cloud
    if not isinstance(cloud, GaussianCloud):
        raise TypeError(f"expected GaussianCloud or PreparedGaussians, got {type(cloud).__name__}")
    n = len(cloud)
    cov = covariance_3d(cloud.log_scales, cloud.quats_wxyz) if n else np.zeros((0, 3, 3))
    packed = np.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]], axis=1)
    opacity = (1.0 / (1.0 + np.exp(-cloud.opacity_logit.astype(np.float64)))).astype(np.float32)
    has_ids = cloud.flower_id is not None
    fid = cloud.flower_id if has_ids else np.full(n, -1, np.int32)
    return PreparedGaussians(
        means=np.ascontiguousarray(cloud.means, dtype=np.float32),
        cov3d=np.ascontiguousarray(packed, dtype=np.float32),
        opacity=np.ascontiguousarray(opacity),
        sh=np.ascontiguousarray(cloud.sh, dtype=np.float32),
        flower_id=np.ascontiguousarray(fid, dtype=np.int32),
        has_ids=has_ids,
        cloud=cloud,
    )
