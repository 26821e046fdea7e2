"""Search strategies: where an arm looks next while it has nothing to pollinate.

- :class:`RandomSearch` — the paper's: a random reachable view of the plant.
- :class:`NextBestViewSearch` — scores reachable candidate views by what they would teach
  the map: unready tracks they see from *new* directions (the estimator's error is partly a
  function of the viewing direction, so repeated views from one side do not average it
  away), plus plant volume never yet observed (a coarse voxel grid carved from the measured
  depth images), minus the move time. Both only use what the robot knows (map, its own
  depth images, the plant's bounding box), never the ground truth.

Conventions: metres, world z up, ``world_from_camera`` OpenCV.
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import PinholeCamera
from ..refine.map import FlowerMap


class CoverageGrid:
    """Voxels over the plant's bounding box, marked *observed* when a valid depth pixel shows
    the camera saw to (or past) them."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, voxel_m: float = 0.04):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        n = np.maximum(1, np.ceil((self.hi - self.lo) / voxel_m).astype(int))
        g = np.stack(np.meshgrid(*[(np.arange(k) + 0.5) * voxel_m for k in n], indexing="ij"), -1).reshape(-1, 3)
        self.centres = self.lo + g
        self.seen = np.zeros(len(self.centres), bool)

    def _in_view(self, camera: PinholeCamera, world_from_camera: np.ndarray, zmax: float = 0.45):
        uv, z = camera.project_world(self.centres, world_from_camera)
        ok = (z > 0.07) & (z < zmax) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        return ok, uv, z

    def observe(self, camera: PinholeCamera, world_from_camera: np.ndarray, depth: np.ndarray) -> int:
        ok, uv, z = self._in_view(camera, world_from_camera)
        idx = np.nonzero(ok & ~self.seen)[0]
        if len(idx) == 0:
            return 0
        u = np.clip(np.round(uv[idx, 0]).astype(int), 0, camera.width - 1)
        v = np.clip(np.round(uv[idx, 1]).astype(int), 0, camera.height - 1)
        d = depth[v, u]
        hit = (d > 0) & (d >= z[idx] - 0.03)
        self.seen[idx[hit]] = True
        return int(hit.sum())

    def unseen_in_view(self, camera: PinholeCamera, world_from_camera: np.ndarray) -> int:
        ok, _, _ = self._in_view(camera, world_from_camera)
        return int(np.sum(ok & ~self.seen))

    @property
    def fraction_seen(self) -> float:
        return float(self.seen.mean())


def _plant_targets(lo, hi, rng, n):
    return lo + rng.random((n, 3)) * (hi - lo)


#: search views keep the camera outside this radius around the plant's axis (m): moving
#: the arm through the foliage would push flowers away
OUTSIDE_RADIUS_M = 0.36


def _random_eye(target, lo, hi, rng, dist_range=(0.15, 0.40)):
    centre_xy = 0.5 * (lo[:2] + hi[:2])
    out = np.r_[target[:2] - centre_xy, 0.0]
    out = out / (np.linalg.norm(out) + 1e-9)
    for _ in range(20):
        d = out + 0.9 * rng.normal(size=3)
        d /= np.linalg.norm(d)
        eye = target + rng.uniform(*dist_range) * d
        if np.linalg.norm(eye[:2] - centre_xy) >= OUTSIDE_RADIUS_M:
            return eye
    r = OUTSIDE_RADIUS_M + 0.02
    return np.r_[centre_xy + r * out[:2], target[2] + 0.05]


class RandomSearch:
    """The paper's search: random reachable views of the plant."""

    name = "random"

    def __init__(self, lo: np.ndarray, hi: np.ndarray, tries: int = 12):
        self.lo, self.hi, self.tries = np.asarray(lo, float), np.asarray(hi, float), tries

    def propose(self, arm, fmap: FlowerMap, coverage: CoverageGrid, camera: PinholeCamera, rng, path_cost=None):
        """A random reachable view; with ``path_cost`` (q -> mapped flowers the way there
        touches), the first whose way is clear, else the least obstructed of the tries."""
        best, best_cost = None, np.inf
        for target in _plant_targets(self.lo, self.hi, rng, self.tries):
            eye = _random_eye(target, self.lo, self.hi, rng)
            q = arm.solve_camera_look(eye, target)
            if q is None:
                continue
            cost = 0 if path_cost is None else path_cost(q)
            if cost == 0:
                return q, arm.fk_camera(q)
            if cost < best_cost:
                best, best_cost = (q, arm.fk_camera(q)), cost
        return best


