"""The learned second-stage mask (flope.detect.mask_net): its crops and their way back to the
image, its checkpoint and backends, a short real training run, and the detector using it."""

import numpy as np
import pytest

from flope.detect.mask_net import (FlowerMaskNet, MaskNetConfig, build_mask_samples, crop_targets, make_mask_net,
                                   mask_net_crops, paste_crop_probabilities, save_mask_net, train_mask_net)
from flope.detect.types import Detections
from flope.errors import FormatError


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Three 640×360 views of the held-out plant, as a BOP dataset on disk."""
    from flope.dataset import RenderConfig, render_dataset
    from flope.plant import make_held_out_plant
    from flope.scene import save_scene
    from flope.views import ViewSamplerConfig

    root = tmp_path_factory.mktemp("mnet")
    save_scene(root / "scene", make_held_out_plant(1))
    render_dataset(root / "scene", root / "ds", RenderConfig(views=3, seed=7, width=640, height=360,
                                                             sampler=ViewSamplerConfig(min_dist_m=0.15, max_dist_m=0.45)))
    return root / "ds"


def _disc(h, w, cx, cy, r):
    v, u = np.mgrid[0:h, 0:w]
    return (u - cx) ** 2 + (v - cy) ** 2 <= r * r


def test_a_mask_carried_into_its_crop_and_back_lands_where_it_was():
    h, w = 120, 200
    masks = np.stack([_disc(h, w, 60.0, 50.0, 18.0), _disc(h, w, 195.0, 115.0, 10.0)])   # the second at a corner
    boxes = np.array([[42, 32, 79, 69], [185, 105, 200, 120]], np.float32)
    cfg = MaskNetConfig(crop_size=48, crop_scale=1.3)
    t = crop_targets(masks, boxes, cfg)
    assert t.shape == (2, 48, 48) and t.dtype == np.uint8
    assert t[0, 24, 24] == 255 and t[0, 0, 0] == 0 and t[0].mean() > 60       # centred, the disc fills the box
    back = paste_crop_probabilities(t.astype(np.float32) / 255.0, boxes, (h, w), cfg)
    assert back.shape == (2, h, w) and back.dtype == bool
    for m, b in zip(masks, back):
        iou = (m & b).sum() / (m | b).sum()
        assert iou > 0.92, iou
    from flope.detect.centers import mask_boxes

    again, tight = paste_crop_probabilities(t.astype(np.float32) / 255.0, boxes, (h, w), cfg, return_boxes=True)
    np.testing.assert_array_equal(again, back)
    np.testing.assert_array_equal(tight, mask_boxes(back))                 # tight boxes found in the windows
    far = np.ones((h, w), bool)
    far[:20] = far[:, :35] = False        # nothing is pasted outside the first crop's footprint
    assert not (back[0] & far & ~_disc(h, w, 60.0, 50.0, 30.0)).any()
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[masks[0]] = (250, 250, 240)
    x = mask_net_crops(rgb, masks, boxes, cfg)
    assert x.shape == (2, 48, 48, 4)
    np.testing.assert_array_equal(x[..., 3], t)                              # the input's mask channel: the same warp
    assert tuple(x[0, 24, 24]) == (250, 250, 240, 255)


def test_checkpoint_round_trip_backends_agree_and_clear_errors(tmp_path):
    import torch

    torch.manual_seed(0)
    cfg = MaskNetConfig(width=4)
    net = make_mask_net(4).eval()
    p = save_mask_net(net, cfg, tmp_path / "m.pt", {"note": "random"})
    assert p.is_file() and p.with_suffix(".onnx").is_file()
    a, b = FlowerMaskNet.load(p, backend="onnx"), FlowerMaskNet.load(p, backend="torch")
    assert a.backend == "onnx" and b.backend == "torch" and b.meta == {"note": "random"}
    x = np.random.default_rng(0).integers(0, 256, (5, 48, 48, 4), dtype=np.uint8)
    pa, pb = a.predict_crops(x), b.predict_crops(x)
    assert pa.shape == (5, 48, 48) and np.all((pa >= 0) & (pa <= 1))
    np.testing.assert_allclose(pa, pb, atol=1e-5)
    assert a.predict_crops(x[:0]).shape == (0, 48, 48)
    torch.save({"format": "something else"}, tmp_path / "bad.pt")
    with pytest.raises(FormatError, match="format"):
        FlowerMaskNet.load(tmp_path / "bad.pt")
    ck = torch.load(p, weights_only=True)
    del ck["state_dict"]
    torch.save(ck, tmp_path / "nostate.pt")
    with pytest.raises(FormatError, match="state_dict"):
        FlowerMaskNet.load(tmp_path / "nostate.pt", backend="torch")
    with pytest.raises(FileNotFoundError, match="flope train masknet"):
        FlowerMaskNet.load(tmp_path / "missing.pt")


@pytest.mark.slow
def test_short_real_training_and_the_detector_redrawing_its_masks(rendered):
    from flope.dataset import BopDataset
    from flope.detect import FlowerDetector
    from flope.detect.centers import mask_boxes

    det = FlowerDetector(backend="onnx", threads=1, mask_net=None)
    cfg = MaskNetConfig(width=4, input_mask="raw")
    s = build_mask_samples([rendered], det, cfg, max_views=2, both_masks=True)
    assert det.mask_refine and det.mask_net is None                      # restored
    n = len(s["X"])
    assert n >= 5 and s["X"].shape == (n, 48, 48, 4) and s["Y"].shape == (n, 48, 48)
    assert s["M_raw"].shape == s["M_refined"].shape == (n, 48, 48)
    np.testing.assert_array_equal(s["X"][..., 3], s["M_raw"])
    assert s["Y"].reshape(n, -1).max(1).min() == 255                     # every target holds its flower
    net, hist = train_mask_net(s, cfg, epochs=2, batch=16, val=s, log=None)
    assert not net.training and len(hist) == 2 and hist[1]["loss"] < hist[0]["loss"]
    from flope.errors import TooFewSamplesError

    with pytest.raises(TooFewSamplesError, match="no training samples"):   # a fit goes without the mask net
        train_mask_net({**s, "X": s["X"][:0], "Y": s["Y"][:0]}, cfg, epochs=1, log=None)
    assert 0.0 <= hist[-1]["val_dice"] <= 1.0
    mn = FlowerMaskNet(net, cfg)
    view = BopDataset(rendered)[0]
    plain = FlowerDetector(backend="onnx", threads=1, mask_net=None)(view.rgb)
    with_net = FlowerDetector(backend="onnx", threads=1, mask_net=mn)
    d = with_net(view.rgb)
    assert len(d) == len(plain) > 0
    np.testing.assert_array_equal(d.scores, plain.scores)                # the same flowers, the same centres
    np.testing.assert_array_equal(d.centers, plain.centers)              # (the verifier's centre head)
    assert d.masks.shape == (len(d), 360, 640) and d.masks.reshape(len(d), -1).any(1).all()
    np.testing.assert_array_equal(d.boxes, mask_boxes(d.masks))          # boxes_from_masks: the masks' tight boxes
    mn.config.boxes_from_masks = False
    d2 = with_net(view.rgb)
    np.testing.assert_array_equal(d2.boxes, plain.boxes)
    np.testing.assert_array_equal(d2.masks, d.masks)
    mn.config.boxes_from_masks = True
    with_net.mask_refine = False          # a raw-input net replaces the guided filter: the same result
    np.testing.assert_array_equal(with_net(view.rgb).masks, d.masks)
    empty = with_net(np.zeros((360, 640, 3), np.uint8))
    assert len(empty) == 0 and empty.masks.shape == (0, 360, 640)
    with pytest.raises(ValueError, match="input_mask"):
        build_mask_samples([rendered], det, MaskNetConfig(input_mask="union"), max_views=1)


@pytest.mark.slow
def test_train_masknet_command_writes_a_checkpoint_the_detector_uses(rendered, tmp_path):
    from typer.testing import CliRunner

    from flope.cli import app
    from flope.dataset import BopDataset
    from flope.detect import FlowerDetector

    out = tmp_path / "m" / "masknet.pt"
    args = ["train", "masknet", str(rendered), "--val", str(rendered), "--out", str(out.parent), "--epochs", "1",
            "--max-views", "1", "--net-width", "4", "--threads", "1"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "validation crop DICE" in r.output and out.is_file() and out.with_suffix(".onnx").is_file()
    m = FlowerMaskNet.load(out)
    assert m.backend == "onnx" and m.config.input_mask == "raw" and m.meta["samples"] > 0
    assert m.meta["validation"]["dataset"] == str(rendered) and "command" in m.meta
    det = FlowerDetector(backend="onnx", threads=1, mask_net=out)
    d = det(BopDataset(rendered)[0].rgb)
    assert isinstance(d, Detections) and det.mask_net is not None and d.masks.shape[1:] == (360, 640)
    r2 = CliRunner().invoke(app, args)              # never silently overwritten
    assert r2.exit_code != 0 and "exists" in r2.output


@pytest.mark.slow
def test_committed_mask_net_is_used_behind_the_committed_student_and_beats_the_guided_filter(rendered, tmp_path):
    import shutil

    from flope.detect import FlowerDetector
    from flope.detect.checkpoint import DEFAULT_WEIGHTS
    from flope.detect.evaluate import evaluate_detectors
    from flope.detect.mask_net import default_mask_net_path
    from flope.detect.teacher import ExactTeacher

    assert default_mask_net_path().is_file() and default_mask_net_path().with_suffix(".onnx").is_file()
    det = FlowerDetector(backend="onnx", threads=1)                      # mask_net="auto"
    assert det.mask_net is not None and det.mask_net.backend == "onnx" and det.mask_net.config.input_mask == "raw"
    guided = FlowerDetector(backend="onnx", threads=1, mask_net=None)
    rep = evaluate_detectors(rendered, {"exact": ExactTeacher().label, "net": lambda v: det(v.rgb),
                                        "guided": lambda v: guided(v.rgb)}, reference="exact")["models"]
    assert rep["net"]["dice_pairs"] >= 5
    assert rep["net"]["dice_vs_reference"] > rep["guided"]["dice_vs_reference"] + 0.01   # held-out views
    assert rep["net"]["success_rate"] == rep["guided"]["success_rate"]                    # the same flowers found
    other = tmp_path / "other.pt"                     # another student file: no committed mask net by default
    shutil.copyfile(DEFAULT_WEIGHTS, other)
    with open(other, "ab") as f:
        f.write(b"\0")
    assert FlowerDetector(other, backend="torch", threads=1).mask_net is None
