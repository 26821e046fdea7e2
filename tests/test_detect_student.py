"""Student: YOLO-seg export read by Ultralytics, a real (tiny) offline Ultralytics training run,
the detector at the image's own resolution, PyTorch vs ONNX Runtime, zero detections."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("ultralytics")

from flope.detect.checkpoint import load_checkpoint  # noqa: E402
from flope.detect.detector import FlowerDetector, letterbox, letterbox_shape  # noqa: E402
from flope.detect.teacher import ExactTeacher  # noqa: E402
from flope.detect.yolo_export import export_yolo_seg, mask_to_polygon  # noqa: E402


@pytest.fixture(scope="module")
def synthetic_dataset(tmp_path_factory):
    from flope.testing.detect import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path_factory.mktemp("syn") / "ds", n_views=6, seed=5, flowers_per_view=(2, 6),
                                   empty_views=(4,))


_THREADS: dict = {}   # torch threads seen by the ``trained`` run, and after it


@pytest.fixture(scope="module")
def trained(synthetic_dataset, tmp_path_factory):
    """A real Ultralytics training run: 6 images, one epoch, imgsz 96, offline, CPU."""
    import socket

    from flope.detect.train import train_detector

    import torch
    from ultralytics.utils.callbacks.base import default_callbacks

    out = tmp_path_factory.mktemp("train")
    real_connect = socket.socket.connect
    seen = []   # torch threads as each epoch starts (Ultralytics alone: one fewer than the cores)

    def record_threads(trainer):
        seen.append(torch.get_num_threads())

    def no_network(self, *a, **k):  # any download attempt fails the test loudly
        raise AssertionError(f"network access attempted: {a}")

    socket.socket.connect = no_network
    default_callbacks["on_train_epoch_start"].append(record_threads)
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ckpt = train_detector(synthetic_dataset, out, epochs=1, imgsz=96, batch=4, workers=0, device="cpu",
                              mosaic=0.0, val_fraction=0.2, threads=3)
        _THREADS.update(seen=seen, after=torch.get_num_threads())
    finally:
        socket.socket.connect = real_connect
        default_callbacks["on_train_epoch_start"].remove(record_threads)
        torch.set_num_threads(threads_before)
    return ckpt


def test_mask_to_polygon_covers_mask():
    m = np.zeros((50, 60), bool)
    cv2.circle(m.view(np.uint8), (30, 25), 12, 1, -1)
    m[2:6, 2:6] = True  # a second piece: merged into one polygon
    poly = mask_to_polygon(m)
    assert poly.ndim == 2 and poly.shape[1] == 2
    canvas = np.zeros((50, 60), np.uint8)
    cv2.fillPoly(canvas, [np.round(poly - 0.5).astype(np.int32)], 1)
    inter = (canvas.astype(bool) & m).sum()
    assert inter / m.sum() > 0.9


def test_yolo_export_readable_by_ultralytics(synthetic_dataset, tmp_path):
    from flope.dataset import BopDataset
    from flope.detect.ultralytics_env import ultralytics_offline

    ultralytics_offline()
    from ultralytics.data.dataset import YOLODataset
    from ultralytics.data.utils import check_det_dataset

    yaml_path = export_yolo_seg(synthetic_dataset, ExactTeacher(), tmp_path / "yolo", val_fraction=0.34, seed=0)
    text = yaml_path.read_text()
    assert "\ndownload:" not in text
    data = check_det_dataset(str(yaml_path), autodownload=False)
    assert data["nc"] == 1 and data["names"][0] == "flower"
    meta = json.loads((tmp_path / "yolo" / "export.json").read_text())
    assert meta["train_images"] + meta["val_images"] == 6 and meta["val_images"] == 2
    ds = BopDataset(synthetic_dataset)
    n_inst = sum(len(ExactTeacher().label(ds[i])) for i in range(len(ds)))
    total = 0
    for split in ("train", "val"):
        yds = YOLODataset(img_path=data[split], data=data, task="segment", imgsz=128, augment=False, rect=False)
        total += sum(len(lb["segments"]) for lb in yds.labels)
        item = yds[0]
        assert item["masks"].ndim == 3 and item["img"].shape[0] == 3
    assert total == n_inst
    # the label polygons rasterise back onto the exact masks
    v = ds[0]
    det = ExactTeacher().label(v)
    lines = (tmp_path / "yolo" / "labels").glob(f"*/a{v.im_id:06d}.txt")
    rows = next(lines).read_text().split("\n")
    rows = [r for r in rows if r]
    assert len(rows) == len(det)
    for row, m in zip(rows, det.masks):
        xy = np.array(row.split()[1:], float).reshape(-1, 2) * [v.width, v.height]
        canvas = np.zeros(m.shape, np.uint8)
        cv2.fillPoly(canvas, [np.round(xy - 0.5).astype(np.int32)], 1)
        assert (canvas.astype(bool) & m).sum() / m.sum() > 0.8


def test_yolo_export_extra_datasets_all_train(synthetic_dataset, tmp_path):
    """Views of extra datasets (other plants) all land in the training split, with their labels."""
    from flope.dataset import BopDataset

    yaml_path = export_yolo_seg(synthetic_dataset, ExactTeacher(), tmp_path / "yolo", val_fraction=0.34, seed=0,
                                extra_datasets=[synthetic_dataset])
    meta = json.loads((yaml_path.parent / "export.json").read_text())
    assert meta["val_images"] == 2 and meta["train_images"] == 4 + 6
    assert len(meta["extra_datasets"]) == 1
    ds = BopDataset(synthetic_dataset)
    extra = sorted((tmp_path / "yolo" / "labels" / "train").glob("c*.txt"))
    assert len(extra) == len(ds)
    assert not list((tmp_path / "yolo" / "labels" / "val").glob("c*.txt"))
    n_lines = sum(len([r for r in f.read_text().split("\n") if r]) for f in extra)
    assert n_lines == sum(len(ExactTeacher().label(ds[i])) for i in range(len(ds)))


@pytest.mark.slow
def test_tiny_training_run_offline(trained):
    ckpt = load_checkpoint(trained)  # weights_only=True
    assert ckpt["format"] == "flope.detector/1" and ckpt["meta"]["imgsz"] == 96
    assert ckpt["meta"]["teacher"]["name"] == "exact"
    assert (trained.parent / "ultralytics" / "weights" / "best.pt").exists()
    assert (trained.parent / "train.json").exists()
    assert trained.stat().st_size < 8e6  # fp16, a few MB
    # one optimizer step per batch (Ultralytics' nbs=64 would accumulate 64 / batch batches)
    import yaml

    args = yaml.safe_load((trained.parent / "ultralytics" / "args.yaml").read_text())
    assert args["nbs"] == args["batch"]
    # flope's thread count during training (not Ultralytics' cores - 1); the caller's one after it
    assert _THREADS["seen"] == [3] and _THREADS["after"] == 1
    assert json.loads((trained.parent / "train.json").read_text())["cpu_threads"] == 3


@pytest.mark.slow
def test_fine_tuning_starts_from_a_flope_checkpoint(trained, tmp_path):
    """``pretrained=`` takes flope's own checkpoint (e.g. the committed student): it becomes an
    Ultralytics checkpoint with the same weights; an Ultralytics .pt passes through as it is."""
    import torch

    from flope.detect.checkpoint import build_model
    from flope.detect.train import _ultralytics_weights
    from flope.detect.ultralytics_env import ultralytics_offline
    from flope.errors import FlopeError, FormatError

    ultralytics_offline()
    from ultralytics.nn.tasks import load_checkpoint as ultralytics_load

    pt = _ultralytics_weights(trained, tmp_path)
    assert pt == tmp_path / "pretrained_from_flope.pt"
    model, _ = ultralytics_load(str(pt))
    ref = build_model(load_checkpoint(trained))
    x = torch.rand(1, 3, 96, 96)
    def tensors(y):
        if isinstance(y, torch.Tensor):
            return [y]
        return [t for e in (y.values() if isinstance(y, dict) else y) for t in tensors(e)]

    with torch.no_grad():
        a, b = tensors(ref(x)), tensors(model(x))
    assert len(a) == len(b) > 0
    for p, q in zip(a, b):
        np.testing.assert_allclose(q.numpy(), p.numpy(), atol=1e-5)
    best = trained.parent / "ultralytics" / "weights" / "best.pt"
    assert _ultralytics_weights(best, tmp_path) == best
    with pytest.raises(FormatError, match="not a flope detector checkpoint"):   # a clear error, not a pickle one
        load_checkpoint(best)
    with pytest.raises(FlopeError, match="do not exist"):
        _ultralytics_weights(tmp_path / "nope.pt", tmp_path)


@pytest.mark.slow
def test_detector_output_at_original_resolution(trained, synthetic_dataset):
    from flope.dataset import BopDataset

    v = BopDataset(synthetic_dataset)[0]
    rgb = np.ascontiguousarray(v.rgb[:137, :211])  # odd size, not a multiple of 32
    det = FlowerDetector(trained, backend="torch", imgsz=96, conf=0.0005, max_det=7).detect(rgb)
    assert 1 <= len(det) <= 7
    assert det.image_size == (137, 211) and det.masks.shape == (len(det), 137, 211) and det.masks.dtype == bool
    assert np.all(det.boxes[:, [0, 2]] >= 0) and np.all(det.boxes[:, [0, 2]] <= 211)
    assert np.all(det.boxes[:, [1, 3]] >= 0) and np.all(det.boxes[:, [1, 3]] <= 137)
    for b, m, c in zip(det.boxes, det.masks, det.centers):  # masks cropped to their boxes, centres on the mask
        ys, xs = np.nonzero(m)
        assert xs.min() >= np.floor(b[0]) and xs.max() < np.ceil(b[2]) and ys.min() >= np.floor(b[1]) and ys.max() < np.ceil(b[3])
        assert xs.min() - 1 <= c[0] <= xs.max() + 1 and ys.min() - 1 <= c[1] <= ys.max() + 1


@pytest.mark.slow
def test_onnx_and_torch_agree(trained, synthetic_dataset, tmp_path):
    from flope.dataset import BopDataset
    from flope.detect.checkpoint import export_onnx

    onnx_path = export_onnx(trained, tmp_path / "student.onnx")
    v = BopDataset(synthetic_dataset)[1]
    for imgsz in (96, 160):  # dynamic input size
        a = FlowerDetector(trained, backend="torch", imgsz=imgsz, conf=0.0005, max_det=20)
        b = FlowerDetector(trained, backend="onnx", imgsz=imgsz, conf=0.0005, max_det=20, onnx_path=onnx_path)
        x, _, _ = letterbox(v.rgb, imgsz)
        pa, qa = a.backend(x)
        pb, qb = b.backend(x)
        np.testing.assert_allclose(pa, pb, rtol=1e-3, atol=1e-3 * max(1.0, float(np.abs(pa).max())))
        np.testing.assert_allclose(qa, qb, rtol=1e-3, atol=1e-3)
        da, db = a.detect(v.rgb), b.detect(v.rgb)
        assert len(da) > 0 and abs(len(da) - len(db)) <= 2
        # same detections. A one-epoch net scores many overlapping boxes almost equally, so
        # 1e-6 differences can reorder near-ties in NMS: the raw outputs above are the strict
        # check; here the best detection must agree and most of the others too
        from flope.detect.matching import hungarian

        cost = np.abs(da.boxes[:, None, :] - db.boxes[None, :, :]).sum(2) + 100 * np.abs(da.scores[:, None] - db.scores[None, :])
        pairs = hungarian(cost, max_cost=0.2)
        assert (0, 0) in pairs or cost[0, 0] < 0.2
        # without NMS (iou=1: nothing suppressed) the score-ordered sets agree one to one
        a.iou = b.iou = 1.0
        a.max_det = b.max_det = 1000
        da, db = a.detect(v.rgb), b.detect(v.rgb)
        assert len(da) > 0 and abs(len(da) - len(db)) <= 2

        cost = np.abs(da.boxes[:, None, :] - db.boxes[None, :, :]).sum(2) + 100 * np.abs(da.scores[:, None] - db.scores[None, :])
        pairs = hungarian(cost, max_cost=0.2)
        assert len(pairs) >= min(len(da), len(db)) - 2
        for i, j in pairs:
            assert (da.masks[i] == db.masks[j]).mean() > 0.999


@pytest.mark.slow
def test_tuned_threshold_is_stored_and_used(trained, synthetic_dataset, tmp_path):
    import shutil

    from flope.detect.evaluate import set_checkpoint_conf, tune_confidence

    ckpt = tmp_path / "student.pt"
    shutil.copyfile(trained, ckpt)
    det = FlowerDetector(ckpt, backend="torch", imgsz=96)
    assert det.conf == 0.25  # nothing stored yet
    t = tune_confidence(synthetic_dataset, det, confs=(0.0005, 0.01, 0.2))
    assert t["best_conf"] in (0.0005, 0.01, 0.2) and set(t["by_conf"]) == {0.0005, 0.01, 0.2}
    f1 = {c: r["f1"] for c, r in t["by_conf"].items()}
    assert f1[t["best_conf"]] == max(f1.values())
    # jointly with the NMS IoU: the best pair over the grid, the detector's own thresholds restored
    det.iou = 0.55
    tj = tune_confidence(synthetic_dataset, det, confs=(0.0005, 0.01, 0.2), ious=(0.3, 0.7))
    assert set(tj["by_iou"]) == {0.3, 0.7} and tj["best_iou"] in (0.3, 0.7)
    f1j = {(i, c): r["f1"] for i, by in tj["by_iou"].items() for c, r in by.items()}
    assert f1j[(tj["best_iou"], tj["best_conf"])] == max(f1j.values()) and tj["by_conf"] == tj["by_iou"][tj["best_iou"]]
    assert det.iou == 0.55 and det.conf == 0.25
    assert FlowerDetector(ckpt, backend="torch", imgsz=96).iou == 0.6  # nothing stored yet
    set_checkpoint_conf(ckpt, t["best_conf"], "test", iou=0.35)
    assert FlowerDetector(ckpt, backend="torch", imgsz=96).conf == t["best_conf"]
    assert FlowerDetector(ckpt, backend="torch", imgsz=96).iou == 0.35
    assert FlowerDetector(ckpt, backend="torch", imgsz=96, conf=0.5, iou=0.7).conf == 0.5  # explicit wins
    assert FlowerDetector(ckpt, backend="torch", imgsz=96, iou=0.7).iou == 0.7
    assert load_checkpoint(ckpt)["meta"]["conf_chosen_by"] == "test"
    # chosen at another input size: that size becomes the default, the training size is kept
    train_imgsz = load_checkpoint(ckpt)["meta"]["imgsz"]
    set_checkpoint_conf(ckpt, 0.3, "test", iou=0.4, imgsz=128)
    set_checkpoint_conf(ckpt, 0.3, "test", iou=0.4, imgsz=160)
    meta = load_checkpoint(ckpt)["meta"]
    assert (meta["imgsz"], meta["train_imgsz"]) == (160, train_imgsz)
    assert FlowerDetector(ckpt, backend="torch").imgsz == 160


@pytest.mark.slow
def test_zero_detections(trained):
    flat = np.full((120, 200, 3), (60, 120, 50), np.uint8)  # a flowerless green frame
    det = FlowerDetector(trained, backend="onnx", imgsz=96, conf=0.99).detect(flat)
    assert len(det) == 0
    assert det.boxes.shape == (0, 4) and det.scores.shape == (0,) and det.centers.shape == (0, 2)
    assert det.masks.shape == (0, 120, 200)


def test_letterbox_undone_exactly():
    """Stub network: one box and one disc-shaped prototype at known input coordinates; the
    detector must map them back onto the original image (odd size, non-square)."""
    H, W, imgsz = 203, 331, 160
    r, (nh, nw), (ih, iw) = letterbox_shape(H, W, imgsz)
    pad_x, pad_y = (iw - nw) // 2, (ih - nh) // 2
    u0, v0, rad = 120.0, 90.0, 30.0  # disc in the original image (pixel-centre coords)
    sx, sy = nw / W, nh / H

    def backend(x):
        assert x.shape == (1, 3, ih, iw)
        ph, pw = ih // 4, iw // 4
        gy, gx = np.mgrid[0:ph, 0:pw]
        # proto cell (j, i) covers input [4i, 4i+4); its centre in original pixel-centre coords:
        ox = ((gx + 0.5) * 4 - pad_x) / sx - 0.5
        oy = ((gy + 0.5) * 4 - pad_y) / sy - 0.5
        proto = np.zeros((1, 32, ph, pw), np.float32)
        proto[0, 0] = 8.0 * (rad - np.hypot(ox - u0, oy - v0)) / rad
        n_anchor = 5
        pred = np.zeros((1, 4 + 1 + 32, n_anchor), np.float32)
        box_orig = np.array([u0 + 0.5 - rad - 2, v0 + 0.5 - rad - 2, u0 + 0.5 + rad + 2, v0 + 0.5 + rad + 2])
        pred[0, :4, 0] = box_orig * [sx, sy, sx, sy] + [pad_x, pad_y, pad_x, pad_y]
        pred[0, 4, 0] = 0.9
        pred[0, 5, 0] = 1.0
        return pred, proto

    det = FlowerDetector.from_backend(backend, imgsz=imgsz, conf=0.25, center_method="centroid",
                                      mask_refine=False).detect(np.zeros((H, W, 3), np.uint8))
    assert len(det) == 1 and det.masks.shape == (1, H, W)
    np.testing.assert_allclose(det.boxes[0], [u0 + 0.5 - rad - 2, v0 + 0.5 - rad - 2, u0 + 0.5 + rad + 2, v0 + 0.5 + rad + 2], atol=1e-3)
    yy, xx = np.mgrid[0:H, 0:W]
    truth = np.hypot(xx - u0, yy - v0) <= rad
    iou = (truth & det.masks[0]).sum() / (truth | det.masks[0]).sum()
    assert iou > 0.95
    np.testing.assert_allclose(det.centers[0], [u0, v0], atol=0.3)
    # with the guided refinement (the default) on an image that shows the disc, the mask
    # stays on it and inside the box
    img = np.zeros((H, W, 3), np.uint8)
    img[...] = (40, 110, 35)
    img[truth] = (235, 220, 225)
    ref = FlowerDetector.from_backend(backend, imgsz=imgsz, conf=0.25, center_method="centroid").detect(img)
    assert len(ref) == 1
    assert (truth & ref.masks[0]).sum() / (truth | ref.masks[0]).sum() > 0.95
    np.testing.assert_allclose(ref.centers[0], [u0, v0], atol=0.5)
