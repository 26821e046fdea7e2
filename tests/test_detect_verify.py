"""The second-stage verifier (flope.detect.verify): its crops, its checkpoint, the committed one
behind the committed student, and a short real training run on rendered views."""

import shutil

import numpy as np
import pytest

from flope.detect.types import Detections
from flope.detect.verify import (FlowerVerifier, VerifierConfig, crop_center_to_image, default_verifier_path,
                                 image_to_crop_center, make_net, save_verifier, verifier_crops, verifier_features)
from flope.detect.verify_train import (augment_crop_offsets, build_verifier_samples, label_candidates,
                                       relabel_by_center, train_verifier, tune_threshold)
from flope.errors import FormatError


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Three 640×360 views of the held-out plant (another seed and flower distribution than
    the student's training), as a BOP dataset on disk."""
    from flope.dataset import RenderConfig, render_dataset
    from flope.plant import make_held_out_plant
    from flope.scene import save_scene
    from flope.views import ViewSamplerConfig

    root = tmp_path_factory.mktemp("ver")
    save_scene(root / "scene", make_held_out_plant(1))
    render_dataset(root / "scene", root / "ds", RenderConfig(views=3, seed=7, width=640, height=360,
                                                             sampler=ViewSamplerConfig(min_dist_m=0.15, max_dist_m=0.45)))
    return root / "ds"


def test_crops_centre_the_box_carry_the_mask_and_black_out_the_outside():
    rgb = np.zeros((100, 200, 3), np.uint8)
    rgb[20:40, 50:70] = (255, 200, 100)              # a 20 px square, pixels 50..69 x 20..39
    mask = np.zeros((100, 200), bool)
    mask[20:40, 50:70] = True
    boxes = np.array([[50, 20, 70, 40], [190, 90, 200, 100]], np.float32)   # the second at the corner
    c = verifier_crops(rgb, np.stack([mask, mask]), boxes, size=40, scale=1.5)
    assert c.shape == (2, 40, 40, 4) and c.dtype == np.uint8
    # the box spans 40 / 1.5 = 26.7 px of the crop around its centre: the colour and the mask there
    np.testing.assert_array_equal(c[0, 20, 20], (255, 200, 100, 255))
    np.testing.assert_array_equal(c[0, 20, 8:32, :3].mean(0).round(), (255, 200, 100))
    assert c[0, 2, 2].max() == 0 and c[0, 37, 37].max() == 0     # the margin: image background, no mask
    assert c[1, 35:, 35:].max() == 0                             # beyond the image border: black
    f = verifier_features(boxes, np.array([0.5, 0.1]), np.stack([mask, mask]))
    k = (1280 / 200) ** 2                                        # areas in pixels of a 1280-wide image
    np.testing.assert_allclose(f[0], [0.5, np.log(400 * k + 1), np.log(400 * k + 1)], rtol=1e-6)
    # the same flower in an image twice as large (boxes and masks twice the size): the same inputs
    big = np.zeros((200, 400), bool)
    big[40:80, 100:140] = True
    f2 = verifier_features(boxes[:1] * 2, np.array([0.5]), big[None])
    np.testing.assert_allclose(f2[0], f[0], rtol=1e-6)


def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    import torch

    torch.manual_seed(0)
    net = make_net(8).eval()
    cfg = VerifierConfig(width=8, threshold=0.3)
    p = save_verifier(net, cfg, tmp_path / "v.pt", {"detector_file_hash": "abc"})
    v = FlowerVerifier.load(p)                                   # torch.load(weights_only=True)
    assert v.config == cfg and v.meta["detector_file_hash"] == "abc" and not v.net.training
    rgb = np.random.default_rng(0).integers(0, 255, (60, 80, 3), np.uint8)
    m = np.zeros((2, 60, 80), bool)
    m[0, 10:20, 10:30] = m[1, 30:50, 40:60] = True
    det = Detections(np.array([[10, 10, 30, 20], [40, 30, 60, 50]]), np.array([0.3, 0.9]), np.zeros((2, 2)), m, (60, 80))
    a, b = v(rgb, det), FlowerVerifier(net, cfg)(rgb, det)
    assert a.shape == (2,) and np.all((a >= 0) & (a <= 1))
    np.testing.assert_allclose(a, b, rtol=1e-6)
    assert v(rgb, Detections.empty(60, 80)).shape == (0,)
    with pytest.raises(FormatError, match="missing.pt.*does not exist"):
        FlowerVerifier.load(tmp_path / "missing.pt")
    torch.save({"format": "something/else"}, tmp_path / "bad.pt")
    with pytest.raises(FormatError, match=r"bad\.pt: format"):
        FlowerVerifier.load(tmp_path / "bad.pt")


@pytest.mark.slow
def test_committed_verifier_is_used_behind_the_committed_student(rendered, tmp_path):
    from flope.dataset import BopDataset
    from flope.detect import FlowerDetector
    from flope.detect.checkpoint import DEFAULT_WEIGHTS

    assert default_verifier_path().is_file()
    det = FlowerDetector(backend="onnx", threads=1)              # verifier="auto"
    assert det.verifier is not None and not det.verifier.net.training
    thr = det.verifier.config.threshold
    assert 0.0 < thr < 1.0 and det.score_floor == det.verifier.config.candidate_conf < det.conf
    alone = FlowerDetector(backend="onnx", threads=1, verifier=None)
    assert alone.verifier is None and alone.score_floor == alone.conf
    ds = BopDataset(rendered)
    tp = n_true = n_det = 0
    for i in range(len(ds)):
        v = ds[i]
        d = det(v.rgb)
        assert d.masks.shape[1:] == v.rgb.shape[:2] and np.all(d.scores >= thr)
        assert set(det.last_timing) >= {"net_ms", "verify_ms", "refine_ms"}
        st = label_candidates(d, v)
        tp, n_det = tp + int((st == 1).sum()), n_det + int((st != 2).sum())
        n_true += sum(g.visib_fract >= 0.3 and g.px_count_visib >= 30 for g in v.gts)
    assert n_true >= 5
    assert tp >= 0.6 * n_true and tp >= 0.7 * n_det              # finds most flowers, few false ones
    # another student (a different file) does not get the committed verifier by default
    other = tmp_path / "other.pt"
    shutil.copyfile(DEFAULT_WEIGHTS, other)
    with open(other, "ab") as f:
        f.write(b"\0")                                            # same weights, another file hash
    assert FlowerDetector(other, backend="torch", threads=1).verifier is None


@pytest.mark.slow
def test_a_verifier_that_rejects_everything_gives_an_empty_result(rendered):
    from flope.dataset import BopDataset
    from flope.detect import FlowerDetector

    v = FlowerVerifier.load()
    v.config = VerifierConfig(**{**v.config.__dict__, "threshold": 1.01})
    det = FlowerDetector(backend="onnx", threads=1, verifier=v)
    rgb = BopDataset(rendered)[0].rgb
    d = det(rgb)
    assert len(d) == 0 and d.masks.shape == (0, *rgb.shape[:2]) and d.image_size == rgb.shape[:2]


@pytest.mark.slow
def test_short_real_training_run_and_threshold(rendered, tmp_path):
    from flope.detect import FlowerDetector

    det = FlowerDetector(backend="onnx", threads=1, verifier=None)
    cfg = VerifierConfig(width=8)
    s = build_verifier_samples([rendered], det, cfg, max_views=2)
    assert det.conf > cfg.candidate_conf and det.verifier is None and det.mask_refine   # restored
    n = len(s["Y"])
    assert n >= 10 and s["X"].shape == (n, 40, 40, 4) and s["F"].shape == (n, 3)
    assert 0 < s["Y"].sum() < n                                   # both successful and false candidates
    assert s["F"][:, 0].min() > cfg.candidate_conf
    net = train_verifier(s, cfg, epochs=2, batch=32, log=None)
    assert not net.training
    ver = FlowerVerifier(net, cfg)
    t = tune_threshold(rendered, det, ver, thresholds=(0.0, 0.5, 1.01), max_views=2)
    by = t["by_threshold"]
    assert by[1.01]["success_rate"] == 0.0                        # nothing kept
    assert by[0.0]["success_rate"] >= by[0.5]["success_rate"]    # a lower threshold keeps more
    assert t["best_threshold"] in by and t["views"] == 2 and t["true_flowers"] > 0
    p = save_verifier(net, VerifierConfig(width=8, threshold=t["best_threshold"]), tmp_path / "v.pt")
    assert FlowerVerifier.load(p).config.threshold == t["best_threshold"]
    from flope.errors import TooFewSamplesError

    with pytest.raises(TooFewSamplesError, match=f"both successful and false candidates, got {n} candidates, {n} successful"):
        train_verifier({**s, "Y": np.ones(n, bool)}, cfg, epochs=1, log=None)   # a fit goes without the verifier


@pytest.mark.slow
def test_train_verifier_command_writes_a_checkpoint_the_detector_uses(rendered, tmp_path):
    from typer.testing import CliRunner

    from flope.cli import app
    from flope.detect import FlowerDetector
    from flope.detect.verify import default_verifier_path

    committed = default_verifier_path()
    before = {p: p.read_bytes() for p in (committed, committed.with_suffix(".onnx")) if p.exists()}
    out = tmp_path / "v"
    args = ["train", "verifier", str(rendered), "--val", str(rendered), "--out", str(out), "--epochs", "1",
            "--max-views", "2", "--threads", "1"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    ck = out / "verifier.pt"
    assert "student alone" in r.output and ck.is_file() and ck.with_suffix(".onnx").is_file()
    v = FlowerVerifier.load(ck)
    assert v.backend == "onnx" and v.meta["threshold_chosen_by"].startswith("detection F1")
    assert FlowerVerifier.load(ck, backend="torch").backend == "torch"
    det = FlowerDetector(backend="onnx", threads=1, verifier=ck)
    assert det.verifier.config.threshold == v.config.threshold
    r2 = CliRunner().invoke(app, args)                       # nothing silently overwritten
    assert r2.exit_code == 2 and "exists" in r2.output
    # training writes into --out only: the package's verifier is untouched, and there is no --commit
    assert {p: p.read_bytes() for p in before} == before
    r3 = CliRunner().invoke(app, args + ["--overwrite", "--commit"])
    assert r3.exit_code == 2 and "--commit" in r3.output


@pytest.mark.slow
def test_onnx_and_torch_verifiers_agree(rendered):
    from flope.dataset import BopDataset
    from flope.detect import FlowerDetector

    det = FlowerDetector(backend="onnx", threads=1, verifier=None, conf=0.02, mask_refine=False, mask_net=None)
    v = BopDataset(rendered)[1]
    d = det(v.rgb)
    assert len(d) > 0
    a = FlowerVerifier.load(backend="onnx")(v.rgb, d)
    b = FlowerVerifier.load(backend="torch")(v.rgb, d)
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.slow
def test_the_detectors_window_path_scores_as_the_full_masks_do(rendered):
    """FlowerDetector verifies candidates from their box-sized masks, before making full-image
    masks: the scores must be those of the public call on the full-image detections."""
    from flope.dataset import BopDataset
    from flope.detect import FlowerDetector
    from flope.detect.detector import letterbox

    det = FlowerDetector(backend="onnx", threads=1)
    v = det.verifier
    rgb = BopDataset(rendered)[2].rgb
    x, _, pad = letterbox(rgb, det.imgsz)
    pred, proto = det.backend(x)
    boxes, scores, windows = det._decode(pred[0], proto[0], rgb.shape[:2], x.shape[2:], pad)
    assert len(boxes) >= 3 and scores.min() > v.config.candidate_conf
    full = det._assemble(boxes, scores, windows, rgb.shape[:2])
    np.testing.assert_allclose(v.score_windows(rgb, boxes, scores, windows), v(rgb, full), atol=1e-6)
    kept = det(rgb)
    assert len(kept) == int((v(rgb, full) >= v.config.threshold).sum())


def test_centre_offsets_locate_the_point_in_the_crop_and_follow_its_flips_and_turns():
    """The centre head's target: a point's offset from the crop centre in crop-side units. A
    bright pixel at that image point lies at crop pixel S/2 + offset*S; the training's flips
    and 90-degree turns of the crop move it where augment_crop_offsets says."""
    import torch

    S = 40
    rgb = np.zeros((120, 200, 3), np.uint8)
    boxes = np.array([[60, 30, 100, 60], [150, 80, 190, 118]], np.float32)
    pts = np.array([[88.0, 41.0], [160.0, 109.0]])
    for u, v in pts.astype(int):
        rgb[v - 1:v + 2, u - 1:u + 2] = 255                      # a 3x3 dot centred on the point
    t = image_to_crop_center(boxes, pts, 1.5)
    np.testing.assert_allclose(crop_center_to_image(boxes, t, 1.5), pts, atol=1e-9)
    crops = verifier_crops(rgb, np.zeros((2, 120, 200), bool), boxes, S, 1.5)
    for i in range(2):
        r, c = np.unravel_index(int(crops[i, :, :, 0].astype(float).argmax()), (S, S))
        assert abs(c - (S / 2 + t[i, 0] * S)) <= 1.0 and abs(r - (S / 2 + t[i, 1] * S)) <= 1.0
    img = torch.zeros(1, 1, S, S)
    r0, c0 = 7, 29
    img[0, 0, r0, c0] = 1
    t0 = torch.tensor([[(c0 - S / 2) / S, (r0 - S / 2) / S]])
    for fx in (False, True):
        for fy in (False, True):
            for k in range(4):
                x = img.flip(3) if fx else img
                x = x.flip(2) if fy else x
                r1, c1 = divmod(int(torch.rot90(x, k, (2, 3)).flatten().argmax()), S)
                t1 = augment_crop_offsets(t0, fx, fy, k, S)[0].numpy()
                np.testing.assert_allclose([S / 2 + t1[0] * S, S / 2 + t1[1] * S], [c1, r1], atol=1e-4)


def test_a_centre_head_verifier_round_trips_and_its_backends_agree(tmp_path):
    import torch

    torch.manual_seed(1)
    net = make_net(8, center_head=True).eval()
    cfg = VerifierConfig(width=8, threshold=0.3, center_head=True)
    p = save_verifier(net, cfg, tmp_path / "vc.pt")
    rgb = np.random.default_rng(1).integers(0, 255, (60, 80, 3), np.uint8)
    m = np.zeros((2, 60, 80), bool)
    m[0, 10:20, 10:30] = m[1, 30:50, 40:60] = True
    det = Detections(np.array([[10, 10, 30, 20], [40, 30, 60, 50]]), np.array([0.3, 0.9]), np.zeros((2, 2)), m, (60, 80))
    a, b = FlowerVerifier.load(p, backend="onnx"), FlowerVerifier.load(p, backend="torch")
    assert a.backend == "onnx" and b.backend == "torch" and a.has_center_head
    (pa, ca), (pb, cb) = a.predict(rgb, det), b.predict(rgb, det)
    assert ca.shape == (2, 2) and np.all(np.isfinite(ca))
    np.testing.assert_allclose(pa, pb, atol=1e-5)
    np.testing.assert_allclose(ca, cb, atol=1e-4)
    np.testing.assert_allclose(a(rgb, det), pa)                 # __call__ is the probabilities
    # without a head (the older checkpoints): no centres
    q = save_verifier(make_net(8).eval(), VerifierConfig(width=8), tmp_path / "v.pt")
    assert FlowerVerifier.load(q).predict(rgb, det)[1] is None


@pytest.mark.slow
def test_centre_head_training_and_the_detector_taking_its_centres(rendered):
    from flope.dataset import BopDataset
    from flope.detect import FlowerDetector

    det = FlowerDetector(backend="onnx", threads=1, verifier=None)
    cfg = VerifierConfig(width=8, center_head=True, threshold=0.0)
    s = build_verifier_samples([rendered], det, cfg, max_views=2)
    n = len(s["Y"])
    assert s["T"].shape == (n, 2) and not np.isnan(s["T"][s["Y"]]).any()   # every success has its truth
    assert s["side"].shape == (n,) and np.all(s["side"] > 0)
    net = train_verifier(s, cfg, epochs=1, batch=32, log=None)
    s2, info = relabel_by_center(s, net, cfg)
    assert not s2["Y"][np.isnan(s["T"][:, 0])].any()              # never a success without a flower
    assert info["successes"] == int(s2["Y"].sum()) == int(s["Y"].sum()) + info["gained"] - info["lost"]
    ver = FlowerVerifier(net, cfg)
    rgb = BopDataset(rendered)[0].rgb
    with_head = FlowerDetector(backend="onnx", threads=1, verifier=ver)
    d = with_head(rgb)
    assert len(d) > 0
    raw = FlowerDetector(backend="onnx", threads=1, verifier=None, conf=cfg.candidate_conf, mask_refine=False,
                         mask_net=None)(rgb)
    _, centres = ver.predict(rgb, raw)                           # threshold 0: every candidate kept
    np.testing.assert_allclose(d.centers, centres, atol=1e-3)
    masks_own = FlowerDetector(backend="onnx", threads=1, verifier=ver, verifier_centers=False)(rgb)
    np.testing.assert_array_equal(masks_own.boxes, d.boxes)
    assert not np.allclose(masks_own.centers, d.centers)        # the mask's own centres
