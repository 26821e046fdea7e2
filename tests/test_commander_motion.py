"""The Commander keeps its arm off the flowers it has mapped, and a failed approach is retried
from another direction before the flower is given up."""

import numpy as np
import pytest

from flope.commander.motion import MotionConfig, arm_polyline, path_hits, plan_motion, segment_point_distances
from flope.commander.run import approach_directions, plan_pollination
from flope.robots import make_robot


@pytest.fixture(scope="module")
def ur5():
    return make_robot("ur5")[0]


def test_segment_point_distances_against_hand_computed():
    a = np.array([[0.0, 0, 0], [0, 0, 0]])
    b = np.array([[1.0, 0, 0], [0, 0, 1]])
    p = np.array([[0.5, 0.2, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    D = segment_point_distances(a, b, p)
    np.testing.assert_allclose(D[0], [0.2, 1.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(D[1], [np.hypot(0.5, 0.2), 2.0, 0.0], atol=1e-12)


def _a_move(arm):
    q0 = arm.q_home.copy()
    T = arm.fk_tip(q0)
    q1 = arm.solve_tip(T[:3, 3] + np.array([0.0, 0.25, -0.15]), T[:3, 2], q0=q0, max_candidates=1)
    assert q1 is not None
    return q0, q1


def _servo_frame(arm):
    """The arm's tip pose now, a goal 5 cm ahead along its axis, and a unit vector across it."""
    tip = arm.fk_tip()
    side = np.cross(tip[:3, 2], [0.0, 0.0, 1.0])
    return tip, tip[:3, 3] + 0.05 * tip[:3, 2], side / np.linalg.norm(side)


def _servo_ctx(arm, tip, live):
    """An arm context in SERVO on target 3, its live estimate ``live``, approaching along the tip axis."""
    from flope.commander.run import _ArmCtx
    from flope.commander.states import ArmStateMachine, State

    c = _ArmCtx(arm=arm, sm=ArmStateMachine("ur5"))
    c.sm.state, c.target, c.live, c.approach_dir = State.SERVO, 3, np.array(live, float), tip[:3, 2].copy()
    return c


def test_a_flower_on_the_direct_line_is_detoured(ur5):
    q0, q1 = _a_move(ur5)
    mid = 0.5 * (q0 + q1)
    pts, _ = arm_polyline(ur5, mid)
    flower = pts[-2][None]          # where the tip passes half way: a mapped flower there
    cfg = MotionConfig()
    assert path_hits(ur5, [q0, q1], flower, cfg) == {0}
    path, n_hit = plan_motion(ur5, q0, q1, flower, cfg)
    assert n_hit == 0 and len(path) >= 2            # via point(s), then the goal
    np.testing.assert_allclose(path[-1], q1)
    assert path_hits(ur5, [q0, *path], flower, cfg) == set()


def test_clear_line_and_no_map_go_direct(ur5):
    q0, q1 = _a_move(ur5)
    far = np.array([[5.0, 5.0, 5.0]])
    assert plan_motion(ur5, q0, q1, far)[0][0] is q1 or np.allclose(plan_motion(ur5, q0, q1, far)[0][0], q1)
    assert len(plan_motion(ur5, q0, q1, far)[0]) == 1
    assert len(plan_motion(ur5, q0, q1, np.zeros((0, 3)))[0]) == 1
    # the flower being approached may touch the tip rod: it is not an obstacle to the tip
    T1 = ur5.fk_tip(q1)
    target = T1[:3, 3][None]
    assert path_hits(ur5, [q0, q1], target, MotionConfig(), tip_free=np.array([True])) == set()
    assert path_hits(ur5, [q0, q1], target, MotionConfig()) == {0}


def test_blocked_directions_are_not_tried_again(ur5):
    facing = np.array([1.0, 0.0, 0.0])
    all_dirs = approach_directions(facing, (0.0, 12.0, 24.0))
    assert len(all_dirs) == 13
    blocked = [all_dirs[0]]
    rest = approach_directions(facing, (0.0, 12.0, 24.0), blocked, blocked_cone_deg=15.0)
    assert len(rest) == 6                                   # only the 24° ring is left
    assert all(np.degrees(np.arccos(np.clip(d @ blocked[0], -1, 1))) > 15.0 for d in rest)
    # a flower in front of the UR5: the plan avoids the blocked head-on direction
    position = ur5.fk_tip(ur5.q_home)[:3, 3] + np.array([-0.1, 0.0, 0.0])
    d0, _ = plan_pollination(ur5, position, facing, 0.06, (0.0, 12.0, 24.0))
    d1, _ = plan_pollination(ur5, position, facing, 0.06, (0.0, 12.0, 24.0), blocked=[d0])
    assert np.degrees(np.arccos(np.clip(d0 @ d1, -1, 1))) > 15.0


def test_failed_tries_then_given_up(tmp_path):
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig, _ArmCtx
    from flope.commander.states import ArmStateMachine, State

    com = Commander.__new__(Commander)          # the bookkeeping only: no world needed
    com.cfg = CommanderConfig(max_tries_per_track=3)
    com.events, com.blocked, com.failed_tries = [], {}, {}
    arm = SimpleNamespace(name="ur5")
    c = _ArmCtx(arm=arm, sm=ArmStateMachine("ur5"))
    com.ctx = [c]
    for k in range(3):
        c.sm.state, c.target, c.approach_dir = State.SERVO, 7, np.array([0.0, 0.0, float(k + 1)])
        com._failed_try(c, "target occluded from the approach")
        assert c.sm.state == State.RETREAT
        assert (7 in c.unreachable) == (k == 2)
    assert len(com.blocked[7]) == 3 and com.failed_tries[7] == 3
    assert [e["given_up"] for e in com.events] == [False, False, True]


def test_blind_finish_only_when_the_map_is_sure(ur5):
    """A target the close view does not show is finished on the map's estimate when the map
    knows it within blind_max_sigma_p_m; otherwise nothing moves (the caller fails the try)."""
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig
    from flope.commander.states import State

    com = Commander.__new__(Commander)
    com.cfg = CommanderConfig(blind_max_sigma_p_m=0.0025)
    com.events = []
    moved = []

    def move(c, q, target=None):  # the world's physics step is not what this test is about
        moved.append(q)
        c.arm.q = q

    com._move = move
    q_home = ur5.q.copy()
    tip, goal, side = _servo_frame(ur5)
    face = -tip[:3, 2]
    tilted = np.cos(np.radians(60)) * face + np.sin(np.radians(60)) * side   # the close view disagrees by 60°
    for sigma, live, expect in ((0.005, None, False), (0.002, tilted, False), (0.002, face, True)):
        ur5.q = q_home.copy()
        c = _servo_ctx(ur5, tip, goal)
        tr = SimpleNamespace(sigma_p_m=sigma, facing_world=-tip[:3, 2], position_world=goal.copy())
        assert com._blind_finish(c, tr, "target occluded from the approach", live) is expect
        assert c.blind is expect
        if expect:
            assert c.sm.state == State.RUB
            t = ur5.fk_tip()
            assert np.linalg.norm(t[:3, 3] - (goal + com.cfg.press_m * tip[:3, 2])) < 1e-3
            assert "blind finish" in com.events[-1]["event"]
        else:
            assert c.sm.state == State.SERVO and not moved
    ur5.q = q_home


def test_blind_finish_waits_for_a_second_try_when_another_direction_is_left(ur5):
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig, _ArmCtx
    from flope.commander.states import ArmStateMachine

    tip = ur5.fk_tip()
    goal = tip[:3, 3] + 0.08 * tip[:3, 2]
    tr = SimpleNamespace(position_world=goal, facing_world=-tip[:3, 2], sigma_p_m=0.001)
    c = _ArmCtx(arm=ur5, sm=ArmStateMachine("ur5"))
    c.target, c.approach_dir = 5, tip[:3, 2].copy()
    com = Commander.__new__(Commander)
    com.blocked, com.failed_tries = {}, {}
    com.cfg = CommanderConfig(blind_when="second")
    assert not com._last_try(c, tr)                  # tilted directions are still open
    assert not com._blind_allowed(c, tr)
    com.failed_tries[5] = 1                          # one try from another direction failed
    assert com._blind_allowed(c, tr)
    com.cfg = CommanderConfig(blind_when="last")
    assert not com._blind_allowed(c, tr)
    com.failed_tries[5] = 2                          # this is the third and last try
    assert com._blind_allowed(c, tr)
    com.failed_tries[5] = 0
    com.cfg = CommanderConfig(blind_when="first")
    assert com._blind_allowed(c, tr)


def test_front_check_trusts_only_a_depth_measured_facing():
    """With front_needs_depth_facing, a close view whose facing points away from the camera
    fails the try only when that facing was measured from the depth; a network-only facing
    (a leaf's sliver of the flower) is not used. Off (the default), every live facing is."""
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig
    from flope.geometry.rotations import frame_from_z

    com = Commander.__new__(Commander)
    com.cfg = CommanderConfig(front_needs_depth_facing=True)
    cam, p = np.array([0.0, 0.0, 0.1]), np.zeros(3)
    front, back = frame_from_z(np.array([0.0, 0.0, 1.0])), frame_from_z(np.array([0.0, 0.0, -1.0]))

    def judged(R, from_depth):
        m = SimpleNamespace(R_world_flower=R, facing_from_depth=from_depth)
        f = com._trusted_live_facing(m)
        return None if f is None else com._seen_from_behind(p, f, cam)

    assert judged(front, True) is False and judged(back, True) is True
    assert judged(back, None) is True              # unknown source (e.g. the simulation's): trusted
    assert judged(back, False) is None             # network-only: not used
    com.cfg = CommanderConfig()
    assert judged(back, False) is True
    com.cfg = CommanderConfig(check_front=False)
    assert judged(back, True) is False


def test_blind_finish_aims_at_the_clean_position_when_it_is_sure(ur5):
    """The blind finish goes to the track's clean position (well-visible views only) when that
    is known within blind_max_sigma_p_m, else to the track's main estimate."""
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig

    com = Commander.__new__(Commander)
    com.cfg = CommanderConfig(blind_max_sigma_p_m=0.0025, blind_use_clean=True)
    com.events = []

    def move(c, q, target=None):
        c.arm.q = q

    com._move = move
    q_home = ur5.q.copy()
    tip, goal, side = _servo_frame(ur5)
    clean_goal = goal + 0.004 * side
    for clean_sigma, expect in ((0.001, clean_goal), (0.004, goal)):
        ur5.q = q_home.copy()
        c = _servo_ctx(ur5, tip, goal)
        tr = SimpleNamespace(sigma_p_m=0.002, facing_world=-tip[:3, 2], position_world=goal.copy(),
                             clean=SimpleNamespace(x=clean_goal, sigma_m=clean_sigma))
        assert com._blind_finish(c, tr, "target occluded from the approach")
        assert np.linalg.norm(ur5.fk_tip()[:3, 3] - (expect + com.cfg.press_m * tip[:3, 2])) < 1e-3
    ur5.q = q_home


def test_blind_finish_aims_at_the_track_with_the_close_view_fused_in(ur5):
    """blind_aim="fused": the tip goes to the track's estimate as it is now (the close view
    fused in); "map": to the estimate the approach aimed at (c.live)."""
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig

    q_home = ur5.q.copy()
    tip, aimed, side = _servo_frame(ur5)
    now = aimed + 0.003 * side
    # (a close view far from the map finishes on the map's earlier estimate: aim="map" overrides)
    for aim, override, expect in (("fused", None, now), ("map", None, aimed), ("fused", "map", aimed)):
        com = Commander.__new__(Commander)
        com.cfg, com.events = CommanderConfig(blind_aim=aim), []
        com._move = lambda c, q, target=None: setattr(c.arm, "q", q)
        ur5.q = q_home.copy()
        c = _servo_ctx(ur5, tip, aimed)
        tr = SimpleNamespace(sigma_p_m=0.002, facing_world=-tip[:3, 2], position_world=now.copy())
        assert com._blind_finish(c, tr, "target occluded from the approach", aim=override)
        assert np.linalg.norm(ur5.fk_tip()[:3, 3] - (expect + com.cfg.press_m * tip[:3, 2])) < 1e-3
    ur5.q = q_home


def test_no_contact_far_off_the_facing(ur5):
    """The tip does not rub a flower it would meet more than max_tip_off_facing_deg off the
    track's −facing: a blind finish is refused there (the caller fails the try)."""
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig

    com = Commander.__new__(Commander)
    com.cfg = CommanderConfig(facing_correction_cone_deg=0.0)   # keep the planned direction
    com.events = []
    com._move = lambda c, q, target=None: setattr(c.arm, "q", q)
    q_home = ur5.q.copy()
    tip, goal, side = _servo_frame(ur5)
    for off_deg, ok in ((20.0, True), (35.0, False)):
        a = np.radians(off_deg)
        facing = -(np.cos(a) * tip[:3, 2] + np.sin(a) * side)     # the flower faces off the tip axis
        ur5.q = q_home.copy()
        c = _servo_ctx(ur5, tip, goal)
        tr = SimpleNamespace(sigma_p_m=0.001, facing_world=facing, position_world=goal.copy())
        assert com._too_far_off_facing(c, tr) is (not ok)
        assert com._blind_finish(c, tr, "target occluded from the approach") is ok
    ur5.q = q_home


def test_a_motion_that_passes_a_mapped_flower_widens_its_track(ur5):
    """The Commander knows where its arm went: a mapped flower within touching distance of a
    link (by the map's estimate) may have been pushed, so its covariance is widened; one far
    away is not, and the target is not widened by the tip that is meant to reach it."""
    from flope.commander.run import Commander, CommanderConfig, _ArmCtx
    from flope.commander.states import ArmStateMachine
    from flope.geometry.rotations import frame_from_z
    from flope.refine import FlowerMap, MapConfig, Measurement

    q0, q1 = _a_move(ur5)
    mid = 0.5 * (q0 + q1)
    pts, radii = arm_polyline(ur5, mid)
    near, far = pts[-2] + np.array([0.0, 0.0, 0.01]), pts[-2] + np.array([0.0, 0.0, 0.30])
    for target_is_near in (False, True):
        fmap = FlowerMap(MapConfig())
        for k in range(10):
            fmap.update([Measurement(p, frame_from_z(np.array([0.0, 0.0, 1.0])), np.eye(3) * 1e-6, 0.1,
                                     True, 0.9, np.zeros(2)) for p in (near, far)], float(k))
        tr_near, tr_far = sorted(fmap.active(), key=lambda t: np.linalg.norm(t.position_world - near))
        s_near, s_far = tr_near.sigma_p_m, tr_far.sigma_p_m
        com = Commander.__new__(Commander)
        com.cfg, com.events, com.map = CommanderConfig(), [], fmap
        c = _ArmCtx(arm=ur5, sm=ArmStateMachine("ur5"))
        com._note_contacts(c, [pts], list(radii), tr_near.id if target_is_near else None)
        assert tr_far.sigma_p_m == pytest.approx(s_far)
        if target_is_near:          # only the tip passes it: it is the flower being reached
            assert tr_near.sigma_p_m == pytest.approx(s_near)
        else:
            assert tr_near.sigma_p_m > com.cfg.contact_sigma_m > s_near
            assert com.events[-1]["event"] == "passed close to a mapped flower"


def test_a_back_view_is_not_believed_over_a_track_many_views_agree_on():
    """A close view whose facing says "back" fails the try, unless the target's track has at
    least front_trust_track_votes more views on its side than reversed; a track whose filter
    does not vote (the paper's literal R⁹) or a young one always believes the view."""
    from flope.commander.run import Commander, CommanderConfig
    from flope.geometry.rotations import frame_from_z
    from flope.refine import FlowerMap, MapConfig, Measurement

    def track(n_views, kind="sphere"):
        fmap = FlowerMap(MapConfig(rotation_filter=kind))
        for k in range(n_views):
            fmap.update([Measurement(np.array([0.0, 0.0, 0.5]), frame_from_z(np.array([0.0, -1.0, 0.0])),
                                     np.eye(3) * 1e-6, 0.1, True, 0.9, np.zeros(2))], float(k))
        (tr,) = fmap.active()
        return tr

    com = Commander.__new__(Commander)
    com.cfg = CommanderConfig(front_trust_track_votes=10)
    sure, young, raw = track(20), track(4), track(20, "r9-raw")
    assert sure.side_votes == pytest.approx(20) and raw.side_votes is None
    assert not com._believe_back_view(sure)
    assert com._believe_back_view(young) and com._believe_back_view(raw) and com._believe_back_view(None)
    com.cfg = CommanderConfig(front_trust_track_votes=0)
    assert com._believe_back_view(sure)


def test_approach_goes_round_the_side_the_views_saw_hidden():
    """The map's views saw the flower a quarter hidden from straight in front and whole from one
    side: that side's direction is tried first, then those never seen from (in their order),
    the straight one last."""
    from flope.commander.run import approach_directions, order_by_visibility
    from flope.refine.map import FlowerTrack

    facing = np.array([0.0, -1.0, 0.0])
    dirs = approach_directions(facing, (0.0, 12.0, 24.0))
    tr = FlowerTrack(0, None, None)
    tr.seen_from = [[*facing, 0.25]] * 3                                   # hidden from the front
    side = -dirs[3]                                                       # one 12° tilt's view direction
    tr.seen_from += [[*side, 0.9]] * 2
    assert tr.visibility_toward(facing, cone_deg=8.0) == pytest.approx(0.25)
    assert tr.visibility_toward(facing, cone_deg=20.0) == pytest.approx((3 * 0.25 + 2 * 0.9) / 5)
    assert np.isnan(tr.visibility_toward(-facing))                        # never seen from behind
    vis = lambda v: tr.visibility_toward(v, cone_deg=8.0)                   # noqa: E731
    ordered = order_by_visibility(dirs, vis, 0.5)
    np.testing.assert_allclose(ordered[0], dirs[3])                      # seen whole from there
    np.testing.assert_allclose(ordered[-1], dirs[0])                     # straight: a quarter shown
    rest = [d for i, d in enumerate(dirs) if i not in (0, 3)]
    assert all(np.allclose(a, b) for a, b in zip(ordered[1:-1], rest)) and len(ordered) == len(dirs)
    # nothing known: the order is unchanged
    assert all(np.allclose(a, b) for a, b in zip(order_by_visibility(dirs, lambda v: float("nan"), 0.5), dirs))


def test_a_flower_at_the_edge_of_reach_is_planned_by_the_fallback_directions(ur5):
    """None of the 13 standard directions reaches this flower (found by a random search over
    UR5 poses); one of the finer fallback directions does, within the contact limit."""
    position = np.array([-0.1987, -0.301, 0.4441])
    facing = np.array([-0.4739, -0.5344, 0.6999])
    facing /= np.linalg.norm(facing)
    q_keep = ur5.q.copy()
    assert plan_pollination(ur5, position, facing, 0.06, (0.0, 12.0, 24.0)) is None
    got = plan_pollination(ur5, position, facing, 0.06, (0.0, 12.0, 24.0), fallback_tilts_deg=(6.0, 12.0, 18.0, 24.0, 26.0))
    assert got is not None
    d, q_s = got
    assert np.degrees(np.arccos(np.clip(d @ -facing, -1, 1))) <= 26.0 + 1e-6
    T = ur5.fk_tip(q_s)                                 # the standoff pose, tip along d
    np.testing.assert_allclose(T[:3, 3], position - 0.06 * d, atol=2e-3)
    assert T[:3, 2] @ d > np.cos(np.radians(1.0))
    ur5.q = q_keep


def test_servo_turns_as_far_toward_the_facing_as_the_arm_reaches(ur5):
    """_solve_goal at the edge of reach (the flower above, planned 24° off its −facing): the
    halfway turn toward −facing is out of the UR5's reach; the bisection finds the largest
    reachable turn between (without it the tip stays on the planned direction)."""
    from flope.commander.run import Commander, CommanderConfig, _ArmCtx
    from flope.commander.states import ArmStateMachine, State
    from types import SimpleNamespace

    position = np.array([-0.1987, -0.301, 0.4441])
    facing = np.array([-0.4739, -0.5344, 0.6999])
    facing /= np.linalg.norm(facing)
    q_keep = ur5.q.copy()
    d, q_s = plan_pollination(ur5, position, facing, 0.06, (0.0, 12.0, 24.0), fallback_tilts_deg=(6.0, 12.0, 18.0, 24.0, 26.0))
    off = {}
    for bisect in (0, 3):
        ur5.q = q_s.copy()
        com = Commander.__new__(Commander)
        com.cfg = CommanderConfig(facing_correction_bisect=bisect)
        c = _ArmCtx(arm=ur5, sm=ArmStateMachine("ur5"))
        c.sm.state, c.target, c.live, c.approach_dir = State.SERVO, 1, position.copy(), d.copy()
        tr = SimpleNamespace(facing_world=facing, position_world=position)
        q = com._solve_goal(c, tr, 0.001)
        assert q is not None
        T = ur5.fk_tip(q)
        assert T[:3, 2] @ c.approach_dir > np.cos(np.radians(1.0))
        np.testing.assert_allclose(T[:3, 3], position + 0.001 * c.approach_dir, atol=2e-3)
        off[bisect] = np.degrees(np.arccos(np.clip(c.approach_dir @ -facing, -1, 1)))
    half = np.degrees(np.arccos(np.clip((d - facing) / np.linalg.norm(d - facing) @ -facing, -1, 1)))
    assert abs(off[0] - 24.0) < 0.5                      # the halfway turn is out of reach
    assert half + 0.5 < off[3] < off[0] - 3.0, off       # turned part of the way
    ur5.q = q_keep


def test_contact_off_a_refined_facing_is_replanned_not_failed(ur5):
    """The servo reached contact on a direction planned on a facing the close views have since
    refined: the arm backs out and approaches again on the refined facing (once per try), with
    no failed try and the direction not blocked."""
    from types import SimpleNamespace

    from flope.commander.run import Commander, CommanderConfig
    from flope.commander.states import State

    q_home = ur5.q.copy()
    tip, goal, side = _servo_frame(ur5)
    refined = -(np.cos(np.radians(35)) * tip[:3, 2] + np.sin(np.radians(35)) * side)  # 35° off the tip axis
    tr = SimpleNamespace(facing_world=refined, position_world=goal.copy(), sigma_p_m=0.001)
    com = Commander.__new__(Commander)
    com.cfg = CommanderConfig()
    com.events, com.blocked, com.failed_tries = [], {}, {}
    com._move = lambda c, q, target=None: setattr(c.arm, "q", q)
    c = _servo_ctx(ur5, tip, goal)
    assert com._too_far_off_facing(c, tr)
    assert com._replan(c, tr)
    assert c.sm.state == State.APPROACH and c.replans == 1
    assert np.degrees(np.arccos(np.clip(c.approach_dir @ -refined, -1, 1))) <= 26.0
    assert c.pending_q is not None and not com.blocked and not com.failed_tries
    assert com.events[-1]["event"] == "approach replanned on the refined facing"
    c.sm.state = State.SERVO
    assert not com._replan(c, tr)                      # at most once per try
    ur5.q = q_home
