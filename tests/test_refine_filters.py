"""Rotation and position filters: convergence to a fixed truth, staying on SO(3) / S²."""

import numpy as np
import pytest

from flope.geometry.rotations import facing_angle_deg, frame_from_z, random_rotmat
from flope.refine.filters import (FLIP_Z, PositionKF, R9RotationFilter, SphereFacingFilter, _RotGate, align_twist,
                                  make_rotation_filter, sphere_exp)


def noisy_rotations(R_true, n, sigma_deg, rng, random_twist=True):
    out = []
    for _ in range(n):
        e = np.radians(sigma_deg) * rng.normal(size=2)
        z = sphere_exp(R_true[:, 2], R_true[:, 0] * e[0] + R_true[:, 1] * e[1])
        R = frame_from_z(z)
        if random_twist:
            a = rng.uniform(0, 2 * np.pi)
            R = R @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        out.append(R)
    return out


@pytest.mark.parametrize("kind", ["r9", "sphere"])
def test_rotation_filter_converges_and_stays_on_manifold(kind, rng):
    R_true = random_rotmat(rng)
    ms = noisy_rotations(R_true, 200, 25.0, rng)
    f = make_rotation_filter(kind, ms[0], np.radians(25))
    errs = []
    for R in ms[1:]:
        f.update(R, np.radians(25))
        Rf = f.R_world_flower
        assert np.allclose(Rf.T @ Rf, np.eye(3), atol=1e-9)
        assert np.linalg.det(Rf) == pytest.approx(1.0, abs=1e-9)
        assert np.linalg.norm(f.facing) == pytest.approx(1.0, abs=1e-12)
        errs.append(float(facing_angle_deg(Rf, R_true)))
    # 25° per-axis noise averaged over ~200 views: a couple of degrees
    assert errs[-1] < 4.0
    assert np.mean(errs[-20:]) < np.mean(errs[:5])
    assert f.sigma_rad < np.radians(3)


def test_r9_stays_on_so3_every_update_and_gates_outliers(rng):
    R_true = random_rotmat(rng)
    f = R9RotationFilter(R_true, np.radians(20))
    for R in noisy_rotations(R_true, 10, 15.0, rng):
        f.update(R, np.radians(15))
    # a measurement 70° off (beyond the 35° gate, on the same side) is rejected
    a = np.radians(70)
    off = R_true @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    assert not f.update(off, np.radians(15))
    assert facing_angle_deg(f.R, R_true) < 15
    # without the sign vote a reversed facing is an outlier too
    g = R9RotationFilter(R_true, np.radians(20), gate=_RotGate(sign_vote=False))
    for R in noisy_rotations(R_true, 10, 15.0, rng):
        g.update(R, np.radians(15))
    assert not g.update(R_true @ FLIP_Z, np.radians(15))


@pytest.mark.parametrize("kind", ["r9", "sphere"])
def test_reversed_facings_do_not_turn_the_track_round(kind, rng):
    """A quarter of the measurements come reversed (a petal plane's normal with the wrong sign),
    with the same confident sigma, some three in a row: the filter keeps the side most views
    show and uses the reversed ones' axis. Without the vote, three reversed in a row reset it
    to the wrong side."""
    R_true = random_rotmat(rng)
    ms = noisy_rotations(R_true, 120, 4.0, rng)
    rev = rng.random(len(ms)) < 0.25
    rev[60:63] = True                      # three in a row
    rev[-8:-5] = True                      # and again near the end
    rev[0] = False
    ms = [R @ FLIP_Z if r else R for R, r in zip(ms, rev)]
    finals = {}
    for vote in (True, False):
        f = make_rotation_filter(kind, ms[0], np.radians(4), sign_vote=vote)
        for i, R in enumerate(ms[1:], start=1):
            f.update(R, np.radians(4))
            if vote and i >= 10:
                assert facing_angle_deg(f.R_world_flower, R_true) < 10, i
        finals[vote] = facing_angle_deg(f.R_world_flower, R_true)
    assert finals[True] < 2.0
    assert finals[False] > 90.0            # the old behaviour ends on the wrong side


def test_sign_vote_turns_a_wrong_first_side_round(rng):
    """The first measurement was reversed: the later views outvote it."""
    R_true = random_rotmat(rng)
    ms = noisy_rotations(R_true, 30, 5.0, rng)
    f = SphereFacingFilter(ms[0] @ FLIP_Z, np.radians(5))
    for R in ms[1:]:
        f.update(R, np.radians(5))
    assert facing_angle_deg(f.R_world_flower, R_true) < 3.0
    g = SphereFacingFilter.from_json(f.to_json())
    assert g.sign_votes == f.sign_votes and g.gate.sign_vote


def test_twist_alignment_matches_reference(rng):
    R = random_rotmat(rng)
    a = 1.234
    Rt = R @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    assert np.allclose(align_twist(Rt, R), R, atol=1e-9)


def test_raw_r9_loses_twist_columns_aligned_does_not(rng):
    R_true = random_rotmat(rng)
    ms = noisy_rotations(R_true, 60, 10.0, rng)
    raw = R9RotationFilter(ms[0], np.radians(10), align_twist=False)
    al = R9RotationFilter(ms[0], np.radians(10), align_twist=True)
    for R in ms[1:]:
        raw.update(R, np.radians(10))
        al.update(R, np.radians(10))
    assert facing_angle_deg(al.R, R_true) < 5
    assert facing_angle_deg(raw.R, R_true) < 15   # still on SO(3), facing roughly right


def test_position_kf_converges_with_distance_dependent_noise(rng):
    x_true = np.array([0.1, -0.2, 0.6])
    cov = np.diag([0.002, 0.002, 0.005]) ** 2
    f = PositionKF.from_measurement(x_true + rng.multivariate_normal(np.zeros(3), cov), cov)
    for _ in range(100):
        f.update(x_true + rng.multivariate_normal(np.zeros(3), cov), cov)
    assert np.linalg.norm(f.x - x_true) < 0.0015
    # a 10 cm depth outlier is gated
    assert not f.update(x_true + np.array([0, 0, 0.1]), cov)


def test_sphere_filter_json_roundtrip(rng):
    R = random_rotmat(rng)
    f = SphereFacingFilter(R, 0.3)
    f.update(noisy_rotations(R, 1, 10, rng)[0], 0.2)
    g = SphereFacingFilter.from_json(f.to_json())
    assert np.allclose(g.n, f.n) and np.allclose(g.P, f.P)
