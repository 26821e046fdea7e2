"""Scoring refined poses against the truth: the "FloPE" column of the paper's Table I.

A flower's estimate is a *success* when its translation error ≤ ``trans_thresh_m`` (paper:
8 cm) and its facing error ≤ ``angle_thresh_deg`` (paper: 60°). Errors are means over
successes (as the authors' ``generate_metrics.py``) and, beside them, over all.
"""

from __future__ import annotations

import numpy as np

from ..geometry.rotations import facing_angle_deg
from .map import FlowerMap

PAPER_TABLE_I = {"teacher": {"trans_cm": 3.02, "rot_deg": 29.78, "success": 65.43},
                 "student": {"trans_cm": 3.03, "rot_deg": 29.88, "success": 64.90},
                 "flope": {"trans_cm": 0.6, "rot_deg": 19.14, "success": 77.78}}


def score_pairs(est_pos, est_R, true_pos, true_R, trans_thresh_m=0.08, angle_thresh_deg=60.0) -> dict:
    est_pos, true_pos = np.asarray(est_pos, float).reshape(-1, 3), np.asarray(true_pos, float).reshape(-1, 3)
    if len(est_pos) == 0:
        return {"n": 0, "trans_cm": float("nan"), "rot_deg": float("nan"), "success": float("nan"),
                "trans_cm_all": float("nan"), "rot_deg_all": float("nan")}
    te = np.linalg.norm(est_pos - true_pos, axis=1)
    re = facing_angle_deg(np.asarray(est_R), np.asarray(true_R)).reshape(-1)
    ok = (te <= trans_thresh_m) & (re <= angle_thresh_deg)
    return {"n": int(len(te)), "trans_cm": float(te[ok].mean() * 100) if ok.any() else float("nan"),
            "rot_deg": float(re[ok].mean()) if ok.any() else float("nan"), "success": float(100 * ok.mean()),
            "trans_cm_all": float(te.mean() * 100), "rot_deg_all": float(re.mean()),
            "trans_cm_median": float(np.median(te) * 100), "rot_deg_median": float(np.median(re))}


def score_map(fmap: FlowerMap, truth: dict[int, tuple[np.ndarray, np.ndarray]], **kw) -> dict:
    """Each true flower is scored by the confirmed track nearest to it (within 5 cm; one
    track per flower); flowers with no such track are failures; confirmed tracks matched to
    no flower are counted as ``false_tracks``."""
    conf = fmap.confirmed()
    used, ep, eR, tp, tR, missing = set(), [], [], [], [], 0
    for fid, (c, R) in truth.items():
        best, bd = None, 0.05
        for tr in conf:
            if tr.id in used:
                continue
            d = float(np.linalg.norm(tr.position_world - c))
            if d < bd:
                best, bd = tr, d
        if best is None:
            missing += 1
            continue
        used.add(best.id)
        ep.append(best.position_world)
        eR.append(best.R_world_flower)
        tp.append(c)
        tR.append(R)
    s = score_pairs(ep, eR, tp, tR, **kw) if ep else score_pairs([], [], [], [], **kw)
    n_true = len(truth)
    s["flowers"] = n_true
    s["tracked"] = len(ep)
    s["success_of_all"] = float(100 * (s["success"] / 100 * len(ep)) / max(1, n_true)) if ep else 0.0
    s["false_tracks"] = len(conf) - len(used)
    return s
