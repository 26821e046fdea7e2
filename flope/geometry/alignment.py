"""Similarity alignment of point sets and camera trajectories (Umeyama), and the pose errors
left after it. Poses are ``world_from_camera`` 4×4 (docs/conventions.md)."""

from __future__ import annotations

import numpy as np

from .rotations import project_to_so3


def umeyama_similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """4×4 similarity ``T`` (``p -> s R p + t``) minimising ``sum |dst_i - T src_i|²`` for (N, 3)
    point pairs, N >= 3 not all on a line (Umeyama 1991). ``with_scale=False``: ``s = 1``."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"expected two (N, 3) arrays of the same shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"a similarity needs at least 3 point pairs, got {len(src)}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float(np.mean(np.sum(xs * xs, axis=1)))
    if var_s <= 1e-24:
        raise ValueError("the source points all coincide")
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = project_to_so3(U @ S @ Vt)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def transform_poses(world_from_source: np.ndarray, source_from_camera: np.ndarray) -> np.ndarray:
    """(N, 4, 4) camera poses moved by a similarity ``world_from_source``: centres ``s R c + t``,
    rotations ``R R_source_camera`` (the cameras stay rigid: the scale moves only their centres)."""
    T = np.asarray(world_from_source, np.float64)
    P = np.asarray(source_from_camera, np.float64).reshape(-1, 4, 4)
    M = T[:3, :3]
    s = float(np.cbrt(np.linalg.det(M)))
    R = M / s
    out = np.repeat(np.eye(4)[None], len(P), axis=0)
    out[:, :3, :3] = R @ P[:, :3, :3]
    out[:, :3, 3] = P[:, :3, 3] @ M.T + T[:3, 3]
    return out


def pose_errors_after_alignment(est_world_from_camera: np.ndarray, true_world_from_camera: np.ndarray,
                                with_scale: bool = True) -> dict:
    """Errors of estimated camera poses against the truth after the similarity (or, with
    ``with_scale=False``, the rigid transform) that best maps the estimated camera centres
    onto the true ones. Returns per-camera ``rotation_deg`` and ``translation_m`` (centre
    distance, metres) arrays, the ``scale`` of that alignment (1 = the estimate was metric),
    the ``up_deg`` angle between the estimate's z axis and the truth's (how far the estimated
    gravity is off) and the 4×4 ``true_from_est``."""
    est = np.asarray(est_world_from_camera, np.float64)
    tru = np.asarray(true_world_from_camera, np.float64)
    if est.shape != tru.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"expected two (N, 4, 4) pose arrays of the same shape, got {est.shape} and {tru.shape}")
    T = umeyama_similarity(est[:, :3, 3], tru[:, :3, 3], with_scale=with_scale)
    moved = transform_poses(T, est)
    R_err = np.einsum("nji,njk->nik", tru[:, :3, :3], moved[:, :3, :3])
    cos = np.clip((np.trace(R_err, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    z = (T[:3, :3] / s) @ np.array([0.0, 0.0, 1.0])
    return {"rotation_deg": np.degrees(np.arccos(cos)),
            "translation_m": np.linalg.norm(moved[:, :3, 3] - tru[:, :3, 3], axis=1),
            "scale": s, "up_deg": float(np.degrees(np.arccos(np.clip(z[2], -1.0, 1.0)))), "true_from_est": T}
