"""The Commander: closed-loop pollination in simulation (one or several arms, one map).

Conventions (docs/conventions.md): metres, seconds (simulated robot time), world z up.

Loop (discrete events): the arm with the earliest clock acts next; every action (move,
capture + estimate, rub) advances that arm's clock by the arm's time model, so several arms
work in parallel on one map. Per arm (see :mod:`.states`):

- SEARCH: if a *ready* (confirmed, certain) unpollinated flower is reachable and claimed by
  no other arm, claim it → APPROACH; else move to the next search view, capture, estimate,
  update the map.
- APPROACH (rough localisation): tip to ``standoff_m`` short of the map's estimate, along
  −facing (tilted up to ``approach_tilts_deg`` when the arm needs it).
- SERVO: each step captures a frame, takes the live measurement nearest the target (the
  global estimate is not used for position), moves the tip a fraction ``servo_gain`` of the
  remaining standoff closer, and below ``contact_m`` goes to contact.
- RUB: a small rub at the contact; the attempt is scored against the TRUE flower at that
  instant (:class:`SuccessCriteria`); the flower is marked pollinated in the map → RETREAT.

Faults (``FaultConfig``): dropped frames (no measurements), depth dropouts (whole depth
image invalid), and an arm that fails mid-run (its claim is released; the others go on).
The measurement source is a parameter: :class:`~flope.refine.simulated.OracleNoisyEstimator`
(simulation) or any ``estimator(rgb, depth, K, world_from_camera)`` (the real P(I, D)).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..refine.filters import facing_angle, sphere_exp, tangent_basis
from ..refine.map import FlowerMap, MapConfig
from ..refine.simulated import OracleNoisyEstimator, OracleNoiseConfig
from ..robots.arm import Arm
from ..robots.world import SimWorld
from .motion import MotionConfig, arm_polyline, plan_motion, polyline_touches, via_configurations
from .search import CoverageGrid, make_search
from .states import ArmStateMachine, State


@dataclass
class SuccessCriteria:
    """An attempt succeeds when the tip at contact is within ``pos_tol_m`` of the TRUE flower
    centre and the approach (tip axis) is within ``angle_tol_deg`` of the TRUE −facing."""

    pos_tol_m: float = 0.004
    angle_tol_deg: float = 30.0


@dataclass
class FaultConfig:
    p_frame_drop: float = 0.03
    p_depth_dropout: float = 0.03
    fail_arm: str | None = None
    fail_at_s: float = 60.0


@dataclass
class CommanderConfig:
    search: str = "nbv"
    standoff_m: float = 0.06
    servo_gain: float = 0.6
    contact_m: float = 0.008
    servo_max_steps: int = 8
    servo_max_lost: int = 2
    servo_gate_m: float = 0.02
    # what the servo steers to: "track" = the target's filtered position once this frame's
    # measurement is fused into it (falls back to the measurement when it went to another
    # track); "measurement" = the raw live measurement
    servo_live: str = "track"
    # at the first servo frame the target must show at least this share of the disc a flower
    # of ``flower_radius_m`` would cover at the live distance; less means a leaf hides it from
    # the approach side (its estimate is then biased by cm, and the tip would hit the leaf):
    # the arm gives that flower up instead of rubbing a leaf. 0 disables the check.
    min_visible_fraction: float = 0.5
    # try first the approach directions from which the map's views saw at least
    # min_visible_fraction of the flower (FlowerTrack.visibility_toward): a leaf that hides it
    # from the straight approach is gone round instead of found at the first servo frame
    approach_by_visibility: bool = True
    # ... unless the map already knows the flower this well (largest 1-sigma of its track's
    # position, from the earlier views): then the close view is not trusted, and the tip goes
    # straight to the map's estimate ("blind" finish). 0 disables: a hidden target is a failed try.
    blind_max_sigma_p_m: float = 0.0025
    blind_max_facing_disagreement_deg: float = 30.0
    # ... checked only when the close view shows at least this share of the flower (the
    # facing of a sliver is noise: UR5 runs, a flower given up after three such refusals with
    # its track 1.3° off and the slivers' 37-69°; "close view's facing disagrees" was the most
    # common failed try, 51 of 138 in 20 runs). Before the map corrected views from behind and
    # trusted partial views less (10 runs each): 0.15 gave 96.3 % attempts / 93.7 % success,
    # 0 (always checked) 94.2 / 96.3 — blind finishes on slivers missed. With those (UR5 NBV,
    # seeds 0-19): 0.15 96.3 / 97.4 %, 0 93.9 / 97.0 %
    blind_facing_min_visible: float = 0.15
    # ... the close view's (partial) estimate within this of the map's is fused into the aim
    # (blind_aim); a larger gap is a sliver that may not be the target (blind_far_view)
    blind_max_disagreement_m: float = 0.008
    # ... farther than that: "refuse" (a failed try), or "map": finish blind on the map's
    # estimate from before this view (the close view, a sliver that may not be the target,
    # is not fused into the aim). UR5 NBV, 10 runs each: "map" 95.3 % attempts / 95.4 %
    # success, "refuse" 90.0 / 94.6
    blind_far_view: str = "map"
    # ... and a target the close views lose altogether (servo_max_lost frames) is finished blind
    # on the map's estimate too, when the map is that sure and its views agree on the flower's
    # side (front_trust_track_votes: nothing close checks the front); False: a failed try.
    # Off: UR5 NBV, two 10-run sets each, on 94.7 / 94.2 and 93.7 / 91.5 % (attempts / success;
    # three of its misses went where no flower was any more), off 95.3 / 95.4 and 93.2 / 95.5
    blind_when_lost: bool = False
    # ... aimed at the track's clean position (fused from the views that showed the whole
    # flower, :class:`~flope.refine.map.MapConfig`) when that is known within
    # blind_max_sigma_p_m. Off: UR5 NBV, 10 runs each, no measurable gain (success 87.3 ± 5.4 %
    # with it, 89.0 ± 4.0 % without; blind finishes 51 of 75 and 46 of 62 succeeded)
    blind_use_clean: bool = False
    # what a blind finish aims at: "fused" = the track once this close view is fused into it
    # (its centre is the rim circle's, not the visible part's: flope.pose.uplift.fit_rim_circle);
    # "map" = the estimate the approach aimed at, before the close view
    blind_aim: str = "fused"
    # when: "first" = at the first hidden view; "second" = from the second try at the flower on,
    # or on the first when no other approach direction is left for this arm (try a sighted
    # finish from another direction first); "last" = only on the flower's last try
    # (``max_tries_per_track`` reached, or no other direction left). "second" measured no more
    # successful and fewer attempts on the UR5 (README, Table II): the other direction is
    # mostly hidden too, and the retries cost attempts
    blind_when: str = "first"
    flower_radius_m: float = 0.0149
    check_front: bool = True
    # True: the front check (and the blind finish's facing agreement) only on a live facing
    # measured from the depth (the petal plane). In UR5 diagnosis runs (3 seeds, 31 "seen from
    # behind" events) a network-only facing was > 60° off in 20 of its 21 — but the direction
    # that false alarm blocks sends the arm round to another one, where it often gets a sighted
    # or better blind finish: with True, UR5 NBV (10 runs) gave 93.7 % attempts / 79.5 %
    # success (blind finishes 45 of 86 succeeded), with False 90.5 % / 87.3 % (51 of 75)
    front_needs_depth_facing: bool = False
    # ... and a close view showing the back is not believed over a track whose views agree on
    # its flower's side by at least this many (FlowerTrack.side_votes): the live facing is taken
    # as reversed (the network's sign). UR5 runs before the map's sign vote: 54 of 70 "seen from
    # behind" were a reversed live facing on a track within 17° of the truth; with it, 9 of 9
    # (tracks 1-7° off, votes 1-9). UR5 NBV, 10 runs each: votes >= 10 92.1 % attempts / 91.4 %
    # success, >= 3 89.5 / 93.0, >= 1 92.1 / 90.1 (spread ±4-7). 0: always believe the view
    front_trust_track_votes: float = 3.0
    press_m: float = 0.001
    approach_tilts_deg: tuple = (0.0, 12.0, 24.0)
    # when none of those directions is feasible: these tilts at 12 azimuths, up to the contact
    # limit max_tip_off_facing_deg (a flower at the edge of the arm's reach; UR5, default plant:
    # flower 5 is reachable from 1 of the 13 directions above, at 24°, and a track 3° off its
    # facing found none and was marked unreachable). The same planner decides which flowers
    # count as reachable (on the true poses; on the UR5 the same 19 of 22 flowers either way)
    approach_fallback_tilts_deg: tuple = (6.0, 12.0, 18.0, 24.0, 26.0)
    max_attempts_per_track: int = 1
    # an approach that failed (target occluded, seen from behind, lost, servo goal out of
    # reach) blocks that direction for the flower; the next try comes from a direction at
    # least ``blocked_cone_deg`` away; after ``max_tries_per_track`` failed tries it is given up
    max_tries_per_track: int = 3
    # the servo turns the tip toward the refined −facing when they are this close (a facing
    # estimate farther off is not trusted over the planned direction)
    facing_correction_cone_deg: float = 30.0
    # when the halfway turn is out of reach, the largest turn toward it that is reachable is
    # found by this many bisection steps (0: the planned direction unturned). A flower at the
    # edge of the arm's reach (UR5: flower 5 of the default plant, reachable from one 24°-tilted
    # direction of 13) otherwise met the contact check 24-27° off its facing
    facing_correction_bisect: int = 3
    # no contact when the tip would meet the flower more than this off the track's −facing
    # (the pollinator must come within the criteria's 30°; the track's facing is known to a
    # few degrees): the try fails and another direction is tried. UR5 runs (5, before this):
    # 3 failures at 27-44° off, successes up to 25°. 0 disables
    max_tip_off_facing_deg: float = 26.0
    # ... unless the track's facing moved during the servo (the close views refined it) and
    # another direction is feasible on the refined facing: the arm backs out and approaches
    # again from there, at most this many times per try (not a failed try: the direction was
    # planned on a stale facing). UR5 runs: flower 5 of the default plant, reachable from one
    # direction only, planned on a facing 17° off that the servo refined to 3°, then given up
    max_replans_per_try: int = 1
    blocked_cone_deg: float = 15.0
    # the arm knows where it went: when a link passed within touching distance of a mapped
    # flower (its estimate; flower_radius_m + this margin + the link's radius), that flower may
    # have been pushed, so its track's covariance is widened by contact_sigma_m (position) and
    # contact_sigma_deg (facing) — not finished blind or approached on the old estimate until
    # views see it again. 0 disables
    contact_margin_m: float = 0.004
    contact_sigma_m: float = 0.006
    contact_sigma_deg: float = 8.0
    time_budget_s: float = 600.0
    max_frames: int = 400
    patience_views: int = 10
    min_initial_views: int = 6
    criteria: SuccessCriteria = field(default_factory=SuccessCriteria)
    faults: FaultConfig = field(default_factory=FaultConfig)
    # keep the arm off the mapped flowers (via points; see :mod:`.motion`)
    motion: MotionConfig = field(default_factory=MotionConfig)

    def to_json(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k not in ("criteria", "faults", "motion")}
        d["approach_tilts_deg"] = list(self.approach_tilts_deg)
        d["approach_fallback_tilts_deg"] = list(self.approach_fallback_tilts_deg)
        d["criteria"] = dict(self.criteria.__dict__)
        d["faults"] = dict(self.faults.__dict__)
        d["motion"] = dict(self.motion.__dict__)
        return d


@dataclass
class _ArmCtx:
    arm: Arm
    sm: ArmStateMachine
    clock: float = 0.0
    target: int | None = None
    approach_dir: np.ndarray | None = None
    standoff: float = 0.0
    live: np.ndarray | None = None
    lost: int = 0
    steps: int = 0
    views: int = 0
    unreachable: set = field(default_factory=set)
    pending_q: np.ndarray | None = None
    no_view: int = 0
    replans: int = 0
    vis_checked: bool = False
    blind: bool = False
    blind_refused: str = ""          # why the last blind finish was not made (run log)
    visible_fraction: float = float("nan")
    approach_err_mm: float = float("nan")   # simulation scoring only: map estimate at the approach vs truth


def approach_directions(facing: np.ndarray, tilts_deg, blocked=(), blocked_cone_deg: float = 15.0,
                        azimuths: int = 6) -> list[np.ndarray]:
    """Tip directions to try: −facing first, then tilted by each angle at ``azimuths``
    azimuths; none within ``blocked_cone_deg`` of a ``blocked`` direction (one that failed before)."""
    d0 = -np.asarray(facing, float)
    out = [d0]
    E = tangent_basis(d0)
    for t in tilts_deg:
        if t <= 0:
            continue
        for k in range(azimuths):
            a = 2 * np.pi * k / azimuths
            out.append(sphere_exp(d0, np.radians(t) * (np.cos(a) * E[:, 0] + np.sin(a) * E[:, 1])))
    if len(blocked):
        cos_min = np.cos(np.radians(blocked_cone_deg))
        out = [d for d in out if all(float(np.dot(d, b)) < cos_min for b in blocked)]
    return out


def order_by_visibility(dirs: list[np.ndarray], visibility: Callable[[np.ndarray], float],
                        min_visible: float) -> list[np.ndarray]:
    """Approach directions (tip travel, unit) in the order to try them: first those from which
    the flower is expected to show at least ``min_visible`` of itself (``visibility(view_dir)``,
    view_dir = flower -> camera = −d), then those never seen from (NaN), each group in the
    given order; last the rest, best expected first (a leaf hides the flower from that side)."""
    pred = [visibility(-np.asarray(d, float)) for d in dirs]
    key = [(0, i) if p >= min_visible else (1, i) if not np.isfinite(p) else (2, -p) for i, p in enumerate(pred)]
    return [dirs[i] for i in sorted(range(len(dirs)), key=lambda i: key[i])]


def plan_pollination(arm: Arm, position: np.ndarray, facing: np.ndarray, standoff_m: float, tilts_deg,
                     blocked=(), blocked_cone_deg: float = 15.0,
                     visibility: Callable[[np.ndarray], float] | None = None, min_visible: float = 0.5,
                     fallback_tilts_deg=(), fallback_azimuths: int = 12):
    """(approach direction, q at the standoff) for the first feasible direction, or None.
    The contact pose must be reachable too. ``blocked``: directions not to use again.
    ``visibility``: view direction -> expected visible share (:func:`order_by_visibility`).
    ``fallback_tilts_deg``: when none of the directions is feasible, these tilts at
    ``fallback_azimuths`` azimuths are tried too (a flower at the edge of the arm's reach)."""
    def first_feasible(dirs):
        if visibility is not None:
            dirs = order_by_visibility(dirs, visibility, min_visible)
        for d in dirs:
            q_c = arm.solve_tip(position, d, max_candidates=1)
            if q_c is None:
                continue
            q_s = arm.solve_tip(position - standoff_m * d, d, q0=q_c, max_candidates=1, keep_twist=True)
            if q_s is not None:
                return d, q_s
        return None

    dirs = approach_directions(facing, tilts_deg, blocked, blocked_cone_deg)
    got = first_feasible(dirs)
    if got is None and len(fallback_tilts_deg):
        got = first_feasible([d for d in approach_directions(facing, fallback_tilts_deg, blocked, blocked_cone_deg,
                                                             fallback_azimuths)
                              if all(float(np.dot(d, t)) < 1.0 - 1e-9 for t in dirs)])   # not tried already
    return got


class Commander:
    def __init__(self, world: SimWorld, arms: list[Arm], config: CommanderConfig | None = None,
                 source: Callable | None = None, fmap: FlowerMap | None = None, seed: int = 0,
                 log: "RunLog | None" = None):
        self.world = world
        self.cfg = config or CommanderConfig()
        if self.cfg.blind_far_view not in ("refuse", "map"):
            raise ValueError(f"CommanderConfig.blind_far_view must be 'refuse' or 'map', got {self.cfg.blind_far_view!r}")
        if self.cfg.blind_aim not in ("fused", "map"):
            raise ValueError(f"CommanderConfig.blind_aim must be 'fused' or 'map', got {self.cfg.blind_aim!r}")
        if self.cfg.blind_when not in ("first", "second", "last"):
            raise ValueError(f"CommanderConfig.blind_when must be 'first', 'second' or 'last', got {self.cfg.blind_when!r}")
        self.rng = np.random.default_rng(seed)
        self.source = source if source is not None else OracleNoisyEstimator(OracleNoiseConfig(), seed=seed)
        self.map = fmap or FlowerMap(MapConfig())
        self.ctx = [_ArmCtx(a, ArmStateMachine(a.name)) for a in arms]
        lo, hi = world.scene.bounds(plant_only=True)
        lo = np.maximum(lo, [-0.45, -0.45, 0.25])  # the foliage above the pot
        self.search = make_search(self.cfg.search, lo, hi)
        self.coverage = CoverageGrid(lo, hi)
        self.claims: dict[int, str] = {}
        self.attempts: list[dict] = []
        self.events: list[dict] = []
        self.n_frames = 0
        self.views_since_progress = 0
        self.log = log
        self.debug = False
        self.blocked: dict[int, list[np.ndarray]] = {}   # track -> approach directions that failed
        self.failed_tries: dict[int, int] = {}
        self._n_confirmed_last = (0, 0, 0)

    # ----------------------------------------------------------------- measuring
    def _measure(self, c: _ArmCtx):
        f = self.cfg.faults
        t = c.clock
        T = c.arm.fk_camera()
        drop_depth = self.rng.random() < f.p_depth_dropout
        frame = self.world.capture(T, t, arm=c.arm.name, drop_depth=drop_depth)
        self.n_frames += 1
        c.clock += c.arm.timing.frame_s
        if drop_depth:
            self.events.append({"t": t, "arm": c.arm.name, "fault": "depth dropout"})
        if self.rng.random() < f.p_frame_drop:
            self.events.append({"t": t, "arm": c.arm.name, "fault": "missed frame"})
            return frame, []
        if isinstance(self.source, OracleNoisyEstimator):
            ms = self.source.measure(frame.flower_id, frame.depth, frame.camera, frame.world_from_camera,
                                     self.world.truth(t))
        elif hasattr(self.source, "measure_frame"):  # e.g. EstimatorSource (the real P(I, D))
            ms = list(self.source.measure_frame(frame))
        else:
            ms = list(self.source(frame.rgb, frame.depth, frame.K, frame.world_from_camera))
        pairs = self.map.update(ms, t, frame.camera, frame.world_from_camera, frame.depth)
        self.coverage.observe(frame.camera, frame.world_from_camera, frame.depth)
        if self.log is not None:
            self.log.frame(frame, ms, self.map, c.arm)
        return frame, self._pairs(ms, pairs)

    @staticmethod
    def _pairs(ms, pairs):
        d = {i: tid for i, tid in pairs}
        return [(m, d.get(i)) for i, m in enumerate(ms)]

    # ----------------------------------------------------------------- motion
    def _mapped_flowers(self, target: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 3) of the flowers the map knows (every active track, pollinated ones
        too) and a (K,) mask of the one the tip may touch (the target)."""
        trs = self.map.active()
        if not trs:
            return np.zeros((0, 3)), np.zeros(0, bool)
        return (np.stack([t.position_world for t in trs]),
                np.array([t.id == target for t in trs], bool))

    def _move(self, c: _ArmCtx, q_to: np.ndarray, target: int | None = None) -> None:
        """Move to ``q_to`` along a path that keeps off the mapped flowers (:mod:`.motion`)."""
        P, free = self._mapped_flowers(target)
        path, n_hit = plan_motion(c.arm, c.arm.q, q_to, P, self.cfg.motion, tip_free=free)
        if n_hit:
            self.events.append({"t": c.clock, "arm": c.arm.name, "event": "no clear path",
                                "mapped_flowers_in_the_way": n_hit, "state": c.sm.state.value})
        for q in path:
            self._move_segment(c, q, target)

    def _path_cost(self, c: _ArmCtx):
        """For the search: q -> mapped flowers the best path from here to q would touch."""
        if not self.cfg.motion.enabled:
            return None
        P, free = self._mapped_flowers(None)
        if len(P) == 0:
            return None
        q0 = c.arm.q.copy()
        vias = via_configurations(c.arm, q0, self.cfg.motion)
        return lambda q: plan_motion(c.arm, q0, q, P, self.cfg.motion, tip_free=free, vias=vias)[1]

    def _move_segment(self, c: _ArmCtx, q_to: np.ndarray, target: int | None = None) -> None:
        """One joint-space line to ``q_to``; the world lets the arm push the (true) flowers it touches.
        ``target``: a track being approached; the tip rod and camera may touch the real
        flower at the tip's goal (that is the point), the other links may not."""
        q0 = c.arm.q.copy()
        dur = c.arm.timing.move_s(q0, q_to)
        # the same arm polyline and link radii the planner checks against the map
        lines = [arm_polyline(c.arm, q0 + s * (q_to - q0)) for s in np.linspace(0.0, 1.0, 5)[1:]]
        polys, radii = [pts for pts, _ in lines], lines[0][1]
        t_end = c.clock + dur
        meant = None
        if target is not None:
            # the real flower the arm is driving at: the one at the live estimate of the target
            aim = c.live if c.live is not None else self.map.tracks[target].position_world
            meant = self.world.flower_at(aim, t_end)
        excl = {meant} if meant is not None else set()
        self._note_contacts(c, polys, radii, target)
        touched = self.world.sweep_contacts(polys, t_end, exclude=excl, radii=radii)
        if meant is not None:
            touched += self.world.sweep_contacts([p[:-2] for p in polys], t_end,
                                                 exclude=set(self.world.flowers) - {meant}, radii=radii[:-2])
        for fid in touched:
            self.events.append({"t": c.clock, "arm": c.arm.name, "event": "flower displaced", "flower": int(fid),
                                "state": c.sm.state.value})
        c.arm.q = np.asarray(q_to, float).copy()
        c.clock += dur

    def _note_contacts(self, c: _ArmCtx, polys: list[np.ndarray], radii: list[float], target: int | None) -> None:
        """Widen the tracks of the mapped flowers this motion passed within touching distance
        of (by the map's estimates; the target only against the links other than the tip rod
        and camera, which are meant to reach it)."""
        if self.cfg.contact_sigma_m <= 0:
            return
        trs = self.map.active()
        if not trs:
            return
        P = np.stack([t.position_world for t in trs])
        is_target = np.array([t.id == target for t in trs], bool)
        reach = self.cfg.flower_radius_m + self.cfg.contact_margin_m
        hit = np.zeros(len(trs), bool)
        for pts in polys:
            hit |= polyline_touches(pts, radii, P, reach, tip_free=is_target)
        for tr, h in zip(trs, hit):
            if h:
                self.map.disturb(tr.id, self.cfg.contact_sigma_m, float(np.radians(self.cfg.contact_sigma_deg)))
                self.events.append({"t": c.clock, "arm": c.arm.name, "event": "passed close to a mapped flower",
                                    "track": int(tr.id), "state": c.sm.state.value})

    # ----------------------------------------------------------------- targets
    def _assign(self, c: _ArmCtx):
        cands = []
        for tr in self.map.ready_unpollinated():
            if tr.id in self.claims or tr.id in c.unreachable or tr.attempts >= self.cfg.max_attempts_per_track:
                continue
            cands.append((np.linalg.norm(tr.position_world - c.arm.fk_tip()[:3, 3]), tr))
        for _, tr in sorted(cands, key=lambda x: x[0]):
            plan = self._plan(c.arm, tr, self.blocked.get(tr.id, ()))
            if plan is None:
                c.unreachable.add(tr.id)
                continue
            return tr, plan
        return None

    def _pending(self) -> bool:
        """Confirmed-or-tentative, unpollinated tracks some alive arm may still take."""
        alive = [c for c in self.ctx if not c.sm.finished]
        for tr in self.map.active():
            if tr.pollinated or tr.attempts >= self.cfg.max_attempts_per_track:
                continue
            if any(tr.id not in c.unreachable for c in alive):
                return True
        return False

    # ----------------------------------------------------------------- steps
    def _step_search(self, c: _ArmCtx) -> None:
        if c.views >= self.cfg.min_initial_views or len(self.ctx) > 1:
            got = self._assign(c)
            if got is not None:
                tr, (d, q_s) = got
                self.claims[tr.id] = c.arm.name
                c.target, c.approach_dir, c.standoff = tr.id, d, self.cfg.standoff_m
                c.replans = 0
                c.sm.on("target", c.clock)
                c.pending_q = q_s
                return
        progress_key = (len(self.map.confirmed()), len(self.map.ready_unpollinated()),
                        sum(t.pollinated for t in self.map.tracks.values()))
        if progress_key != self._n_confirmed_last:
            self.views_since_progress = 0
            self._n_confirmed_last = progress_key
        p = self.cfg.patience_views
        if self.views_since_progress >= p and not self._ready_left() and \
                (not self._pending_unready() or self.views_since_progress >= 4 * p):
            c.sm.on("finished", c.clock)
            return
        prop = self.search.propose(c.arm, self.map, self.coverage, self.world.camera, self.rng,
                                  path_cost=self._path_cost(c))
        if prop is None:
            # no reachable view this time: try again later; an arm that keeps failing stops
            c.no_view += 1
            c.clock += 0.5
            if c.no_view >= 8:
                self.events.append({"t": c.clock, "arm": c.arm.name, "event": "no reachable search view"})
                c.sm.on("finished", c.clock)
            return
        c.no_view = 0
        q, _ = prop
        self._move(c, q)
        self._measure(c)
        c.views += 1
        self.views_since_progress += 1
        c.sm.on("view", c.clock)

    def _pending_unready(self) -> bool:
        alive = [x for x in self.ctx if not x.sm.finished]
        for tr in self.map.confirmed():
            if tr.pollinated or tr.attempts >= self.cfg.max_attempts_per_track or tr.ready(self.map.config):
                continue
            if any(tr.id not in x.unreachable for x in alive):
                return True
        return False

    def _ready_left(self) -> bool:
        for tr in self.map.ready_unpollinated():
            if tr.id in self.claims or tr.attempts >= self.cfg.max_attempts_per_track:
                continue
            if any(tr.id not in x.unreachable for x in self.ctx if not x.sm.finished):
                return True
        return False

    def _release(self, c: _ArmCtx) -> None:
        if c.target is not None:
            self.claims.pop(c.target, None)
        c.target, c.live, c.lost, c.steps = None, None, 0, 0

    def _step_approach(self, c: _ArmCtx) -> None:
        self._move(c, c.pending_q, target=c.target)
        tr = self.map.tracks[c.target]
        c.live = tr.position_world
        mt = tr.majority_truth()
        truth = self.world.truth(c.clock)
        c.approach_err_mm = float(np.linalg.norm(truth[mt][0] - c.live) * 1000) if mt in truth else float("nan")
        c.steps = c.lost = 0
        c.vis_checked = False
        c.blind = False
        c.visible_fraction = float("nan")
        c.sm.on("reached", c.clock)

    def _step_servo(self, c: _ArmCtx) -> None:
        frame, pairs = self._measure(c)
        tr = self.map.tracks.get(c.target)
        # the live measurement of the target: nearest to the last live estimate; one without
        # depth is placed on its pixel's ray at the live estimate's depth (image-based step)
        T = frame.world_from_camera
        cam_from_world = np.linalg.inv(T)
        z_live = float((cam_from_world[:3, :3] @ c.live + cam_from_world[:3, 3])[2])
        Kinv = np.linalg.inv(frame.K)
        best, best_d, best_tid, best_m = None, self.cfg.servo_gate_m, None, None
        for m, tid in pairs:
            if bool(m.depth_valid):
                p = np.asarray(m.position_world, float)
            else:
                uv = np.asarray(m.center_px, float)
                p = T[:3, :3] @ (z_live * (Kinv @ np.array([uv[0], uv[1], 1.0]))) + T[:3, 3]
            dd = float(np.linalg.norm(p - c.live))
            if dd < best_d:
                best, best_d, best_tid, best_m = p, dd, tid, m
        c.steps += 1
        if self.debug:
            near = [float(np.linalg.norm(np.asarray(m.position_world) - c.live)) for m, _ in pairs]
            self.events.append({"t": c.clock, "arm": c.arm.name, "debug": "servo", "n": len(pairs),
                                "nearest_mm": (min(near) * 1000) if near else None, "standoff": c.standoff,
                                "dropped_depth": frame.dropped_depth})
        area = float(getattr(best_m, "area_px", float("nan")))
        if best is not None and not c.vis_checked and self.cfg.min_visible_fraction > 0 and np.isfinite(area) \
                and z_live > 0:
            c.vis_checked = True
            expected = np.pi * (frame.K[0, 0] * self.cfg.flower_radius_m / z_live) ** 2
            c.visible_fraction = area / expected
            # the camera should now see the flower's front; a close live view of its back means
            # the track's facing is flipped and the tip would come from behind (checked first:
            # a blind finish must not come from behind either)
            face = self._trusted_live_facing(best_m)
            if face is not None and self._seen_from_behind(best, face, T[:3, 3]):
                info = dict(self._facing_scores(c, tr, face), side_votes=None if tr is None else tr.side_votes)
                if not self._believe_back_view(tr):
                    self.events.append({"t": c.clock, "arm": c.arm.name, "track": c.target,
                                        "event": "close view shows the back: taken as reversed, the map's side kept",
                                        **info})
                    face = -face
                else:
                    self._failed_try(c, "target seen from behind", **info)
                    return
            if c.visible_fraction < self.cfg.min_visible_fraction:
                far = float(np.linalg.norm(best - c.live)) > self.cfg.blind_max_disagreement_m
                c.blind_refused = "not on this try" if not self._blind_allowed(c, tr) else \
                    "close view too far from the map" if far and self.cfg.blind_far_view == "refuse" else ""
                if not c.blind_refused and self._blind_finish(c, tr, "target occluded from the approach", face,
                                                              aim="map" if far else None):
                    return
                self._failed_try(c, "target occluded from the approach", visible_fraction=round(c.visible_fraction, 3),
                                 blind_refused=c.blind_refused)
                return
        if best is None:
            c.lost += 1
            if c.lost > self.cfg.servo_max_lost or c.steps > self.cfg.servo_max_steps:
                if self.cfg.blind_when_lost and self._blind_allowed(c, tr) and not self._believe_back_view(tr) and \
                        self._blind_finish(c, tr, "target lost from the approach", None, aim="map"):
                    return
                self._failed_try(c, "target lost", "lost")
            return
        if self.cfg.servo_live == "track" and best_tid == c.target and tr is not None:
            best = tr.position_world.copy()  # the filter's estimate, this frame's measurement fused in
        c.live = best
        c.lost = 0
        c.standoff *= (1.0 - self.cfg.servo_gain)
        contact = c.standoff < self.cfg.contact_m or c.steps >= self.cfg.servo_max_steps
        q = self._solve_goal(c, tr, self.cfg.press_m if contact else -c.standoff)
        if q is None:
            self._failed_try(c, "servo goal unreachable")
            return
        if contact and self._too_far_off_facing(c, tr):
            if not self._replan(c, tr):
                self._failed_try(c, "approach too far off the facing")
            return
        self._move(c, q, target=c.target)
        c.sm.on("contact" if contact else "step", c.clock)

    def _replan(self, c: _ArmCtx, tr) -> bool:
        """The contact would come too far off the track's (refined) facing: plan the approach
        again on that facing (:func:`plan_pollination`, the flower's blocked directions kept
        out); if one is feasible, back the tip out along its axis and go to APPROACH.
        At most ``max_replans_per_try`` per try; False: nothing done."""
        if tr is None or c.replans >= self.cfg.max_replans_per_try:
            return False
        plan = self._plan(c.arm, tr, self.blocked.get(c.target, ()))
        if plan is None:
            return False
        d, q_s = plan
        self._back_out(c)
        self.events.append({"t": c.clock, "arm": c.arm.name, "event": "approach replanned on the refined facing",
                            "track": c.target, "turn_deg": round(float(np.degrees(facing_angle(d, c.approach_dir))), 1)})
        c.replans += 1
        c.approach_dir, c.pending_q, c.standoff = d, q_s, self.cfg.standoff_m
        c.sm.on("replan", c.clock)
        return True

    def _solve_goal(self, c: _ArmCtx, tr, along_m: float) -> np.ndarray | None:
        """Joints with the tip at ``c.live + along_m · d`` pointing along d, d = the approach
        direction facing-corrected (:meth:`_facing_corrected`), or, when that turn is out of
        reach, the largest reachable part of it (``facing_correction_bisect`` bisection steps;
        the planned direction at worst); sets ``c.approach_dir`` to the d used. None: the
        planned direction is out of reach too (``c.approach_dir`` left at it)."""
        d_planned = c.approach_dir.copy()
        c.approach_dir = self._facing_corrected(d_planned, tr)

        def solve(d):
            return c.arm.solve_tip(c.live + along_m * d, d, q0=c.arm.q, max_candidates=1, keep_twist=True)

        q = solve(c.approach_dir)
        if q is None and not np.allclose(c.approach_dir, d_planned):
            d_half = c.approach_dir
            c.approach_dir = d_planned
            q = solve(c.approach_dir)
            # the largest reachable turn toward the halfway direction (bisection on the blend)
            lo, hi = 0.0, 1.0
            for _ in range(self.cfg.facing_correction_bisect if q is not None else 0):
                mid = 0.5 * (lo + hi)
                d = (1.0 - mid) * d_planned + mid * d_half
                d = d / np.linalg.norm(d)
                q_mid = solve(d)
                if q_mid is None:
                    hi = mid
                else:
                    lo, q, c.approach_dir = mid, q_mid, d
        return q

    def _facing_corrected(self, approach_dir: np.ndarray, tr) -> np.ndarray:
        """The approach direction chosen for reachability, turned halfway toward the track's
        refined −facing when they are within ``facing_correction_cone_deg`` (unit vector)."""
        if tr is None:
            return approach_dir / np.linalg.norm(approach_dir)
        d = -tr.facing_world
        if np.dot(d, approach_dir) < np.cos(np.radians(self.cfg.facing_correction_cone_deg)):
            return approach_dir / np.linalg.norm(approach_dir)
        v = approach_dir + d
        return v / np.linalg.norm(v)

    def _too_far_off_facing(self, c: _ArmCtx, tr) -> bool:
        """Would the tip meet the flower more than ``max_tip_off_facing_deg`` off the track's
        −facing (``c.approach_dir``, as :meth:`_solve_goal` left it)?"""
        lim = self.cfg.max_tip_off_facing_deg
        if lim <= 0 or tr is None:
            return False
        return bool(np.degrees(facing_angle(c.approach_dir, -np.asarray(tr.facing_world, float))) > lim)

    def _blind_allowed(self, c: _ArmCtx, tr) -> bool:
        w = self.cfg.blind_when
        if w == "first" or (w == "second" and self.failed_tries.get(c.target, 0) >= 1):
            return True
        return self._last_try(c, tr)

    def _last_try(self, c: _ArmCtx, tr) -> bool:
        """Would failing this try end the attempts at the flower (for this arm)?"""
        if tr is None or self.failed_tries.get(c.target, 0) + 1 >= self.cfg.max_tries_per_track:
            return True
        blocked = list(self.blocked.get(c.target, ())) + [np.asarray(c.approach_dir, float)]
        return self._plan(c.arm, tr, blocked) is None

    def _plan(self, arm: Arm, tr, blocked) -> tuple[np.ndarray, np.ndarray] | None:
        """:func:`plan_pollination` on the track's estimate with this Commander's settings."""
        return plan_pollination(arm, tr.position_world, tr.facing_world, self.cfg.standoff_m,
                                self.cfg.approach_tilts_deg, blocked, self.cfg.blocked_cone_deg,
                                fallback_tilts_deg=self.cfg.approach_fallback_tilts_deg, **self._visibility_kw(tr))

    def _visibility_kw(self, tr) -> dict:
        """plan_pollination's visibility ordering from the track's views (approach_by_visibility)."""
        if not self.cfg.approach_by_visibility or self.cfg.min_visible_fraction <= 0 \
                or not hasattr(tr, "visibility_toward"):
            return {}
        return {"visibility": tr.visibility_toward, "min_visible": self.cfg.min_visible_fraction}

    def _blind_finish(self, c: _ArmCtx, tr, why: str, live_facing: np.ndarray | None = None,
                      aim: str | None = None) -> bool:
        """The close view does not show the target well enough to steer on, but the map knows
        it within ``blind_max_sigma_p_m``: move the tip straight to the map's estimate
        (``blind_aim``: with this close view fused in, or the one the approach aimed at) along
        the approach direction, facing-corrected. Returns False (nothing done) when the map is not that sure, when the
        close view's facing (``live_facing``, if any) disagrees with the map's by more than
        ``blind_max_facing_disagreement_deg``, or when the goal is out of reach."""
        lim = self.cfg.blind_max_sigma_p_m
        if lim <= 0 or tr is None or tr.sigma_p_m > lim or c.live is None:
            c.blind_refused = "map not sure enough"
            return False
        if live_facing is not None and not (c.visible_fraction < self.cfg.blind_facing_min_visible):
            if np.degrees(facing_angle(live_facing, tr.facing_world)) > self.cfg.blind_max_facing_disagreement_deg:
                c.blind_refused = "close view's facing disagrees"
                return False
        clean = getattr(tr, "clean", None)
        live0 = c.live
        if self.cfg.blind_use_clean and clean is not None and clean.sigma_m <= lim:
            c.live = clean.x.copy()   # the estimate from the views that showed the whole flower
        elif (aim or self.cfg.blind_aim) == "fused":
            c.live = tr.position_world.copy()   # the close view fused in
        q = self._solve_goal(c, tr, self.cfg.press_m)
        if q is None or self._too_far_off_facing(c, tr):
            c.live = live0
            c.blind_refused = "goal out of reach" if q is None else "too far off the facing"
            return False
        c.blind = True
        self.events.append({"t": c.clock, "arm": c.arm.name, "event": why + ": blind finish on the map estimate",
                            "track": c.target, "sigma_p_mm": round(tr.sigma_p_m * 1000, 2),
                            "visible_fraction": round(float(c.visible_fraction), 3)})
        self._move(c, q, target=c.target)
        c.sm.on("contact", c.clock)
        return True

    def _trusted_live_facing(self, m) -> np.ndarray | None:
        """The live measurement's facing (world), or None when it is not evidence about front
        or back: with ``front_needs_depth_facing``, a facing from the appearance network alone
        (``facing_from_depth`` False: typically the sliver a leaf leaves of the flower)."""
        if self.cfg.front_needs_depth_facing and getattr(m, "facing_from_depth", None) is False:
            return None
        return np.asarray(m.R_world_flower, float)[:, 2]

    def _believe_back_view(self, tr) -> bool:
        """Is a close view of the target's back evidence that the track's side is wrong? Not
        when the track's own views agree on its side by ``front_trust_track_votes`` or more."""
        votes = None if tr is None else tr.side_votes
        return not (self.cfg.front_trust_track_votes > 0 and votes is not None
                    and votes >= self.cfg.front_trust_track_votes)

    def _seen_from_behind(self, p_live: np.ndarray, live_facing: np.ndarray, camera_world: np.ndarray) -> bool:
        """Does the close view show the target's back (its facing points away from the camera)?
        Always False with ``check_front`` off."""
        to_cam = np.asarray(camera_world, float) - np.asarray(p_live, float)
        return bool(self.cfg.check_front and float(live_facing @ to_cam) < -0.3 * float(np.linalg.norm(to_cam)))

    def _facing_scores(self, c: _ArmCtx, tr, live_facing: np.ndarray) -> dict:
        """Simulation scoring only (never read by the Commander): the live measurement's and the
        track's facing errors against the true flower, degrees."""
        if tr is None:
            return {}
        mt = tr.majority_truth()
        truth = self.world.truth(c.clock)
        if mt not in truth:
            return {}
        z = truth[mt][1][:, 2]
        return {"live_facing_err_deg": round(float(np.degrees(facing_angle(live_facing, z))), 1),
                "track_facing_err_deg": round(float(np.degrees(facing_angle(tr.facing_world, z))), 1)}

    def _failed_try(self, c: _ArmCtx, event: str, transition: str = "unreachable", **info) -> None:
        """This try at the target failed (logged): its approach direction is blocked for the
        flower, the arm retreats; after ``max_tries_per_track`` failed tries (any arms) the
        flower is given up by every arm."""
        tid = c.target
        self.blocked.setdefault(tid, []).append(np.asarray(c.approach_dir, float).copy())
        n = self.failed_tries[tid] = self.failed_tries.get(tid, 0) + 1
        given_up = n >= self.cfg.max_tries_per_track
        self.events.append({"t": c.clock, "arm": c.arm.name, "event": event, "track": tid, "try": n,
                            "given_up": given_up, **info})
        if given_up:
            for x in self.ctx:
                x.unreachable.add(tid)
        c.sm.on(transition, c.clock)

    def _step_rub(self, c: _ArmCtx) -> None:
        t = c.clock
        tip = c.arm.fk_tip()
        crit = self.cfg.criteria
        truth = self.world.truth(t)
        ids = list(truth)
        P = np.stack([truth[i][0] for i in ids])
        dists = np.linalg.norm(P - tip[:3, 3], axis=1)
        k = int(np.argmin(dists))
        fid = ids[k] if dists[k] < 0.02 else -1
        if fid >= 0:
            ang = float(np.degrees(np.arccos(np.clip(np.dot(tip[:3, 2], -truth[fid][1][:, 2]), -1, 1))))
        else:
            ang = float("nan")
        ok = fid >= 0 and dists[k] <= crit.pos_tol_m and ang <= crit.angle_tol_deg
        tr = self.map.tracks[c.target]
        mt = tr.majority_truth()
        err_mt = float(np.linalg.norm(truth[mt][0] - tip[:3, 3]) * 1000) if mt in truth else float("nan")
        tr.attempts += 1
        off_facing = float(np.degrees(facing_angle(tip[:3, 2], -tr.facing_world)))
        self.attempts.append({"t": t, "arm": c.arm.name, "tip_vs_track_facing_deg": round(off_facing, 1), "track": int(c.target), "flower": int(fid),
                              "majority_truth": tr.majority_truth(), "success": bool(ok),
                              "tip_error_mm": float(dists[k] * 1000), "angle_error_deg": ang,
                              "servo_steps": c.steps, "tip_to_majority_mm": err_mt,
                              "visible_fraction": round(float(c.visible_fraction), 3),
                              "approach_track_err_mm": round(c.approach_err_mm, 2),
                              "track_facing_err_deg": float(np.degrees(np.arccos(np.clip(
                                  tr.facing_world @ truth[mt][1][:, 2], -1, 1)))) if mt in truth else float("nan"),
                              "failed_tries_before": self.failed_tries.get(c.target, 0),
                              "blind": bool(c.blind),
                              # perception vs control: the live estimate steered to, against the true centre
                              "live_err_mm": float(np.linalg.norm(P[k] - c.live) * 1000) if c.live is not None else float("nan"),
                              "track_err_mm": float(np.linalg.norm(truth[mt][0] - tr.position_world) * 1000) if mt in truth else float("nan"),
                              "clean_err_mm": float(np.linalg.norm(truth[mt][0] - tr.clean.x) * 1000)
                              if mt in truth and tr.clean is not None else float("nan"),
                              "clean_sigma_mm": float(tr.clean.sigma_m * 1000) if tr.clean is not None else float("nan"),
                              "sigma_p_mm": float(tr.sigma_p_m * 1000)})
        self.map.mark_pollinated(c.target)
        c.clock += c.arm.timing.rub_s
        c.sm.on("rubbed", c.clock)

    def _back_out(self, c: _ArmCtx) -> None:
        """Move the tip ``standoff_m`` back along its own axis (when reachable)."""
        tip = c.arm.fk_tip()
        back = tip[:3, 3] - self.cfg.standoff_m * tip[:3, 2]
        q = c.arm.solve_tip(back, tip[:3, 2], q0=c.arm.q, max_candidates=1, keep_twist=True)
        if q is not None:
            self._move(c, q, target=c.target)

    def _step_retreat(self, c: _ArmCtx) -> None:
        self._back_out(c)
        self._release(c)
        c.sm.on("retreated", c.clock)

    # ----------------------------------------------------------------- run
    def run(self, progress: Callable[[str], None] | None = None) -> dict:
        t_wall = time.perf_counter()
        f = self.cfg.faults
        while True:
            alive = [c for c in self.ctx if not c.sm.finished]
            if not alive:
                break
            c = min(alive, key=lambda x: x.clock)
            if f.fail_arm is not None and c.arm.name == f.fail_arm and c.clock >= f.fail_at_s and not c.arm.failed:
                c.arm.failed, c.arm.fail_reason = True, f"injected fault at t={c.clock:.1f} s"
                self.events.append({"t": c.clock, "arm": c.arm.name, "fault": "arm failed", "state": c.sm.state.value})
                self._release(c)
                c.sm.on("fault", c.clock)
                continue
            if c.clock >= self.cfg.time_budget_s or self.n_frames >= self.cfg.max_frames:
                self._release(c)
                c.sm.on("timeout", c.clock)
                continue
            s = c.sm.state
            if s == State.SEARCH:
                self._step_search(c)
            elif s == State.APPROACH:
                self._step_approach(c)
            elif s == State.SERVO:
                self._step_servo(c)
            elif s == State.RUB:
                self._step_rub(c)
            elif s == State.RETREAT:
                self._step_retreat(c)
            if progress is not None and s != c.sm.state:
                progress(f"t={c.clock:6.1f}s {c.arm.name}: {s.value} -> {c.sm.state.value}")
        return self.summary(time.perf_counter() - t_wall)

    def summary(self, wall_s: float) -> dict:
        return {"attempts": self.attempts, "events": self.events, "frames": self.n_frames,
                "renders": self.world.n_renders, "render_s": self.world.render_s, "wall_s": wall_s,
                "makespan_s": max(c.clock for c in self.ctx),
                "arms": [{"name": c.arm.name, "state": c.sm.state.value, "clock_s": c.clock, "views": c.views,
                          "failed": c.arm.failed, "fail_reason": c.arm.fail_reason} for c in self.ctx],
                "map": {"tracks": len(self.map.tracks), "confirmed": len(self.map.confirmed()),
                        "pollinated": sum(t.pollinated for t in self.map.tracks.values())},
                "displacements": len(self.world.displacement_events),
                "coverage_seen": self.coverage.fraction_seen}


def reachable_flowers(world: SimWorld, arms: list[Arm], cfg: CommanderConfig) -> dict[int, list[str]]:
    """Ground truth: flower id -> arms that can pollinate it (true pose, same planner)."""
    out: dict[int, list[str]] = {}
    for fid in world.flowers:
        c, R = world.flower_pose(fid, 0.0)
        for a in arms:
            q_keep = a.q.copy()
            ok = plan_pollination(a, c, R[:, 2], cfg.standoff_m, cfg.approach_tilts_deg,
                                  fallback_tilts_deg=cfg.approach_fallback_tilts_deg) is not None
            a.q = q_keep
            if ok:
                out.setdefault(fid, []).append(a.name)
    return out
