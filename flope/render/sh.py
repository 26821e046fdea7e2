"""Real spherical harmonics up to degree 3 with the INRIA 3DGS constants and sign conventions.

colour = Σ_k C_k(dir) · sh[k] + 0.5, clamped at 0 (not at 1), where ``dir`` is the unit
vector from the camera centre to the Gaussian's mean, in world coordinates.
"""

from __future__ import annotations

import numpy as np

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """(N, 3) unit directions -> (N, (degree+1)^2) float64 basis values (INRIA order/signs)."""
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    out = [np.full_like(x, SH_C0)]
    if degree > 0:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree > 1:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz,
                SH_C2[4] * (xx - yy)]
    if degree > 2:
        out += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy),
                SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    return np.stack(out, axis=1)


def sh_to_rgb(sh: np.ndarray, dirs: np.ndarray, degree: int) -> np.ndarray:
    """(N, K, 3) coefficients, (N, 3) unit view directions -> (N, 3) float64 colour >= 0."""
    k = (degree + 1) ** 2
    basis = sh_basis(dirs, degree)
    rgb = np.einsum("nk,nkc->nc", basis, np.asarray(sh, dtype=np.float64)[:, :k, :]) + 0.5
    return np.maximum(rgb, 0.0)
