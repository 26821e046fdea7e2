"""Contact sheets: a grid of views with every labelled flower's axes drawn.

Axes colours: x red, y green, **z blue = facing direction** (the convention of the paper's
figures). Axis length is 1.5 × the flower's radius.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..io_utils import atomic_path

AXIS_RGB = ((230, 40, 40), (40, 200, 40), (40, 90, 255))


def draw_flower_axes(rgb_u8: np.ndarray, K: np.ndarray, R_camera_flower: np.ndarray, t_camera_flower_m: np.ndarray,
                     length_m: float, thickness: int = 2, label: str | None = None) -> np.ndarray:
    """Draw a flower frame's axes into a copy of an RGB image (pixels of a ``K`` camera)."""
    img = rgb_u8.copy()
    pts = np.vstack([np.zeros(3), np.eye(3) * length_m]) @ R_camera_flower.T + t_camera_flower_m
    if np.any(pts[:, 2] <= 1e-3):
        return img
    uv = pts[:, :2] / pts[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    o = tuple(int(round(v)) for v in uv[0])
    # draw the axis pointing most away from the camera first, so the nearest stays on top
    order = np.argsort(-pts[1:, 2])
    for k in order:
        cv2.line(img, o, tuple(int(round(v)) for v in uv[k + 1]), AXIS_RGB[k], thickness, cv2.LINE_AA)
    cv2.circle(img, o, max(2, thickness), (255, 255, 0), -1, cv2.LINE_AA)
    if label:
        cv2.putText(img, label, (o[0] + 4, o[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thickness / 2 + 0.2,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return img


def make_contact_sheet(dataset, out_png: str | Path, n: int = 12, cols: int = 4, thumb_width: int = 480,
                       min_visib_fract: float = 0.2, radii: dict[int, float] | None = None) -> Path:
    """Write a PNG grid of ``n`` evenly spaced views of a :class:`~flope.dataset.BopDataset`
    with each flower's axes drawn (flowers at least ``min_visib_fract`` visible)."""
    idx = np.unique(np.linspace(0, len(dataset) - 1, min(n, len(dataset))).round().astype(int))
    thumbs = []
    for i in idx:
        v = dataset[int(i)]
        scale = thumb_width / v.width
        img = v.rgb
        for g in v.gts:
            if g.visib_fract < min_visib_fract:
                continue
            r = (radii or {}).get(g.flower_id, 0.015)
            img = draw_flower_axes(img, v.K, g.R_camera_flower, g.t_camera_flower_m, 1.5 * r,
                                   thickness=max(2, int(round(2 / scale))), label=str(g.flower_id))
        th = cv2.resize(img, (thumb_width, int(round(v.height * scale))), interpolation=cv2.INTER_AREA)
        cv2.putText(th, f"view {v.im_id}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        thumbs.append(th)
    h, w = thumbs[0].shape[:2]
    rows = (len(thumbs) + cols - 1) // cols
    sheet = np.full((rows * h + (rows + 1) * 4, cols * w + (cols + 1) * 4, 3), 30, np.uint8)
    for k, th in enumerate(thumbs):
        r, c = divmod(k, cols)
        y, x = 4 + r * (h + 4), 4 + c * (w + 4)
        sheet[y:y + th.shape[0], x:x + th.shape[1]] = th
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return out_png
