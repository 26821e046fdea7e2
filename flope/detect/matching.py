"""Overlap measures and one-to-one (Hungarian) matching between two sets of instances."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of ``x1, y1, x2, y2`` boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def mask_intersections(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, M) intersection counts and the (N,), (M,) areas of bool masks (N|M, H, W)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    a = a.reshape(len(a), int(np.prod(a.shape[1:])))
    b = b.reshape(len(b), int(np.prod(b.shape[1:])))
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b))), a.sum(1).astype(np.float64), b.sum(1).astype(np.float64)
    # restrict to the columns where anything is set: the masks are small against the image
    cols = np.flatnonzero(a.any(0) & b.any(0))
    inter = a[:, cols].astype(np.float32) @ b[:, cols].astype(np.float32).T
    return inter.astype(np.float64), a.sum(1).astype(np.float64), b.sum(1).astype(np.float64)


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of bool masks."""
    inter, sa, sb = mask_intersections(a, b)
    union = sa[:, None] + sb[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def mask_dice(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) DICE = 2|A∩B| / (|A| + |B|) of bool masks."""
    inter, sa, sb = mask_intersections(a, b)
    s = sa[:, None] + sb[None, :]
    return np.where(s > 0, 2 * inter / np.maximum(s, 1e-12), 0.0)


def center_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) Euclidean distances between (N, 2) and (M, 2) points."""
    a = np.asarray(a, np.float64).reshape(-1, 2)
    b = np.asarray(b, np.float64).reshape(-1, 2)
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)


def hungarian(cost: np.ndarray, max_cost: float | None = None, valid: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Minimum-cost one-to-one assignment of rows to columns (scipy ``linear_sum_assignment``).

    Pairs with ``cost > max_cost`` or ``valid == False`` are forbidden (never returned, and
    never force a worse assignment elsewhere). Returns ``[(row, col), ...]`` sorted by row.
    """
    cost = np.asarray(cost, np.float64)
    if cost.size == 0:
        return []
    ok = np.isfinite(cost)
    if max_cost is not None:
        ok &= cost <= max_cost
    if valid is not None:
        ok &= np.asarray(valid, bool)
    if not ok.any():
        return []
    big = (np.abs(cost[ok]).max() + 1.0) * (cost.shape[0] + cost.shape[1] + 1)
    c = np.where(ok, cost, big)
    rows, cols = linear_sum_assignment(c)
    return sorted((int(r), int(k)) for r, k in zip(rows, cols) if ok[r, k])
