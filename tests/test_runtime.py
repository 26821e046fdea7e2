"""Inference engines (flope.runtime): OpenVINO runs the same ONNX files as ONNX Runtime, every
network of an estimator moves to it, and its results match ONNX Runtime's."""

import threading

import numpy as np
import pytest

from flope.models import DEFAULT_MODELS_DIR
from flope.runtime import OpenVinoSession, cpu_session, session_precision

pytest.importorskip("openvino")

POSENET = DEFAULT_MODELS_DIR / "posenet.onnx"


def _crops(n=5, seed=0):
    return np.random.default_rng(seed).random((n, 3, 64, 64), dtype=np.float32)


def test_openvino_at_float32_equals_onnxruntime():
    x = _crops()
    ref = cpu_session(POSENET)
    ov = cpu_session(POSENET, engine="openvino", precision="f32")
    (a,) = ref.run(None, {"crops": x})
    (b,) = ov.run(None, {"crops": x})
    assert session_precision(ref) == "f32" and session_precision(ov) == "f32"
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-4


def test_openvino_default_precision_stays_close_and_batches_vary():
    ref, ov = cpu_session(POSENET), cpu_session(POSENET, engine="openvino")
    assert session_precision(ov) in ("f32", "bf16")
    for n in (1, 7, 3):                      # the batch size changes between calls
        x = _crops(n, seed=n)
        (a,), (b,) = ref.run(None, {"crops": x}), ov.run(None, {"crops": x})
        assert b.shape == a.shape
        assert np.abs(a - b).max() < (1e-4 if session_precision(ov) == "f32" else 0.1)


def test_an_openvino_session_may_be_called_from_several_threads():
    ov = cpu_session(POSENET, engine="openvino", precision="f32")
    xs = [_crops(4, seed=s) for s in range(6)]
    want = [ov.run(None, {"crops": x})[0] for x in xs]
    got = [None] * len(xs)

    def work(i):
        for _ in range(3):
            got[i] = ov.run(None, {"crops": xs[i]})[0]

    ts = [threading.Thread(target=work, args=(i,)) for i in range(len(xs))]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for w, g in zip(want, got):
        assert np.array_equal(w, g)


def test_bad_engine_and_precision_are_refused():
    with pytest.raises(ValueError, match="engine"):
        cpu_session(POSENET, engine="tensorrt")
    with pytest.raises(ValueError, match="precision"):
        cpu_session(POSENET, engine="openvino", precision="int4")


@pytest.fixture(scope="module")
def view():
    from flope.plant import make_held_out_plant
    from flope.testing.views import helix_poses, render_rgbd

    scene = make_held_out_plant(1)
    poses = helix_poses(scene, 24)
    return next(iter(render_rgbd(scene, poses[10:11], 848, 480, seed=0)))


def test_the_estimator_on_openvino_moves_every_network_and_agrees_with_onnxruntime(view):
    from flope.estimator import Estimator
    from flope.estimate.run import scaled_imgsz

    ref = Estimator.from_models(None, threads=1)
    ov = Estimator.from_models(None, threads=1, engine="openvino")
    det = ov.detector
    assert det.backend_name == "openvino" and det.thread_safe
    assert isinstance(det.backend.session, OpenVinoSession)
    assert isinstance(det.verifier.session, OpenVinoSession) and isinstance(det.mask_net.session, OpenVinoSession)
    assert all(isinstance(o._session, OpenVinoSession) for o in ov.orienter.members)
    for e in (ref, ov):
        e.detector.imgsz = scaled_imgsz(e.detector.imgsz, 848)
    a, b = ref(*view), ov(*view)
    assert len(a) >= 5
    ca = np.array([m.center_px for m in a.measurements])
    cb = np.array([m.center_px for m in b.measurements])
    d = np.linalg.norm(ca[:, None] - cb[None], axis=2)
    matched = d.min(1) < 3.0
    assert matched.mean() >= 0.8, d.min(1)
    # the matched flowers' facings agree (bf16 moves PoseNet's output a little)
    fa = np.array([m.R_world_flower[:, 2] for m in a.measurements])[matched]
    fb = np.array([m.R_world_flower[:, 2] for m in b.measurements])[d.argmin(1)[matched]]
    ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(fa * fb, axis=1)), -1, 1)))
    assert np.median(ang) < 5.0, ang


def test_flope_estimate_refuses_an_unknown_engine(tmp_path):
    from typer.testing import CliRunner

    from flope.cli import app

    r = CliRunner().invoke(app, ["estimate", str(tmp_path), "--out", str(tmp_path / "o"), "--engine", "tensorrt"])
    assert r.exit_code != 0 and "engine" in r.output and "Traceback" not in r.output
