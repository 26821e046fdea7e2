"""Global flower map: one-to-one association, lifecycle, crash-safe storage."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from flope.geometry.rotations import frame_from_z
from flope.refine import FlowerMap, MapConfig, Measurement
from flope.errors import FormatError
from flope.refine.map import CONFIRMED, DROPPED


def meas(p, n, rng, sigma=0.002, truth=-1, rot_deg=20.0):
    cov = np.eye(3) * sigma ** 2
    z = np.asarray(p, float) + rng.normal(0, sigma, 3)
    nn = np.asarray(n, float) + rng.normal(0, np.radians(rot_deg), 3)
    return Measurement(z, frame_from_z(nn / np.linalg.norm(nn)), cov, np.radians(rot_deg), True, 0.9,
                       np.zeros(2), sim_truth_id=truth)


def test_association_does_not_swap_two_nearby_flowers(rng):
    a, b = np.array([0.0, 0.0, 0.6]), np.array([0.025, 0.0, 0.6])   # 2.5 cm apart (a cluster)
    fmap = FlowerMap(MapConfig())
    for k in range(40):
        ms = [meas(a, [1, 0, 0], rng, truth=0), meas(b, [0, 1, 0], rng, truth=1)]
        if k % 2:
            ms = ms[::-1]
        fmap.update(ms, float(k))
    conf = fmap.confirmed()
    assert len(conf) == 2
    for tr in conf:
        assert len(tr.truth_votes) == 1, f"track {tr.id} mixed measurements {tr.truth_votes}"
        true = a if tr.majority_truth() == 0 else b
        assert np.linalg.norm(tr.position_world - true) < 0.002


def test_track_of_a_pollinated_flower_seen_again_joins_it(rng):
    # a pollinated flower re-detected 13 mm off (a close, biased view, outside its gate) is not a new target
    p = np.array([0.0, 0.0, 0.5])
    fmap = FlowerMap(MapConfig())
    for k in range(8):
        fmap.update([meas(p, [1, 0, 0], rng, sigma=0.0005)], float(k))
    (done,) = fmap.confirmed()
    fmap.mark_pollinated(done.id)
    for k in range(8, 16):
        fmap.update([meas(p + [0.0, 0.013, 0.0], [1, 0, 0], rng, sigma=0.0003)], float(k))
    assert [t.id for t in fmap.active()] == [done.id]
    assert fmap.ready_unpollinated() == []
    # a neighbour 3 cm away (flowers are >= 2 cm apart) stays its own flower
    for k in range(16, 26):
        fmap.update([meas(p + [0.0, 0.03, 0.0], [1, 0, 0], rng, sigma=0.0005)], float(k))
    assert len(fmap.ready_unpollinated()) == 1


def test_pollinated_flower_pushed_away_is_followed_not_redone(rng):
    """The arm pushes a pollinated flower 2 cm: views that see its old place empty and a flower
    2 cm off move the pollinated track there instead of making a new target of it."""
    from flope.geometry.camera import PinholeCamera

    cam = PinholeCamera(640, 360, 450.0, 450.0, 319.5, 179.5)
    T = np.eye(4)                                  # camera at the origin looking along +z
    p, q = np.array([0.0, 0.0, 0.3]), np.array([0.02, 0.0, 0.3])
    fmap = FlowerMap(MapConfig())
    for k in range(8):
        fmap.update([meas(p, [0, 0, -1], rng, sigma=0.001)], float(k), camera=cam, world_from_camera=T)
    (done,) = fmap.confirmed()
    fmap.mark_pollinated(done.id)
    for k in range(8, 20):
        fmap.update([meas(q, [0, 0, -1], rng, sigma=0.001)], float(k), camera=cam, world_from_camera=T)
    assert fmap.ready_unpollinated() == []
    assert [t.id for t in fmap.active()] == [done.id]
    assert np.linalg.norm(fmap.tracks[done.id].position_world - q) < 0.004
    # without the misses (no camera: nothing says the old place is empty) a flower 2 cm off is its own
    fmap2 = FlowerMap(MapConfig())
    for k in range(8):
        fmap2.update([meas(p, [0, 0, -1], rng, sigma=0.001)], float(k))
    fmap2.mark_pollinated(fmap2.confirmed()[0].id)
    for k in range(8, 20):
        fmap2.update([meas(q, [0, 0, -1], rng, sigma=0.001)], float(k))
    assert len(fmap2.ready_unpollinated()) == 1


def test_one_measurement_per_track_per_frame(rng):
    fmap = FlowerMap(MapConfig())
    p = np.array([0.0, 0.0, 0.5])
    fmap.update([meas(p, [1, 0, 0], rng)], 0.0)
    pairs = fmap.update([meas(p, [1, 0, 0], rng), meas(p, [1, 0, 0], rng)], 1.0)
    assert len({tid for _, tid in pairs}) == 2  # the second one starts another (tentative) track


def test_false_positive_track_is_dropped_and_real_one_confirmed(rng):
    from flope.geometry.camera import PinholeCamera
    from flope.geometry.rotations import look_at_world_from_camera

    cam = PinholeCamera(320, 180, 161.0, 161.0, 159.5, 89.5)
    p_real, p_fp = np.array([0.0, 0.0, 0.6]), np.array([0.03, 0.02, 0.6])
    T = look_at_world_from_camera([0.0, -0.25, 0.6], [0.0, 0.0, 0.6])
    fmap = FlowerMap(MapConfig())
    fmap.update([meas(p_real, [0, -1, 0], rng), meas(p_fp, [0, -1, 0], rng)], 0.0, cam, T)
    for k in range(1, 8):
        fmap.update([meas(p_real, [0, -1, 0], rng)], float(k), cam, T)
    st = sorted((t.status for t in fmap.tracks.values()))
    assert st == [CONFIRMED, DROPPED]


def test_save_load_roundtrip(tmp_path, rng):
    fmap = FlowerMap(MapConfig(rotation_filter="r9"), autosave_path=tmp_path / "map.json")
    for k in range(5):
        fmap.update([meas([0, 0, 0.5], [1, 0, 0], rng)], float(k))
    fmap.mark_pollinated(0)
    m2 = FlowerMap.load(tmp_path / "map.json")
    assert m2.seq == 5 and m2.tracks[0].pollinated
    assert np.allclose(m2.tracks[0].position_world, fmap.tracks[0].position_world)
    assert np.allclose(m2.tracks[0].R_world_flower, fmap.tracks[0].R_world_flower)


def test_track_of_a_swaying_flower_seen_now_and_then_gets_sure(rng):
    """Sway is bounded, not a random walk: a flower seen every 10 s keeps gaining certainty,
    reaches the ready threshold, and its position stays honest (within 3 sigma)."""
    truth = np.array([0.1, 0.2, 0.5])
    fmap = FlowerMap(MapConfig())
    for k in range(30):
        sway = 0.0015 * np.sin(2 * np.pi * 10.0 * k / 4.3) * np.array([1.0, 0, 0])
        fmap.update([meas(truth + sway, [1, 0, 0], rng, sigma=0.003, rot_deg=3.0)], 10.0 * k)
    (tr,) = fmap.tracks.values()
    assert tr.sigma_p_m <= 0.002 and tr.ready(fmap.config)
    assert np.linalg.norm(tr.position_world - truth) <= 3 * tr.sigma_p_m


def test_saved_map_keeps_its_position_model(tmp_path, rng):
    fmap = FlowerMap(MapConfig(position_q_m2_per_s=1e-7, sway_sigma_m=0.002), autosave_path=tmp_path / "map.json")
    for k in range(4):
        fmap.update([meas([0, 0, 0.5], [1, 0, 0], rng)], float(k))
    m2 = FlowerMap.load(tmp_path / "map.json")
    assert m2.config.sway_sigma_m == 0.002 and m2.tracks[0].pos.q_m2_per_s == 1e-7
    m2.update([meas([0, 0, 0.5], [1, 0, 0], rng)], 10.0)
    fmap.update([meas([0, 0, 0.5], [1, 0, 0], np.random.default_rng(5))], 10.0)
    assert m2.tracks[0].hits == fmap.tracks[0].hits


WRITER = textwrap.dedent("""
    import sys, numpy as np
    from flope.geometry.rotations import frame_from_z
    from flope.refine import FlowerMap, MapConfig, Measurement
    path = sys.argv[1]
    rng = np.random.default_rng(0)
    fmap = FlowerMap.load(path) if __import__('os').path.exists(path) else FlowerMap(MapConfig(), autosave_path=path)
    k = fmap.seq
    while True:
        ms = [Measurement(np.array([0.1 * j, 0, 0.5]) + rng.normal(0, 0.002, 3), frame_from_z(np.array([1.0, 0, 0])),
                          np.eye(3) * 4e-6, 0.3) for j in range(20)]
        fmap.update(ms, float(k))   # autosaves before returning
        k += 1
        print(k, flush=True)
