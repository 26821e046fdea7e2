"""The global flower map: tracks, one-to-one association, lifecycle, crash-safe storage.

Conventions (docs/conventions.md): metres, world frame, OpenCV cameras, facing = third column
of ``R_world_flower``.

Each frame's measurements are associated with at most one track each and each track takes at
most one measurement (Hungarian assignment, ``scipy.optimize.linear_sum_assignment``) on a
gated Mahalanobis distance ``(z − x)ᵀ (P + R)⁻¹ (z − x)`` (χ²₃ 99.9 % gate, plus a hard
``max_assoc_dist_m``). Measurements without a depth fix are associated in the image (pixel
distance of the track's projection) and update the rotation only.

Track lifecycle: *tentative* on birth → *confirmed* after ``confirm_hits`` hits → *dropped*
when a tentative track misses ``drop_tentative_misses`` frames in which it should have been
seen (in view, in depth range, not occluded by a nearer surface in the depth image), or a
confirmed one ``drop_confirmed_misses`` in a row. Pollinated tracks are never dropped.
Confidence ∈ (0, 1] falls with the covariance: ``exp(−½((σ_p/σ_p0)² + (σ_r/σ_r0)²))``.

Storage: ``save(path)`` writes JSON atomically (``flope.io_utils``); with ``autosave_path``
every update is on disk before :meth:`FlowerMap.update` returns, so a crash (kill -9) at any
point loses nothing that was reported as done; :meth:`FlowerMap.load` resumes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry.camera import PinholeCamera
from ..io_utils import write_json_atomic
from .filters import (CHI2_3_999, DEFAULT_ROTATION_FILTER, FLIP_Z, PositionKF, make_rotation_filter,
                      rotation_filter_from_json)
from .measurement import MeasurementLike, truth_id

MAP_FORMAT = "flope.flower_map/1"
TENTATIVE, CONFIRMED, DROPPED = "tentative", "confirmed", "dropped"


@dataclass
class MapConfig:
    rotation_filter: str = DEFAULT_ROTATION_FILTER
    # fold reversed facings onto the track's side and let the views vote on the side
    # (flope.refine.filters); False: a reversed facing is an outlier like any other
    rotation_sign_vote: bool = True
    gate_chi2: float = CHI2_3_999
    max_assoc_dist_m: float = 0.04
    pixel_gate_px: float = 12.0          # for measurements without depth (at the frame's resolution)
    confirm_hits: int = 3
    drop_tentative_misses: int = 3
    drop_confirmed_misses: int = 12
    min_score: float = 0.25
    sigma_p_ref_m: float = 0.003
    sigma_r_ref_rad: float = float(np.radians(6.0))
    ready_sigma_p_m: float = 0.004
    ready_sigma_r_rad: float = float(np.radians(7.0))
    ready_min_hits: int = 6
    merge_dist_m: float = 0.012
    # a track this close to a pollinated one is the same flower seen again (flower centres are a
    # flower diameter, >= 2 cm, apart): merged into it whatever the covariances say, so the
    # Commander does not go back to a flower it has done
    pollinated_merge_dist_m: float = 0.015
    # a pollinated track that views keep missing (it is in view, nothing there: the arm pushed
    # the flower) takes a new track this close as the same flower, moved: the track follows it
    # (clusters on the default plant keep flowers >= 3 cm apart)
    displaced_merge_dist_m: float = 0.025
    displaced_after_misses: int = 2
    visible_depth_range_m: tuple[float, float] = (0.08, 0.45)
    # position model: the flower's rest centre drifts as a slow random walk of this rate (a push
    # by the arm is a jump: the filter's reset after repeated outliers, or a new track); its sway
    # about the rest centre (bounded, seconds-periodic) is not a drift but adds this 1-sigma
    # per axis to every measurement's covariance. (The earlier model, a 1 mm/√s random walk and
    # no sway term, let a track seen every ~10 s never get below ~4 mm: UR5 runs gave up half
    # the flowers as never ready.)
    position_q_m2_per_s: float = 0.0002 ** 2
    sway_sigma_m: float = 0.001
    # each track also keeps a "clean" position fused only from the views that showed at least
    # this share of the flower (mask area over the area a flower of ``flower_radius_m`` would
    # cover at that distance and view angle): a flower a leaf hides from most views has its
    # main estimate pulled toward its visible part; 0 disables
    clean_min_visible_fraction: float = 0.6
    flower_radius_m: float = 0.0149
    # correct each depth-valid point by its estimator's range bias (the measurement's
    # ``range_bias``, :class:`~flope.refine.measurement.RangeBiasModel`) on the view side the
    # track's voted facing gives (a new track: the measurement's own facing). From behind the
    # depth reads the petals' backs, ~8 mm short of the pistil top (training plant validation
    # render, benchmarks/bench_depth_view_angle.py); uncorrected, the back views an arm takes
    # of its neighbours' flowers pulled their tracks mm off at a 1 mm sigma. False: as measured
    range_bias_correction: bool = True
    # a track's facing from its depth-derived views alone (the petal plane's normal:
    # ``facing_from_depth``) once it has this many of them, else from all its views: PoseNet's
    # facing alone is far less certain than its stated sigma from the side or behind, and on a
    # sweep its many side views outvoted and then gated out the plane's; 0: one filter for all
    depth_facing_min_updates: int = 3

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(eq=False)
class FlowerTrack:
    id: int
    pos: PositionKF
    rot: object  # SphereFacingFilter | R9RotationFilter
    status: str = TENTATIVE
    hits: int = 1
    misses: int = 0
    consecutive_misses: int = 0
    born_t: float = 0.0
    last_t: float = 0.0
    pollinated: bool = False
    attempts: int = 0
    view_dirs: list = field(default_factory=list)   # unit flower->camera directions (world), last 32
    truth_votes: dict = field(default_factory=dict)  # simulation-only scoring: sim_truth_id -> count
    clean: PositionKF | None = None                 # position from well-visible views only (MapConfig)
    clean_t: float = 0.0                            # time of its last update
    # (flower->camera unit direction (world), share of the flower the view's mask showed) of
    # its depth-valid views, last 64: from which sides leaves hide it (visibility_toward)
    seen_from: list = field(default_factory=list)
    # the facing filter of its depth-derived views only (MapConfig.depth_facing_min_updates)
    rot_depth: object | None = None
    depth_min_updates: int = 0

    @property
    def position_world(self) -> np.ndarray:
        return self.pos.x.copy()

    @property
    def facing_filter(self):
        """The filter the track's facing is read from: its depth-derived one once that has
        ``depth_min_updates`` updates, else the one of all its views."""
        r = self.rot_depth
        if r is not None and self.depth_min_updates > 0 and r.n_updates >= self.depth_min_updates:
            return r
        return self.rot

    def _reversed_depth_side(self, f) -> bool:
        """Whether the depth-only filter ``f`` faces the wrong way: the side is the one all the
        votes give, those of the all-views filter (PoseNet's sign from behind is right far more
        often than a petal plane's cup) counted on the axis they share with ``f``."""
        a = self.rot
        same = float(f.facing @ a.facing) >= 0.0
        return float(f.sign_votes) + (1.0 if same else -1.0) * float(a.sign_votes) < 0.0

    @property
    def facing_world(self) -> np.ndarray:
        f = self.facing_filter
        n = f.facing
        return -n if (f is not self.rot and self._reversed_depth_side(f)) else n

    @property
    def R_world_flower(self) -> np.ndarray:
        """The facing filter's rotation, on the side all views voted for (``_reversed_depth_side``)."""
        f = self.facing_filter
        R = f.R_world_flower
        return R @ FLIP_Z if (f is not self.rot and self._reversed_depth_side(f)) else R

    @property
    def sigma_p_m(self) -> float:
        return self.pos.sigma_m

    @property
    def sigma_r_rad(self) -> float:
        """The facing's 1-sigma of the all-views filter: the readiness and confidence measures
        stay those of every view (the depth-only filter's is smaller than a sweep's many
        PoseNet views justify for the position the same views give)."""
        return self.rot.sigma_rad

    def visibility_toward(self, view_dir: np.ndarray, cone_deg: float = 20.0) -> float:
        """Mean share of the flower that this track's views from within ``cone_deg`` of
        ``view_dir`` (unit, flower -> camera, world) showed; NaN when none came from there."""
        if not self.seen_from:
            return float("nan")
        a = np.asarray(self.seen_from, float)
        near = a[:, :3] @ np.asarray(view_dir, float) >= np.cos(np.radians(cone_deg))
        return float(a[near, 3].mean()) if near.any() else float("nan")

    @property
    def side_votes(self) -> float | None:
        """How many more of this track's views showed its flower's facing on the track's side
        than reversed (``MapConfig.rotation_sign_vote``); None when its filter does not vote."""
        r = self.facing_filter
        return float(r.sign_votes) if getattr(r.gate, "sign_vote", False) else None

    def confidence(self, cfg: MapConfig) -> float:
        a = (self.sigma_p_m / cfg.sigma_p_ref_m) ** 2 + (self.sigma_r_rad / cfg.sigma_r_ref_rad) ** 2
        return float(np.exp(-0.5 * a))

    def ready(self, cfg: MapConfig) -> bool:
        """Confirmed and certain enough to start a pollination attempt."""
        return (self.status == CONFIRMED and self.hits >= cfg.ready_min_hits
                and self.sigma_p_m <= cfg.ready_sigma_p_m and self.sigma_r_rad <= cfg.ready_sigma_r_rad)

    def majority_truth(self) -> int:
        """Simulation scoring only: the ground-truth flower most of its measurements came from."""
        if not self.truth_votes:
            return -1
        k, v = max(self.truth_votes.items(), key=lambda kv: kv[1])
        return int(k)

    def to_json(self) -> dict:
        return {"id": self.id, "pos": self.pos.to_json(), "rot": self.rot.to_json(), "status": self.status,
                "hits": self.hits, "misses": self.misses, "consecutive_misses": self.consecutive_misses,
                "born_t": self.born_t, "last_t": self.last_t, "pollinated": self.pollinated,
                "attempts": self.attempts, "view_dirs": [list(map(float, v)) for v in self.view_dirs],
                "truth_votes": {str(k): v for k, v in self.truth_votes.items()},
                "clean": self.clean.to_json() if self.clean is not None else None, "clean_t": self.clean_t,
                "seen_from": [list(map(float, v)) for v in self.seen_from],
                "rot_depth": self.rot_depth.to_json() if self.rot_depth is not None else None,
                "depth_min_updates": self.depth_min_updates}

    @classmethod
    def from_json(cls, d: dict) -> "FlowerTrack":
        return cls(int(d["id"]), PositionKF.from_json(d["pos"]), rotation_filter_from_json(d["rot"]), d["status"],
                   int(d["hits"]), int(d["misses"]), int(d["consecutive_misses"]), float(d["born_t"]),
                   float(d["last_t"]), bool(d["pollinated"]), int(d["attempts"]),
                   [np.asarray(v, float) for v in d["view_dirs"]],
                   {int(k): int(v) for k, v in d["truth_votes"].items()},
                   PositionKF.from_json(d["clean"]) if d.get("clean") else None, float(d.get("clean_t", 0.0)),
                   [list(map(float, v)) for v in d.get("seen_from", [])],
                   rotation_filter_from_json(d["rot_depth"]) if d.get("rot_depth") else None,
                   int(d.get("depth_min_updates", 0)))


class FlowerMap:
    """All flowers seen so far (see the module docstring)."""

    def __init__(self, config: MapConfig | None = None, autosave_path: str | Path | None = None):
        self.config = config or MapConfig()
        self.tracks: dict[int, FlowerTrack] = {}
        self.next_id = 0
        self.seq = 0           # number of completed updates (frames) applied
        self.t = 0.0
        self.autosave_path = None if autosave_path is None else Path(autosave_path)

    # ------------------------------------------------------------------ queries
    def disturb(self, track_id: int, sigma_p_m: float, sigma_r_rad: float = 0.0) -> None:
        """The flower of ``track_id`` may have been moved (an arm passed within touching
        distance of its estimate): widen its covariances by these 1-sigma amounts, so it is no
        longer taken as known that well (``ready``, a blind finish) until views see it again,
        and those views can move it without being gated out."""
        tr = self.tracks[track_id]
        tr.pos.inflate(sigma_p_m)
        if sigma_r_rad > 0:
            tr.rot.inflate(sigma_r_rad)
            if tr.rot_depth is not None:
                tr.rot_depth.inflate(sigma_r_rad)

    def active(self) -> list[FlowerTrack]:
        return [t for t in self.tracks.values() if t.status != DROPPED]

    def confirmed(self) -> list[FlowerTrack]:
        return [t for t in self.tracks.values() if t.status == CONFIRMED]

    def ready_unpollinated(self) -> list[FlowerTrack]:
        return [t for t in self.confirmed() if not t.pollinated and t.ready(self.config)]

    # ------------------------------------------------------------------ update
    def _position(self, m: MeasurementLike, facing: np.ndarray, cam_pos: np.ndarray | None) -> np.ndarray:
        """The measurement's point (world), corrected for its estimator's range bias on the view
        side ``facing`` gives (``MapConfig.range_bias_correction``); as measured when the
        measurement states no bias or the camera position is unknown."""
        z = np.asarray(m.position_world, float)
        rb = getattr(m, "range_bias", None)
        if rb is None or cam_pos is None or not self.config.range_bias_correction:
            return z
        return rb.corrected(z, facing, cam_pos)

    def _new_track(self, m: MeasurementLike, t: float, view_dir: np.ndarray | None,
                   position: np.ndarray) -> FlowerTrack:
        """A track born from ``m``, at ``position`` (its point, range bias corrected: :meth:`_position`)."""
        tr = FlowerTrack(self.next_id, PositionKF.from_measurement(position, self._meas_cov(m),
                                                                   q_m2_per_s=self.config.position_q_m2_per_s),
                         make_rotation_filter(self.config.rotation_filter, np.asarray(m.R_world_flower, float),
                                              float(m.rot_sigma_rad), sign_vote=self.config.rotation_sign_vote),
                         born_t=t, last_t=t, depth_min_updates=int(self.config.depth_facing_min_updates))
        self._update_depth_facing(tr, m)
        if view_dir is not None:
            tr.view_dirs.append(view_dir)
        tid = truth_id(m)
        tr.truth_votes[tid] = 1
        self.tracks[tr.id] = tr
        self.next_id += 1
        return tr

    def _update_depth_facing(self, tr: FlowerTrack, m: MeasurementLike) -> None:
        """Feed a depth-derived facing to the track's depth-only filter (MapConfig)."""
        if self.config.depth_facing_min_updates <= 0 or not bool(getattr(m, "facing_from_depth", False)):
            return
        R = np.asarray(m.R_world_flower, float)
        if tr.rot_depth is None:
            tr.rot_depth = make_rotation_filter(self.config.rotation_filter, R, float(m.rot_sigma_rad),
                                                sign_vote=self.config.rotation_sign_vote)
        else:
            tr.rot_depth.update(R, float(m.rot_sigma_rad))

    def _visible(self, tr: FlowerTrack, camera: PinholeCamera, world_from_camera: np.ndarray,
                 depth: np.ndarray | None) -> bool:
        uv, z = camera.project_world(tr.pos.x, world_from_camera)
        lo, hi = self.config.visible_depth_range_m
        if not (lo <= z <= hi):
            return False
        m = 4
        if not (m <= uv[0] < camera.width - m and m <= uv[1] < camera.height - m):
            return False
        if depth is not None:
            u, v = int(round(uv[0])), int(round(uv[1]))
            win = depth[max(0, v - 2):v + 3, max(0, u - 2):u + 3]
            win = win[win > 0]
            if win.size and np.median(win) < z - 0.02:
                return False  # something nearer is in front of it: occluded, not missed
        # facing away from the camera: the estimator is not expected to see it
        cam = np.asarray(world_from_camera)[:3, 3]
        d = cam - tr.pos.x
        if np.dot(d / np.linalg.norm(d), tr.rot.facing) < -0.2:
            return False
        return True

    def update(self, measurements: Sequence[MeasurementLike], t: float, camera: PinholeCamera | None = None,
               world_from_camera: np.ndarray | None = None, depth: np.ndarray | None = None) -> list[tuple[int, int]]:
        """Fuse one frame's measurements. Returns (measurement index, track id) pairs.

        ``camera`` and ``world_from_camera`` (the frame's) enable miss counting and the
        pixel association of measurements without depth; ``depth`` (the frame's measured
        z-depth) lets occluded tracks not count as missed.
        """
        cfg = self.config
        dt = max(0.0, t - self.t)
        self.t = max(self.t, t)
        ms = [m for m in measurements if float(m.score) >= cfg.min_score]
        idx_of = [i for i, m in enumerate(measurements) if float(m.score) >= cfg.min_score]
        active = self.active()
        for tr in active:
            tr.pos.predict(dt)
            tr.rot.predict(dt)
            if tr.rot_depth is not None:
                tr.rot_depth.predict(dt)
        cam_pos = None if world_from_camera is None else np.asarray(world_from_camera, float)[:3, 3]
        pairs: list[tuple[int, int]] = []
        used_tracks: set[int] = set()
        # --- 3D association (depth-valid measurements)
        iv = [k for k, m in enumerate(ms) if bool(m.depth_valid)]
        if iv and active:
            C = np.full((len(iv), len(active)), 1e9)
            X = np.array([tr.pos.x for tr in active])
            for a, k in enumerate(iv):
                m = ms[k]
                # only tracks the range-bias correction could bring within max_assoc_dist_m
                # (it moves the point by at most max |bias|): the same pairs, far fewer corrections
                rb = getattr(m, "range_bias", None)
                slack = (max(abs(float(b)) for b in rb.bias_m)
                         if rb is not None and cam_pos is not None and cfg.range_bias_correction else 0.0)
                near = np.linalg.norm(X - np.asarray(m.position_world, float), axis=1) <= cfg.max_assoc_dist_m + slack
                R_m = self._meas_cov(m) if near.any() else None
                for b in np.flatnonzero(near):
                    tr = active[b]
                    z = self._position(m, tr.rot.facing, cam_pos)
                    if np.linalg.norm(z - tr.pos.x) > cfg.max_assoc_dist_m:
                        continue
                    d2 = tr.pos.mahalanobis2(z, R_m)
                    if d2 <= cfg.gate_chi2:
                        C[a, b] = d2 + (0.0 if tr.status == CONFIRMED else 0.5)
            rows, cols = linear_sum_assignment(C)
            assigned = {}
            for r, c in zip(rows, cols):
                if C[r, c] < 1e8:
                    assigned[iv[r]] = active[c]
        else:
            assigned = {}
        # --- image association (no depth): project tracks, gate in pixels
        ip = [k for k, m in enumerate(ms) if not bool(m.depth_valid)]
        if ip and active and camera is not None and world_from_camera is not None:
            taken = {tr.id for tr in assigned.values()}
            free = [tr for tr in active if tr.id not in taken]
            if free:
                P = np.stack([tr.pos.x for tr in free])
                uv, z = camera.project_world(P, world_from_camera)
                C = np.full((len(ip), len(free)), 1e9)
                for a, k in enumerate(ip):
                    c = np.asarray(ms[k].center_px, float)
                    dpx = np.linalg.norm(uv - c[None], axis=1)
                    ok = (z > 0) & (dpx <= cfg.pixel_gate_px)
                    C[a, ok] = dpx[ok]
                rows, cols = linear_sum_assignment(C)
                for r, c in zip(rows, cols):
                    if C[r, c] < 1e8:
                        assigned[ip[r]] = free[c]
        # --- apply updates
        for k, m in enumerate(ms):
            view_dir = None
            if cam_pos is not None:
                ref = np.asarray(m.position_world, float)
                d = cam_pos - ref
                if np.linalg.norm(d) > 1e-9:
                    view_dir = d / np.linalg.norm(d)
            tr = assigned.get(k)
            if tr is None:
                if bool(m.depth_valid):
                    x = self._position(m, np.asarray(m.R_world_flower, float)[:, 2], cam_pos)
                    tr = self._new_track(m, t, view_dir, x)
                    self._note_view(tr, m, view_dir, camera, world_from_camera, x)
                    pairs.append((idx_of[k], tr.id))
                    used_tracks.add(tr.id)
                continue
            if bool(m.depth_valid):
                x = self._position(m, tr.rot.facing, cam_pos)
                tr.pos.update(x, self._meas_cov(m))
                self._note_view(tr, m, view_dir, camera, world_from_camera, x)
            tr.rot.update(np.asarray(m.R_world_flower, float), float(m.rot_sigma_rad))
            self._update_depth_facing(tr, m)
            tr.hits += 1
            tr.consecutive_misses = 0
            tr.last_t = t
            if view_dir is not None:
                tr.view_dirs.append(view_dir)
                del tr.view_dirs[:-32]
            tid = truth_id(m)
            tr.truth_votes[tid] = tr.truth_votes.get(tid, 0) + 1
            if tr.status == TENTATIVE and tr.hits >= cfg.confirm_hits:
                tr.status = CONFIRMED
            pairs.append((idx_of[k], tr.id))
            used_tracks.add(tr.id)
        # --- misses
        if camera is not None and world_from_camera is not None:
            for tr in active:
                if tr.id in used_tracks or not self._visible(tr, camera, world_from_camera, depth):
                    continue
                tr.consecutive_misses += 1
                if tr.pollinated:   # never dropped; its misses tell that the flower moved
                    continue
                tr.misses += 1
                if tr.status == TENTATIVE and tr.consecutive_misses >= cfg.drop_tentative_misses:
                    tr.status = DROPPED
                elif tr.status == CONFIRMED and tr.consecutive_misses >= cfg.drop_confirmed_misses:
                    tr.status = DROPPED
        self._merge_duplicates()
        self.seq += 1
        if self.autosave_path is not None:
            self.save(self.autosave_path)
        return pairs

    def visible_fraction(self, m: MeasurementLike, facing: np.ndarray, camera: PinholeCamera | None,
                         world_from_camera: np.ndarray | None) -> float:
        """Share of the flower a depth-valid measurement's mask shows: its ``area_px`` over
        π (f r / z)² |cos θ| (a disc of ``flower_radius_m`` at the measurement's depth, θ between
        ``facing`` and the view ray; |cos θ| at least 0.2). NaN when unknown."""
        area = float(getattr(m, "area_px", float("nan")))
        if camera is None or world_from_camera is None or not np.isfinite(area):
            return float("nan")
        T = np.asarray(world_from_camera, float)
        p_cam = T[:3, :3].T @ (np.asarray(m.position_world, float) - T[:3, 3])
        z = float(p_cam[2])
        if z <= 0:
            return float("nan")
        ray = T[:3, :3] @ (p_cam / np.linalg.norm(p_cam))
        cos = max(abs(float(np.dot(ray, facing))), 0.2)
        f = 0.5 * (camera.fx + camera.fy)
        return area / (np.pi * (f * self.config.flower_radius_m / z) ** 2 * cos)

    def _note_view(self, tr: FlowerTrack, m: MeasurementLike, view_dir, camera, world_from_camera,
                   position: np.ndarray) -> None:
        """A depth-valid view of ``tr`` (its point: ``position``, range bias corrected):
        its visible share goes to ``seen_from`` (with the view direction) and, when at least
        ``clean_min_visible_fraction``, the view updates ``clean``."""
        vis = self.visible_fraction(m, tr.rot.facing, camera, world_from_camera)
        if view_dir is not None and np.isfinite(vis):
            tr.seen_from.append([*map(float, view_dir), float(vis)])
            del tr.seen_from[:-64]
        thr = self.config.clean_min_visible_fraction
        if thr <= 0 or not (vis >= thr):
            return
        z, R = np.asarray(position, float), self._meas_cov(m)
        if tr.clean is None:
            tr.clean = PositionKF.from_measurement(z, R, q_m2_per_s=self.config.position_q_m2_per_s)
        else:
            tr.clean.predict(max(0.0, self.t - tr.clean_t))
            tr.clean.update(z, R)
        tr.clean_t = self.t

    def _meas_cov(self, m: MeasurementLike) -> np.ndarray:
        """The measurement's position covariance (world) plus the sway variance."""
        c = np.asarray(m.cov_position_world, float)
        s2 = self.config.sway_sigma_m ** 2
        return c + s2 * np.eye(3) if s2 > 0 else c

    def _merge_duplicates(self) -> None:
        conf = [t for t in self.active()]
        if len(conf) < 2:
            return
        cfg = self.config
        # only pairs that could merge are visited (in the same order): a pair further apart than
        # twice the largest merge distance stays apart even after a track takes over another's
        # position (which moves it by at most displaced_merge_dist_m)
        reach = 2.0 * max(cfg.merge_dist_m, cfg.pollinated_merge_dist_m, cfg.displaced_merge_dist_m)
        X = np.array([t.pos.x for t in conf])
        near = np.sum((X[:, None, :] - X[None, :, :]) ** 2, axis=2) <= reach ** 2
        for i, j in zip(*np.nonzero(np.triu(near, 1))):
            a, b = conf[i], conf[j]
            if a.status == DROPPED or b.status == DROPPED:
                continue
            d = float(np.linalg.norm(a.pos.x - b.pos.x))
            if a.pollinated or b.pollinated:
                keep, drop = (a, b) if a.pollinated else (b, a)
                moved = keep.consecutive_misses >= self.config.displaced_after_misses and not drop.pollinated
                if d < self.config.pollinated_merge_dist_m or (moved and d < self.config.displaced_merge_dist_m):
                    if moved and drop.last_t >= keep.last_t:
                        keep.pos, keep.rot, keep.rot_depth = drop.pos, drop.rot, drop.rot_depth   # where it is seen now
                        keep.clean, keep.clean_t = drop.clean, drop.clean_t
                        keep.consecutive_misses = 0
                        keep.last_t = drop.last_t
                    self._absorb(keep, drop)
            elif d < self.config.merge_dist_m:   # centres of two flowers are >= 2 cm apart: one flower
                self._absorb(*((a, b) if a.hits >= b.hits else (b, a)))

    @staticmethod
    def _absorb(keep: FlowerTrack, drop: FlowerTrack) -> None:
        """``drop`` is the same flower as ``keep``: its flags, attempts and votes go to ``keep``."""
        keep.pollinated = keep.pollinated or drop.pollinated
        keep.attempts += drop.attempts
        for k, v in drop.truth_votes.items():
            keep.truth_votes[k] = keep.truth_votes.get(k, 0) + v
        drop.status = DROPPED

    def mark_pollinated(self, track_id: int) -> None:
        self.tracks[track_id].pollinated = True
        if self.autosave_path is not None:
            self.save(self.autosave_path)

    # ------------------------------------------------------------------ storage
    def to_json(self) -> dict:
        return {"format": MAP_FORMAT, "units": "m", "seq": self.seq, "t": self.t, "next_id": self.next_id,
                "config": self.config.to_json(), "tracks": [tr.to_json() for tr in self.tracks.values()]}

    def save(self, path: str | Path) -> None:
        """Atomic: a reader (or a crash) sees the previous file or this one, never a mix."""
        write_json_atomic(path, self.to_json(), indent=None)

    @classmethod
    def load(cls, path: str | Path, autosave: bool = True) -> "FlowerMap":
        """The map saved at ``path``, every field checked (:func:`flope.refine.map_io.read_map`)."""
        from .map_io import read_map

        return read_map(path, autosave=autosave)
