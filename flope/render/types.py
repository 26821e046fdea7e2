"""The renderer's output type and the image-model constants shared by all backends."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: a Gaussian is skipped at a pixel when its alpha is below this (INRIA / gsplat)
ALPHA_MIN = 1.0 / 255.0
#: alpha is clamped to this (INRIA)
ALPHA_MAX = 0.99
#: a pixel stops when the transmittance would drop below this (INRIA: the Gaussian that would
#: push T below it is not blended)
T_MIN = 1e-4
#: low-pass dilation added to the diagonal of every 2D covariance, px^2 (INRIA / gsplat eps2d)
EPS_2D = 0.3
#: Jacobian clamp: |x/z| <= 1.3 * tan(half fov), as INRIA
FOV_CLAMP = 1.3


def jacobian_clamp_limits(camera) -> tuple[float, float, float, float]:
    """Limits of x/z and y/z used in the EWA Jacobian: ``(x_neg, x_pos, y_neg, y_pos)``.

    gsplat's principal-point-aware form: the image's own extent on each side plus 0.3 ×
    tan(half fov). For a centred principal point it equals INRIA's ``1.3 · tan(half fov)``;
    for an off-centre crop camera it renders exactly the pixels of the full image."""
    tx, ty = 0.5 * camera.width / camera.fx, 0.5 * camera.height / camera.fy
    m = FOV_CLAMP - 1.0
    return ((camera.cx + 0.5) / camera.fx + m * tx, (camera.width - 0.5 - camera.cx) / camera.fx + m * tx,
            (camera.cy + 0.5) / camera.fy + m * ty, (camera.height - 0.5 - camera.cy) / camera.fy + m * ty)


@dataclass
class RenderOutput:
    """One rendered view (OpenCV pixel grid, row v = 0 at the top).

    - ``rgb`` (H, W, 3) float32 in [0, 1], composited over the background
    - ``depth`` (H, W) float32 metres, **median z-depth**: camera-frame z of the Gaussian at
      which the accumulated opacity first reaches >= 0.5; 0 where it never does
    - ``alpha`` (H, W) float32, accumulated opacity 1 - T
    - ``flower_id`` (H, W) int32, flower id of that same Gaussian; -1 where none / no ids
    - ``n_blends``: number of Gaussian-pixel alpha evaluations (see the backend's docs)
    - ``timings``: seconds per stage
    - ``px_count_alone``: with ``count_alone=True``, ``{flower id: number of pixels whose
      flower_id would be that flower if its Gaussians were rendered alone}`` (BOP
      ``px_count_all``) for every flower with a Gaussian in the view; else None
    """

    rgb: np.ndarray
    depth: np.ndarray
    alpha: np.ndarray
    flower_id: np.ndarray
    n_blends: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    px_count_alone: dict[int, int] | None = None
