"""The Commander: closed-loop pollination in simulation (one or several arms, one map).

Conventions (docs/conventions.md): metres, seconds (simulated robot time), world z up.

Loop (discrete events): the arm with the earliest clock acts next; every action (move,
capture + estimate, rub) advances that arm's clock by the arm's time model, so several arms
work in parallel on one map. Per arm (see :mod:`.states`), each state's decisions are the
policies of :mod:`.policies` (settings: :mod:`.config`):

- SEARCH: if a *ready* (confirmed, certain) unpollinated flower is reachable and claimed by
  no other arm, claim it → APPROACH; else move to the next search view, capture, estimate,
  update the map.
- APPROACH (rough localisation): tip to ``approach.standoff_m`` short of the map's estimate,
  along −facing (tilted when the arm needs it, ordered by what the map's views saw).
- SERVO: each step captures a frame, takes the live measurement nearest the target (the
  global estimate is not used for position), moves the tip a fraction ``servo.gain`` of the
  remaining standoff closer, and below ``servo.contact_m`` goes to contact. The first close
  view is checked: its back shown fails the try; a target hidden by a leaf is finished blind
  on the map's estimate when the map is sure (:mod:`.policies.blind`), else the try fails.
- RUB: a small rub at the contact; the attempt is scored against the TRUE flower at that
  instant (:mod:`.scoring`); the flower is marked pollinated in the map → RETREAT.
- RETREAT: back out along the tip axis, release the claim → SEARCH.

A failed try blocks its approach direction for the flower; the next try comes from another.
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

from ..geometry.rotations import angle_between_vectors_rad
from ..refine.map import FlowerMap, MapConfig
from ..refine.simulated import OracleNoisyEstimator, OracleNoiseConfig
from ..robots.arm import Arm
from ..robots.world import SimWorld
from .config import (ApproachConfig, BlindFinishConfig, CommanderConfig, ContactConfig, FaultConfig,  # noqa: F401
                     SearchConfig, ServoConfig, SuccessCriteria)
from .motion import arm_polyline, plan_motion, via_configurations
from .planning import (approach_directions, back_out_goal, order_by_visibility, plan_for_track,  # noqa: F401
                       plan_pollination, reachable_flowers)
from .policies import search as search_policy
from .policies.approach import TryLedger, choose_target
from .policies.blind import plan_blind_finish
from .policies.contact import passed_close
from .policies.servo import first_view, first_view_checked, lost_for_good, nearest_live, servo_step, steer_to
from .scoring import facing_scores, score_attempt
from .search import CoverageGrid, make_search
from .states import ArmStateMachine, State


def commander_map_config() -> MapConfig:
    """The Commander's map: one facing filter over all views (``depth_facing_min_updates=0``).
    The depth-only facing filter that ``flope estimate``'s sweeps gain from (held-out sweep:
    facing error 7.8° -> 2.5° mean) did not help the closed loop: UR5 runs of seeds 0 and 1,
    success 100 % -> 94.4 % (one occluded flower finished blind 5 mm off)."""
    return MapConfig(depth_facing_min_updates=0)


@dataclass
class ArmCtx:
    """One arm's state in the loop."""

    arm: Arm
    sm: ArmStateMachine
    clock: float = 0.0                       # this arm's simulated time, s
    target: int | None = None                # claimed track id
    approach_dir: np.ndarray | None = None   # approach direction (tip travel, unit, world)
    standoff: float = 0.0                    # remaining standoff to the live estimate, m
    live: np.ndarray | None = None           # live estimate of the target's centre, world, m
    lost: int = 0                            # servo frames in a row without the target
    steps: int = 0                           # servo steps this try
    views: int = 0                           # search views taken
    unreachable: set = field(default_factory=set)   # track ids this arm does not try (again)
    pending_q: np.ndarray | None = None      # joints of the planned standoff pose
    no_view: int = 0                         # search proposals in a row with no reachable view
    replans: int = 0                         # re-approaches this try
    vis_checked: bool = False                # the first close view's checks are done
    blind: bool = False                      # this try finishes blind
    visible_fraction: float = float("nan")   # share of the flower the first close view showed
    approach_err_mm: float = float("nan")    # simulation scoring only: map estimate at the approach vs truth, mm