""")


@pytest.mark.slow
def test_map_survives_kill_between_updates(tmp_path):
    path = tmp_path / "map.json"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True, env=env)
    done = 0
    t0 = time.time()
    while done < 15 and time.time() - t0 < 60:
        line = proc.stdout.readline()
        if line:
            done = int(line)
    os.kill(proc.pid, signal.SIGKILL)   # mid-run, possibly in the middle of a save
    proc.wait()
    assert done >= 15
    json.loads(path.read_text())        # never half-written
    m = FlowerMap.load(path)
    assert m.seq >= done                # everything reported as done is on disk
    assert len(m.tracks) == 20 and all(t.hits == m.seq for t in m.tracks.values())
    # it resumes where it stopped
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True, env=env)
    first = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert first == m.seq + 1


def test_clean_position_follows_the_views_that_show_the_whole_flower(rng, tmp_path):
    """A leaf hides half the flower from most views (small masks, centres pulled 5 mm toward
    the visible half): the track's clean position, fused from the well-visible views only,
    stays on the flower; the main estimate is pulled; the clean one survives a reload."""
    from flope.geometry.camera import PinholeCamera

    cam = PinholeCamera(640, 360, 400.0, 400.0, 320.0, 180.0)
    T = np.eye(4)                                   # camera at the origin looking along +z
    true = np.array([0.0, 0.0, 0.25])
    facing = np.array([0.0, 0.0, -1.0])             # toward the camera
    full_area = np.pi * (400.0 * 0.0149 / 0.25) ** 2
    fmap = FlowerMap(MapConfig(), autosave_path=tmp_path / "map.json")
    for k in range(30):
        partial = k % 5 != 0
        m = meas(true + ([0.005, 0, 0] if partial else 0.0), facing, rng, sigma=0.0005, rot_deg=3.0)
        m.area_px = full_area * (0.4 if partial else 0.95)
        fmap.update([m], float(k), cam, T)
    tr, = fmap.confirmed()
    assert np.linalg.norm(tr.position_world - true) > 0.003
    assert tr.clean is not None and np.linalg.norm(tr.clean.x - true) < 0.001
    assert fmap.visible_fraction(m, facing, cam, T) == pytest.approx(0.4, rel=0.05)    # the last one: partial
    back = FlowerMap.load(tmp_path / "map.json")
    assert np.allclose(back.tracks[tr.id].clean.x, tr.clean.x) and back.tracks[tr.id].clean_t == tr.clean_t
    off = FlowerMap(MapConfig(clean_min_visible_fraction=0.0))
    off.update([m], 0.0, cam, T)
    assert off.active()[0].clean is None


def test_a_disturbed_track_follows_its_flower_to_where_it_was_pushed(rng):
    """After ``disturb`` (an arm passed the flower), views of it 9 mm away update the same
    track (they are not gated out into a second track) and its position moves there; without
    it the same views make a new track."""
    p0, n = np.array([0.0, 0.0, 0.5]), np.array([0.0, -1.0, 0.0])
    p1 = p0 + np.array([0.009, 0.0, 0.0])
    out = {}
    for disturb in (True, False):
        fmap = FlowerMap(MapConfig())
        for k in range(40):
            fmap.update([meas(p0, n, rng, sigma=0.001)], float(k))
        (tr,) = fmap.confirmed()
        s0 = tr.sigma_p_m
        if disturb:
            fmap.disturb(tr.id, 0.006, np.radians(8.0))
            assert tr.sigma_p_m > 0.006 > s0 and not tr.ready(fmap.config)
        for k in range(40, 60):
            fmap.update([meas(p1, n, rng, sigma=0.001)], float(k))
        out[disturb] = (fmap.tracks[tr.id], len(fmap.active()))
    tr, n_active = out[True]
    assert n_active == 1 and np.linalg.norm(tr.position_world - p1) < 0.002
    tr, n_active = out[False]
    assert np.linalg.norm(tr.position_world - p1) > 0.006   # the old track stayed put


def test_range_bias_model_interpolates_and_moves_points_away_from_the_camera():
    from flope.refine import RangeBiasModel

    rb = RangeBiasModel((-0.5, 0.0, 0.5), (0.008, 0.008, 0.0))
    assert rb(-1.0) == rb(-0.5) == 0.008 and rb(1.0) == 0.0 and rb(0.25) == pytest.approx(0.004)
    x, facing = np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 1.0])     # faces away from a camera at 0
    moved = rb.corrected(x, facing, np.zeros(3))                          # seen from straight behind
    assert np.allclose(moved, [0.0, 0.0, 0.508])                          # 8 mm farther from the camera
    assert np.allclose(rb.corrected(x, -facing, np.zeros(3)), x)          # from the front: as measured
    with pytest.raises(ValueError, match="cos_knots"):
        RangeBiasModel((0.5, 0.0), (0.0, 0.0))


def test_back_views_of_a_flower_are_corrected_by_the_tracks_side(rng):
    """Views from behind read the petals' backs, 8 mm short of the flower toward the camera
    (as the estimator's RangeBiasModel states). Mixed front and back views, a tenth of them
    with the facing reversed: the map corrects each by its track's voted side and stays on
    the flower; without the correction it is pulled millimetres toward the back cameras; a
    measurement that states no bias (the oracle source) is fused as measured."""
    from flope.geometry.camera import PinholeCamera
    from flope.geometry.rotations import frame_from_z
    from flope.refine import RangeBiasModel

    rb = RangeBiasModel((-0.85, -0.53, -0.27, 0.05, 0.33), (0.0045, 0.0077, 0.0082, 0.0080, 0.0))
    cam = PinholeCamera(640, 360, 400.0, 400.0, 320.0, 180.0)
    true, facing = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])

    def look_at(eye):
        z = (true - eye) / np.linalg.norm(true - eye)
        x = np.cross(z, [0.0, 0.0, 1.0]); x /= np.linalg.norm(x)
        T = np.eye(4); T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1); T[:3, 3] = eye
        return T

    def run(correct: bool, state_bias: bool = True):
        fmap = FlowerMap(MapConfig(range_bias_correction=correct))
        for k in range(60):
            az = np.radians(rng.uniform(-60, 60) + (0.0 if k % 2 else 150.0))   # front, then behind
            eye = 0.3 * np.array([np.cos(az), np.sin(az), 0.2])
            v = eye / np.linalg.norm(eye)
            x = true + rb(float(facing @ v)) * v + rng.normal(0, 0.001, 3)      # short toward the camera
            n = facing if rng.random() > 0.1 else -facing
            m = Measurement(x, frame_from_z(n), np.eye(3) * 0.003 ** 2, np.radians(5.0), True, 0.9,
                            np.zeros(2), camera_position_world=eye, range_bias=rb if state_bias else None)
            fmap.update([m], float(k), cam, look_at(eye))
        (tr,) = fmap.confirmed()
        return float(np.linalg.norm(tr.position_world - true))

    on, off = run(True), run(False)
    print(f"corrected {on * 1e3:.2f} mm, as measured {off * 1e3:.2f} mm")
    assert on < 0.0012 and off > 0.002 and off > 2.0 * on
    assert run(True, state_bias=False) > 0.002      # nothing stated: nothing corrected


def _saved_map(tmp_path, rng, rotation_filter="sphere"):
    fmap = FlowerMap(MapConfig(rotation_filter=rotation_filter))
    for k in range(4):
        fmap.update([meas([0, 0, 0.5], [1, 0, 0], rng), meas([0.1, 0, 0.5], [0, 1, 0], rng)], float(k))
    path = tmp_path / "map.json"
    fmap.save(path)
    return path, json.loads(path.read_text())


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.pop("seq"), "seq"),
    (lambda d: d["config"].update(bogus=1), "config.bogus"),
    (lambda d: d["config"].update(merge_dist_m="near"), "config.merge_dist_m"),
    (lambda d: d["tracks"][0]["pos"].update(x=[float("nan"), 0.0, 0.5]), "tracks[0].pos.x"),
    (lambda d: d["tracks"][0]["pos"].update(P=[[1.0, 0.0], [0.0, 1.0]]), "tracks[0].pos.P"),
    (lambda d: d["tracks"][1].update(id=d["tracks"][0]["id"]), "tracks[1].id"),
    (lambda d: d["tracks"][0].pop("hits"), "tracks[0].hits"),
    (lambda d: d["tracks"][0].update(status="lost"), "tracks[0].status"),
    (lambda d: d["tracks"][0]["rot"].update(kind="quat"), "tracks[0].rot.kind"),
    (lambda d: d["tracks"][0]["rot"].update(n=[0.0, 0.0, 0.0]), "tracks[0].rot.n"),
    (lambda d: d.update(tracks={"0": {}}), "tracks"),
    (lambda d: d.update(next_id=0), "next_id"),
    (lambda d: d.update(extra=True), "extra"),
])
def test_a_bad_saved_map_is_refused_naming_the_field(tmp_path, rng, edit, field):
    """Missing or unknown keys, NaN positions, duplicate track ids: one FormatError naming the
    file and the field, never a KeyError or TypeError or a map that silently lost a track."""
    path, d = _saved_map(tmp_path, rng)
    edit(d)
    path.write_text(json.dumps(d))
    with pytest.raises(FormatError) as e:
        FlowerMap.load(path)
    assert str(path) in str(e.value) and field in str(e.value)


def test_a_saved_r9_map_loads_as_it_was(tmp_path, rng):
    path, _ = _saved_map(tmp_path, rng, rotation_filter="r9")
    m = FlowerMap.load(path, autosave=False)
    assert len(m.tracks) == 2 and m.config.rotation_filter == "r9"


def _facing_stream(rng, n_true, n_frames=120):
    """A sweep's measurements of one flower: PoseNet-only views with their axis 60° off (from
    the side and behind, with their right side) and depth-derived views with the right axis
    at 4° but their side flipped in 40 % of them, the PoseNet views first."""
    from flope.geometry.rotations import rotmat_between_vectors

    p = np.array([0.0, 0.0, 0.5])
    tilt = rotmat_between_vectors(np.array([0, 0, 1.0]), np.array([np.sin(np.radians(60)), 0, np.cos(np.radians(60))]))
    out = []
    for k in range(n_frames):
        depth = k >= n_frames // 2 and k % 2 == 0
        if depth:
            n = n_true + rng.normal(0, np.radians(3.0), 3)
            n = -n if rng.random() < 0.4 else n
            sigma = np.radians(4.0)
        else:
            n = tilt @ n_true + rng.normal(0, np.radians(8.0), 3)
            sigma = np.radians(20.0)
        n = n / np.linalg.norm(n)
        out.append(Measurement(p + rng.normal(0, 0.001, 3), frame_from_z(n), np.eye(3) * 0.001 ** 2, sigma, True, 0.9,
                               np.zeros(2), facing_from_depth=depth))
    return out


@pytest.mark.parametrize("depth_first", [True, False])
def test_a_tracks_facing_comes_from_its_depth_views_on_the_side_all_views_vote(rng, depth_first):
    n_true = np.array([0.0, 0.6, 0.8])
    fmap = FlowerMap(MapConfig(depth_facing_min_updates=3 if depth_first else 0))
    for k, m in enumerate(_facing_stream(rng, n_true)):
        fmap.update([m], float(k))
    (tr,) = fmap.confirmed()
    err = np.degrees(np.arccos(np.clip(tr.facing_world @ n_true, -1, 1)))
    if depth_first:
        assert err < 4.0
        assert np.allclose(tr.R_world_flower[:, 2], tr.facing_world)
    else:   # one filter: PoseNet's many biased views hold the axis off and gate the plane's out
        assert err > 10.0


def test_the_depth_facing_filter_survives_save_and_load(tmp_path, rng):
    n_true = np.array([0.0, 0.6, 0.8])
    fmap = FlowerMap(MapConfig())
    for k, m in enumerate(_facing_stream(rng, n_true, 60)):
        fmap.update([m], float(k))
    fmap.save(tmp_path / "map.json")
    m2 = FlowerMap.load(tmp_path / "map.json")
    a, b = fmap.tracks[0], m2.tracks[0]
    assert b.rot_depth is not None and b.rot_depth.n_updates == a.rot_depth.n_updates
    assert np.allclose(a.facing_world, b.facing_world) and np.isclose(a.sigma_r_rad, b.sigma_r_rad)
