"""Motion planning that keeps the arm off the flowers the robot knows about.

The arm moves along straight joint-space lines. A line that sweeps a link, the camera or the
tip through a *mapped* flower (a track of the :class:`~flope.refine.map.FlowerMap`, never the
ground truth) would push that flower and spoil its estimate (the paper: "other parts of the
arm inadvertently displaced the flower"). :func:`plan_motion` therefore tries, in order of
duration, the direct line and paths through *via* configurations — the tip pulled back along
its axis at the start, at the goal, at both (lift, move, descend), the arm's home — and takes
the quickest path that touches no mapped flower — or, when none is clear, the one touching
fewest.

Conventions (docs/conventions.md): metres, radians, world z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..robots.arm import Arm


@dataclass(frozen=True)
class MotionConfig:
    """``clearance_m``: extra distance kept between a link's surface and a mapped flower's
    rim (the map's positions are estimates); ``samples``: configurations checked along each
    joint-space segment; ``retreat_m``: how far the first via point pulls the tip back."""

    enabled: bool = True
    clearance_m: float = 0.01
    flower_radius_m: float = 0.0149
    samples: int = 10
    retreat_m: float = 0.12


def arm_polyline(arm: Arm, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3), radius of each of the M − 1 segments): base → flange → tip, then the
    tip → camera bracket, as the world's contact model sees the arm."""
    pts = arm.link_points(q)
    cam = arm.camera_point(q)
    pts = np.vstack([pts, cam[None]])
    n_seg = len(pts) - 1
    radii = np.array([arm.link_radius_m * 0.5] * (n_seg - 2) + [arm.tool_radius_m, 0.012])
    return pts, radii


def segment_point_distances(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distances (S, K) from points ``p`` (K, 3) to segments ``a[i]→b[i]`` (S, 3) each."""
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    s = np.clip(np.einsum("ikj,ij->ik", p[None] - a[:, None], ab) / L2[:, None], 0.0, 1.0)
    c = a[:, None] + s[..., None] * ab[:, None]
    return np.linalg.norm(p[None] - c, axis=-1)


def path_hits(arm: Arm, path: list[np.ndarray], flowers_world: np.ndarray, cfg: MotionConfig,
              tip_free: np.ndarray | None = None) -> set[int]:
    """Indices of ``flowers_world`` (K, 3) that the joint-space polyline ``path`` (the first
    entry is the start) would touch. ``tip_free``: (K,) flowers the tip rod and the camera may
    touch (the flower being approached): only the other links are checked against them."""
    K = len(flowers_world)
    hit: set[int] = set()
    if K == 0 or len(path) < 2:
        return hit
    P = np.asarray(flowers_world, float)
    free = np.zeros(K, bool) if tip_free is None else np.asarray(tip_free, bool)
    for q0, q1 in zip(path[:-1], path[1:]):
        for s in np.linspace(0.0, 1.0, cfg.samples + 1)[1:]:
            pts, radii = arm_polyline(arm, q0 + s * (q1 - q0))
            touch = polyline_touches(pts, radii, P, cfg.flower_radius_m + cfg.clearance_m, free)
            hit.update(np.nonzero(touch)[0].tolist())
    return hit


def polyline_touches(pts: np.ndarray, radii: np.ndarray, flowers_world: np.ndarray, reach_m: float,
                     tip_free: np.ndarray | None = None) -> np.ndarray:
    """(K,) bool: which of ``flowers_world`` (K, 3) the arm polyline (``pts``, ``radii`` from
    :func:`arm_polyline`) comes within ``reach_m`` of, from a segment's surface (its radius
    added). ``tip_free`` (K,): flowers only the links other than the tip rod and the camera
    bracket (the last two segments) are checked against."""
    D = segment_point_distances(pts[:-1], pts[1:], np.asarray(flowers_world, float))    # (S, K)
    touch = D < np.asarray(radii, float)[:, None] + reach_m
    if tip_free is not None:
        touch[-2:, np.asarray(tip_free, bool)] = False
    return touch.any(axis=0)


def path_duration(arm: Arm, path: list[np.ndarray]) -> float:
    return float(sum(arm.timing.move_s(a, b) for a, b in zip(path[:-1], path[1:])))


def pulled_back(arm: Arm, q: np.ndarray, cfg: MotionConfig) -> np.ndarray | None:
    """The configuration with the tip ``retreat_m`` back along its own axis (None: out of reach)."""
    T = arm.fk_tip(q)
    return arm.solve_tip(T[:3, 3] - cfg.retreat_m * T[:3, 2], T[:3, 2], q0=q, max_candidates=1, keep_twist=True)


def via_configurations(arm: Arm, q_from: np.ndarray, cfg: MotionConfig) -> dict:
    """The via points that depend on the start only (computed once for many goals)."""
    return {"back_from": pulled_back(arm, np.asarray(q_from, float), cfg), "home": np.asarray(arm.q_home, float)}


def plan_motion(arm: Arm, q_from: np.ndarray, q_to: np.ndarray, flowers_world: np.ndarray,
                cfg: MotionConfig = MotionConfig(), tip_free: np.ndarray | None = None,
                vias: dict | None = None) -> tuple[list[np.ndarray], int]:
    """(waypoints after ``q_from`` ending at ``q_to``, number of mapped flowers it touches).

    The quickest path that touches none; else the one touching fewest (then the quickest)."""
    q_from, q_to = np.asarray(q_from, float), np.asarray(q_to, float)
    if not cfg.enabled or len(flowers_world) == 0:
        return [q_to], 0
    v = via_configurations(arm, q_from, cfg) if vias is None else vias
    cands = [[q_from, q_to]]
    b0, home = v["back_from"], v["home"]
    if b0 is not None:
        cands.append([q_from, b0, q_to])
    if not np.allclose(home, q_from) and not np.allclose(home, q_to):
        cands.append([q_from, home, q_to])
    best: list = [None, None]   # path, (hits, duration)

    def scan(paths) -> bool:
        for dur, p in sorted(((path_duration(arm, p), p) for p in paths), key=lambda x: x[0]):
            key = (len(path_hits(arm, p, flowers_world, cfg, tip_free)), dur)
            if best[1] is None or key < best[1]:
                best[0], best[1] = p, key
            if key[0] == 0:
                return True
        return False

    # the goal's own pulled-back pose (one more IK) only when the quick candidates are blocked
    if not scan(cands):
        b1 = pulled_back(arm, q_to, cfg)
        if b1 is not None:
            scan([[q_from, b1, q_to]] + ([[q_from, b0, b1, q_to]] if b0 is not None else []))
    return best[0][1:], int(best[1][0])