class Commander:
    def __init__(self, world: SimWorld, arms: list[Arm], config: CommanderConfig | None = None,
                 source: Callable | None = None, fmap: FlowerMap | None = None, seed: int = 0,
                 log: "RunLog | None" = None):
        self.world = world
        self.cfg = config or CommanderConfig()
        self.cfg.validate()
        self.rng = np.random.default_rng(seed)
        self.source = source if source is not None else OracleNoisyEstimator(OracleNoiseConfig(), seed=seed)
        self.map = fmap or FlowerMap(commander_map_config())
        self.ctx = [ArmCtx(a, ArmStateMachine(a.name)) for a in arms]
        lo, hi = world.scene.bounds(plant_only=True)
        lo = np.maximum(lo, [-0.45, -0.45, 0.25])  # the foliage above the pot
        self.search = make_search(self.cfg.search.strategy, lo, hi)
        self.coverage = CoverageGrid(lo, hi)
        self.claims: dict[int, str] = {}
        self.attempts: list[dict] = []
        self.events: list[dict] = []
        self.n_frames = 0
        self.views_since_progress = 0
        self.log = log
        self.tries = TryLedger(self.cfg.approach.max_tries_per_track)
        self._progress_last = (0, 0, 0)

    # ----------------------------------------------------------------- measuring
    def _measure(self, c: ArmCtx):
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
        pairs = dict(self.map.update(ms, t, frame.camera, frame.world_from_camera, frame.depth))
        self.coverage.observe(frame.camera, frame.world_from_camera, frame.depth)
        if self.log is not None:
            self.log.frame(frame, ms, self.map, c.arm)
        return frame, [(m, pairs.get(i)) for i, m in enumerate(ms)]

    # ----------------------------------------------------------------- motion
    def _mapped_flowers(self, target: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 3) of the flowers the map knows (every active track, pollinated ones
        too) and a (K,) mask of the one the tip may touch (the target)."""
        trs = self.map.active()
        if not trs:
            return np.zeros((0, 3)), np.zeros(0, bool)
        return (np.stack([t.position_world for t in trs]),
                np.array([t.id == target for t in trs], bool))

    def _move(self, c: ArmCtx, q_to: np.ndarray, target: int | None = None) -> None:
        """Move to ``q_to`` along a path that keeps off the mapped flowers (:mod:`.motion`)."""
        P, free = self._mapped_flowers(target)
        path, n_hit = plan_motion(c.arm, c.arm.q, q_to, P, self.cfg.motion, tip_free=free)
        if n_hit:
            self.events.append({"t": c.clock, "arm": c.arm.name, "event": "no clear path",
                                "mapped_flowers_in_the_way": n_hit, "state": c.sm.state.value})
        for q in path:
            self._move_segment(c, q, target)

    def _path_cost(self, c: ArmCtx):
        """For the search: q -> mapped flowers the best path from here to q would touch."""
        if not self.cfg.motion.enabled:
            return None
        P, free = self._mapped_flowers(None)
        if len(P) == 0:
            return None
        q0 = c.arm.q.copy()
        vias = via_configurations(c.arm, q0, self.cfg.motion)
        return lambda q: plan_motion(c.arm, q0, q, P, self.cfg.motion, tip_free=free, vias=vias)[1]

    def _move_segment(self, c: ArmCtx, q_to: np.ndarray, target: int | None = None) -> None:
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

    def _note_contacts(self, c: ArmCtx, polys: list[np.ndarray], radii: list[float], target: int | None) -> None:
        """Widen the tracks of the mapped flowers this motion passed within touching distance of
        (:func:`~.policies.contact.passed_close`, on the map's estimates)."""
        cc: ContactConfig = self.cfg.contact
        if cc.sigma_m <= 0:
            return
        trs = self.map.active()
        if not trs:
            return
        P = np.stack([t.position_world for t in trs])
        is_target = np.array([t.id == target for t in trs], bool)
        hit = passed_close(P, is_target, polys, radii, self.cfg.flower_radius_m + cc.margin_m)
        for tr, h in zip(trs, hit):
            if h:
                self.map.disturb(tr.id, cc.sigma_m, float(np.radians(cc.sigma_deg)))
                self.events.append({"t": c.clock, "arm": c.arm.name, "event": "passed close to a mapped flower",
                                    "track": int(tr.id), "state": c.sm.state.value})

    # ----------------------------------------------------------------- bookkeeping
    def _alive_unreachable(self) -> list[set]:
        return [x.unreachable for x in self.ctx if not x.sm.finished]

    def _release(self, c: ArmCtx) -> None:
        if c.target is not None:
            self.claims.pop(c.target, None)
        c.target, c.live, c.lost, c.steps = None, None, 0, 0

    def _failed_try(self, c: ArmCtx, event: str, transition: str = "unreachable", **info) -> None:
        """This try at the target failed (logged): its approach direction is blocked for the
        flower (:class:`~.policies.approach.TryLedger`), the arm retreats; a flower given up
        is unreachable for every arm."""
        tid = c.target
        n, given_up = self.tries.fail(tid, c.approach_dir)
        self.events.append({"t": c.clock, "arm": c.arm.name, "event": event, "track": tid, "try": n,
                            "given_up": given_up, **info})
        if given_up:
            for x in self.ctx:
                x.unreachable.add(tid)
        c.sm.on(transition, c.clock)

    def _back_out(self, c: ArmCtx) -> None:
        """Move the tip ``approach.standoff_m`` back along its own axis (when reachable)."""
        q = back_out_goal(c.arm, self.cfg.approach.standoff_m)
        if q is not None:
            self._move(c, q, target=c.target)

    # ----------------------------------------------------------------- states
    def _step_search(self, c: ArmCtx) -> None:
        cfg = self.cfg
        if c.views >= cfg.search.min_initial_views or len(self.ctx) > 1:
            got, unplannable = choose_target(c.arm, self.map.ready_unpollinated(), self.claims, c.unreachable,
                                             self.tries.blocked, cfg)
            c.unreachable.update(unplannable)
            if got is not None:
                self.claims[got.track.id] = c.arm.name
                c.target, c.approach_dir, c.standoff = got.track.id, got.direction, cfg.approach.standoff_m
                c.replans = 0
                c.sm.on("target", c.clock)
                c.pending_q = got.q_standoff
                return
        key = search_policy.progress_key(self.map)
        if key != self._progress_last:
            self.views_since_progress = 0
            self._progress_last = key
        max_att = cfg.approach.max_attempts_per_track
        if search_policy.search_finished(
                self.views_since_progress, cfg.search.patience_views,
                lambda: search_policy.ready_left(self.map.ready_unpollinated(), self.claims, max_att,
                                                 self._alive_unreachable()),
                lambda: search_policy.pending_unready(self.map.confirmed(), self.map.config, max_att,
                                                      self._alive_unreachable())):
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

    def _step_approach(self, c: ArmCtx) -> None:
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

    def _step_servo(self, c: ArmCtx) -> None:
        cfg = self.cfg
        frame, pairs = self._measure(c)
        tr = self.map.tracks.get(c.target)
        match, z_live = nearest_live(pairs, c.live, frame.world_from_camera, frame.K, cfg.servo.gate_m)
        c.steps += 1
        if first_view_checked(match, c.vis_checked, z_live, cfg.servo) and self._check_first_view(
                c, tr, match, frame, z_live):
            return
        if match is None:
            c.lost += 1
            if lost_for_good(c.lost, c.steps, cfg.servo):
                self._failed_try(c, "target lost", "lost")
            return
        c.live = steer_to(match, tr, c.target, cfg.servo)
        c.lost = 0
        step = servo_step(c.arm, c.live, c.approach_dir, c.standoff, c.steps, tr, cfg.servo)
        c.standoff, c.approach_dir = step.standoff_m, step.direction
        if step.q is None:
            self._failed_try(c, "servo goal unreachable")
            return
        if step.off_facing:
            if not self._replan(c, tr):
                self._failed_try(c, "approach too far off the facing")
            return
        self._move(c, step.q, target=c.target)
        c.sm.on("contact" if step.contact else "step", c.clock)

    def _check_first_view(self, c: ArmCtx, tr, match, frame, z_live: float) -> bool:
        """The first close view's checks (:func:`~.policies.servo.first_view`); True when they
        ended the servo step (a failed try or a blind finish)."""
        T = frame.world_from_camera
        c.vis_checked = True
        fv = first_view(match, c.live, None if tr is None else tr.side_votes, T[:3, 3], frame.K[0, 0], z_live,
                        self.cfg)
        c.visible_fraction = fv.visible_fraction
        if fv.back:
            face = -fv.facing if fv.back == "reversed" else fv.facing    # as measured
            info = dict(facing_scores(self.world.truth(c.clock), tr, face),
                        side_votes=None if tr is None else tr.side_votes)
            if fv.back == "fail":
                self._failed_try(c, "target seen from behind", **info)
                return True
            self.events.append({"t": c.clock, "arm": c.arm.name, "track": c.target,
                                "event": "close view shows the back: taken as reversed, the map's side kept", **info})
        if not fv.occluded:
            return False
        why = "target occluded from the approach"
        plan = plan_blind_finish(c.arm, tr, c.live, c.approach_dir, fv.facing, c.visible_fraction, self.cfg,
                                 aim="map" if fv.far else None)
        c.approach_dir = plan.direction
        if plan.q is None:
            self._failed_try(c, why, visible_fraction=round(c.visible_fraction, 3), blind_refused=plan.refused)
            return True
        c.live, c.blind = plan.live, True
        self.events.append({"t": c.clock, "arm": c.arm.name, "event": why + ": blind finish on the map estimate",
                            "track": c.target, "sigma_p_mm": round(tr.sigma_p_m * 1000, 2),
                            "visible_fraction": round(float(c.visible_fraction), 3)})
        self._move(c, plan.q, target=c.target)
        c.sm.on("contact", c.clock)
        return True

    def _replan(self, c: ArmCtx, tr) -> bool:
        """The contact would come too far off the track's (refined) facing: plan the approach
        again on that facing (the flower's blocked directions kept out); if one is feasible,
        back the tip out along its axis and go to APPROACH. At most
        ``approach.max_replans_per_try`` per try; False: nothing done."""
        if tr is None or c.replans >= self.cfg.approach.max_replans_per_try:
            return False
        plan = plan_for_track(c.arm, tr, self.tries.blocked.get(c.target, ()), self.cfg)
        if plan is None:
            return False
        d, q_s = plan
        self._back_out(c)
        self.events.append({"t": c.clock, "arm": c.arm.name, "event": "approach replanned on the refined facing",
                            "track": c.target, "turn_deg": round(float(np.degrees(angle_between_vectors_rad(d, c.approach_dir))), 1)})
        c.replans += 1
        c.approach_dir, c.pending_q, c.standoff = d, q_s, self.cfg.approach.standoff_m
        c.sm.on("replan", c.clock)
        return True

    def _step_rub(self, c: ArmCtx) -> None:
        tr = self.map.tracks[c.target]
        rec = score_attempt(c.arm.fk_tip(), self.world.truth(c.clock), tr, self.cfg.criteria, t=c.clock,
                            arm=c.arm.name, track=c.target, servo_steps=c.steps,
                            visible_fraction=c.visible_fraction, approach_err_mm=c.approach_err_mm,
                            failed_tries_before=self.tries.failed.get(c.target, 0), blind=c.blind, live=c.live)
        tr.attempts += 1
        self.attempts.append(rec)
        self.map.mark_pollinated(c.target)
        c.clock += c.arm.timing.rub_s
        c.sm.on("rubbed", c.clock)

    def _step_retreat(self, c: ArmCtx) -> None:
        self._back_out(c)
        self._release(c)
        c.sm.on("retreated", c.clock)

    # ----------------------------------------------------------------- run
    def run(self, progress: Callable[[str], None] | None = None) -> dict:
        t_wall = time.perf_counter()
        f = self.cfg.faults
        steps = {State.SEARCH: self._step_search, State.APPROACH: self._step_approach, State.SERVO: self._step_servo,
                 State.RUB: self._step_rub, State.RETREAT: self._step_retreat}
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
            steps[s](c)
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