class NextBestViewSearch:
    """Greedy next-best view over ``n_candidates`` reachable candidates (module docstring)."""

    name = "nbv"

    def __init__(self, lo: np.ndarray, hi: np.ndarray, n_candidates: int = 16, w_explore: float = 0.04,
                 w_time: float = 0.25, w_obstructed: float = 1.0):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.n = n_candidates
        self.w_explore, self.w_time, self.w_obstructed = w_explore, w_time, w_obstructed

    def _candidates(self, fmap: FlowerMap, rng):
        cands = []
        cfg = fmap.config
        unready = [t for t in fmap.active() if not t.pollinated and not t.ready(cfg)]
        for tr in sorted(unready, key=lambda t: -t.sigma_r_rad)[: self.n // 2]:
            n = tr.facing_world
            # a direction in the front cone, away from the directions already used
            best, best_nov = None, -1.0
            for _ in range(6):
                d = n + 0.8 * rng.normal(size=3)
                d /= np.linalg.norm(d)
                if np.dot(d, n) < 0.2:
                    continue
                nov = 1.0 - max([float(np.dot(d, v)) for v in tr.view_dirs] or [0.0])
                if nov > best_nov:
                    best, best_nov = d, nov
            if best is not None:
                target = tr.position_world + rng.normal(0, 0.02, 3)
                eye = tr.position_world + rng.uniform(0.15, 0.3) * best
                centre_xy = 0.5 * (self.lo[:2] + self.hi[:2])
                if np.linalg.norm(eye[:2] - centre_xy) >= OUTSIDE_RADIUS_M:
                    cands.append((eye, target))
        while len(cands) < self.n:
            target = _plant_targets(self.lo, self.hi, rng, 1)[0]
            cands.append((_random_eye(target, self.lo, self.hi, rng), target))
        return cands

    def score(self, world_from_camera, arm, q, fmap: FlowerMap, coverage: CoverageGrid, camera: PinholeCamera) -> float:
        cfg = fmap.config
        gain = 0.0
        eye = world_from_camera[:3, 3]
        for tr in fmap.active():
            if tr.pollinated:
                continue
            uv, z = camera.project_world(tr.position_world, world_from_camera)
            if not (0.08 < z < 0.45 and 0 <= uv[0] < camera.width and 0 <= uv[1] < camera.height):
                continue
            d = eye - tr.position_world
            d /= np.linalg.norm(d)
            if np.dot(d, tr.facing_world) < 0.1:
                continue
            nov = 1.0 - max([float(np.dot(d, v)) for v in tr.view_dirs] or [0.0])
            unc = min(1.0, (tr.sigma_r_rad / cfg.ready_sigma_r_rad) ** 2 + (tr.sigma_p_m / cfg.ready_sigma_p_m) ** 2)
            gain += (0.2 + nov) * unc + (0.3 if tr.status != "confirmed" else 0.0)
        gain += self.w_explore * coverage.unseen_in_view(camera, world_from_camera)
        return gain - self.w_time * arm.timing.move_s(arm.q, q)

    def propose(self, arm, fmap: FlowerMap, coverage: CoverageGrid, camera: PinholeCamera, rng, path_cost=None):
        """The best-scoring candidate; with ``path_cost`` (q -> mapped flowers the way there
        touches), each touched flower costs ``w_obstructed``."""
        scored = []
        for eye, target in self._candidates(fmap, rng):
            q = arm.solve_camera_look(eye, target)
            if q is None:
                continue
            T = arm.fk_camera(q)
            scored.append((self.score(T, arm, q, fmap, coverage, camera), q, T))
        scored.sort(key=lambda x: -x[0])
        best, best_s = None, -np.inf
        for s, q, T in scored:
            if s <= best_s:
                break  # the penalty only lowers a score: no later candidate can win
            if path_cost is not None:
                s -= self.w_obstructed * path_cost(q)
            if s > best_s:
                best, best_s = (q, T), s
        return best


def make_search(name: str, lo, hi):
    if name == "random":
        return RandomSearch(lo, hi)
    if name == "nbv":
        return NextBestViewSearch(lo, hi)
    raise ValueError(f"unknown search strategy {name!r}; choose 'random' or 'nbv'")
