"""A short real PoseNet training run on a rendered toy dataset; crops; both inference backends."""

import json

import numpy as np
import pytest

from flope.dataset import BopDataset, RenderConfig, render_dataset
from flope.geometry import REF_WIDTH_PX
from flope.geometry.rotations import frame_from_z
from flope.scene import Flower, GaussianCloud, Scene, save_scene
from flope.views import ViewSamplerConfig

from conftest import disc_flower_cloud


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    """Five two-tone disc flowers (yellow centre: front and back differ) over a leaf, 6 views."""
    rng = np.random.default_rng(0)
    specs = [([0.0, 0.0, 0.5], [1, 0, 0.3]), ([0.0, 0.06, 0.52], [0.8, 0.5, 0.2]), ([0.02, -0.05, 0.45], [0.2, -1, 0.5]),
             ([0.01, 0.03, 0.42], [0.9, -0.3, -0.2]), ([-0.01, -0.02, 0.56], [0.7, 0.2, 0.7])]
    parts, flowers = [], []
    for i, (c, nrm) in enumerate(specs):
        n = np.array(nrm, float) / np.linalg.norm(nrm)
        parts.append(disc_flower_cloud(c, n, 0.015, n=400, rng=rng, fid=i))
        parts.append(disc_flower_cloud(np.array(c) + 0.002 * n, n, 0.004, n=80, rng=rng, fid=i, rgb=(0.9, 0.8, 0.1)))
        flowers.append(Flower(i, np.array(c, float) + 0.002 * n, frame_from_z(n), 0.015))
    parts.append(disc_flower_cloud([-0.03, 0.0, 0.48], [1, 0, 0], 0.12, n=3000, rng=rng, fid=-1, rgb=(0.2, 0.5, 0.15)))
    scene = Scene(GaussianCloud.concat(parts), flowers, {"plant_bounds": [[-0.1, -0.15, 0.35], [0.05, 0.15, 0.65]]})
    root = tmp_path_factory.mktemp("posetoy")
    save_scene(root / "scene", scene)
    cfg = RenderConfig(views=6, seed=5, width=320, height=240,
                       sampler=ViewSamplerConfig(min_dist_m=0.15, max_dist_m=0.3, flower_target_prob=1.0, look_jitter_m=0.02))
    render_dataset(root / "scene", root / "ds", cfg)
    return root / "ds"


def test_rectified_crops_label_geometry(toy_dataset):
    from flope.pose.crops import crop_point_to_image, extract_crops
    from flope.pose.data import AugmentConfig, build_crop_bank, render_sample

    ds = BopDataset(toy_dataset)
    bank = build_crop_bank(ds, store_size=96, min_pixels=30)
    assert len(bank) >= 6
    rng = np.random.default_rng(0)
    for i in range(min(len(bank), 6)):
        img, R, off = render_sample(bank, i, 48, 1.25, rng, AugmentConfig())
        assert img.shape == (48, 48, 3) and img.dtype == np.uint8
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        assert np.all(np.abs(off) < 1.0)
    # crop geometry: the crop centre maps back to the box centre, the flower centre to its pixel
    v = ds[0]
    g = max(v.gts, key=lambda g: g.px_count_visib)
    x, y, w, h = g.bbox_visib
    crops = extract_crops(v.rgb, (v.flower_id_map == g.flower_id)[None], np.array([[x, y, x + w, y + h]]), v.K, 64)
    back = crop_point_to_image(crops.H, np.array([[31.5, 31.5]]))[0]
    assert np.allclose(back, [x + w / 2 - 0.5, y + h / 2 - 0.5], atol=1e-6)
    R_cc = crops.R_camera_crop[0]
    ray = np.linalg.inv(v.K) @ np.array([*back, 1.0])
    assert np.allclose(R_cc[:, 2], ray / np.linalg.norm(ray), atol=1e-9)
    p = crops.K_crop[0] @ (R_cc.T @ g.t_camera_flower_m)
    assert np.allclose(crop_point_to_image(crops.H, (p[:2] / p[2])[None])[0], g.center_px, atol=1e-6)
    assert crops.images[0][~crops.masks[0]].max() == 0   # background is black


def test_short_training_run_and_backends(toy_dataset, tmp_path):
    from flope.pose.infer import Orienter
    from flope.pose.model import PoseNetConfig
    from flope.pose.train import TrainConfig, train_posenet

    cfg = TrainConfig(model=PoseNetConfig(representation="svd9", width=8, crop_size=48, hidden=32), epochs=3, batch_size=8,
                      store_size=96, min_pixels=30, val_fraction=0.34, lr=3e-3)
    rep = train_posenet(toy_dataset, tmp_path / "pn", cfg, log=None, command="test")
    losses = [h["train_loss"] for h in rep["history"]]
    assert all(np.isfinite(losses)) and len(losses) == 3
    assert rep["n_train_crops"] > 0 and rep["n_val_crops"] > 0
    meta = json.loads((tmp_path / "pn" / "posenet.json").read_text())
    assert meta["model"]["crop_size"] == 48 and meta["command"] == "test"
    assert (tmp_path / "pn" / "posenet.pt").exists() and (tmp_path / "pn" / "posenet.onnx").exists()
    o_t = Orienter.load(tmp_path / "pn", backend="torch")
    o_o = Orienter.load(tmp_path / "pn", backend="onnx")
    assert not o_t._model.training
    x = (np.random.default_rng(0).random((4, 48, 48, 3)) * 255).astype(np.uint8)
    R1, c1 = o_t.predict(x)
    R2, c2 = o_o.predict(x)
    assert R1.shape == (4, 3, 3) and c1.shape == (4, 2)
    assert np.allclose(np.linalg.det(R1), 1.0, atol=1e-6)
    assert np.allclose(R1[..., 2], R2[..., 2], atol=1e-3) and np.allclose(c1, c2, atol=1e-4)
    assert o_t.predict(np.zeros((0, 48, 48, 3), np.uint8))[0].shape == (0, 3, 3)


def test_mask_warp_bends_but_keeps_the_flower():
    import cv2

    from flope.pose.data import warp_mask_smooth

    m = np.zeros((64, 64), bool)
    cv2.circle(m.view(np.uint8), (32, 32), 20, 1, -1)
    rng = np.random.default_rng(0)
    for amp, lo, hi in ((2.0, 0.95, 0.999), (8.0, 0.75, 0.97)):
        d = [2 * (m & w).sum() / (m.sum() + w.sum()) for w in (warp_mask_smooth(m, rng, amp) for _ in range(20))]
        assert lo < np.mean(d) < hi, (amp, np.mean(d))
    assert (warp_mask_smooth(m, rng, 0.0) == m).all()


def test_crop_bank_from_a_detectors_masks(toy_dataset):
    """Crops cut with a detector's own boxes and masks keep the true labels of the flowers
    they are matched to; a detection farther than match_px from every flower gives no crop."""
    from types import SimpleNamespace

    from flope.detect.teacher import ExactTeacher
    from flope.pose.data import build_crop_bank

    ds = BopDataset(toy_dataset)
    exact = build_crop_bank(ds, store_size=96, min_pixels=30)
    teacher = ExactTeacher()
    same = build_crop_bank(ds, store_size=96, min_pixels=30, detect=teacher.label)
    key = lambda b: list(zip(b.view_ids.tolist(), b.flower_ids.tolist()))  # noqa: E731
    at = {k: i for i, k in enumerate(key(exact))}
    # the teacher's mask centre is matched to the true centre (partly hidden flowers can be
    # farther than match_px from it: those few are left out)
    assert set(key(same)) <= set(at) and len(same) >= 0.75 * len(exact)
    j = np.array([at[k] for k in key(same)])
    assert np.allclose(same.R_store_flower, exact.R_store_flower[j], atol=1e-9)
    assert (same.masks == exact.masks[j]).mean() > 0.99

    def shifted(view, dx):
        """The teacher's detections moved right by dx pixels (box, centre and mask), the masks eroded."""
        import cv2

        d = teacher.label(view)
        m = np.zeros_like(d.masks)
        m[:, :, dx:] = d.masks[:, :, :-dx]
        m = np.stack([cv2.erode(x.view(np.uint8), np.ones((3, 3), np.uint8)) > 0 for x in m]) if len(m) else m
        return SimpleNamespace(boxes=d.boxes + [dx, 0, dx, 0], scores=d.scores, centers=d.centers + [dx, 0], masks=m)

    near = build_crop_bank(ds, store_size=96, min_pixels=30, detect=lambda v: shifted(v, 2))
    assert set(key(near)) <= set(at) and len(near) >= 0.6 * len(exact)
    j = np.array([at[k] for k in key(near)])
    # the true labels, in the frame of a crop camera turned by the 2-pixel shift (< 1°)
    rel = np.einsum("nji,njk->nik", near.R_store_flower, exact.R_store_flower[j])
    assert np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))).max() < 1.0
    assert (near.masks != exact.masks[j]).any(axis=(1, 2)).all()                  # cut with the detector's masks
    scale = REF_WIDTH_PX / float(ds[0].rgb.shape[1])
    far = build_crop_bank(ds, store_size=96, min_pixels=30, detect=lambda v: shifted(v, int(25 / scale) + 1))
    assert len(far) == 0


@pytest.mark.slow
def test_extra_datasets_all_train_and_caches_are_per_dataset(toy_dataset, tmp_path):
    """--extra: every crop of an extra dataset trains (validation stays on the first one's
    last views); crop caches are named after each dataset's folder (a Path's own ``root``
    attribute is "/", not the dataset)."""
    import shutil

    from flope.pose.data import build_crop_bank
    from flope.pose.model import PoseNetConfig
    from flope.pose.train import TrainConfig, _dataset_root, train_posenet

    assert _dataset_root(toy_dataset).name == toy_dataset.name == _dataset_root(BopDataset(toy_dataset)).name
    other = tmp_path / "other_plant"
    shutil.copytree(toy_dataset, other)
    cfg = TrainConfig(model=PoseNetConfig(width=8, crop_size=48, hidden=32), epochs=1, batch_size=8,
                      store_size=96, min_pixels=30, val_fraction=0.34)
    base = train_posenet(toy_dataset, tmp_path / "a", cfg, log=None, cache_dir=tmp_path / "cache")
    rep = train_posenet(toy_dataset, tmp_path / "b", cfg, log=None, cache_dir=tmp_path / "cache", extra_datasets=[other])
    n_other = len(build_crop_bank(other, store_size=96, min_pixels=30))
    assert rep["n_train_crops"] == base["n_train_crops"] + n_other
    assert rep["n_val_crops"] == base["n_val_crops"]
    names = sorted(p.name for p in (tmp_path / "cache").glob("*.npz"))
    assert len(names) == 2 and {n.split("_s96")[0] for n in names} == {other.name, toy_dataset.name}
    assert rep["extra_datasets"] == [str(other)]


def test_epochs_are_sized_to_the_minutes_given():
    import time

    import torch

    from flope.pose.model import PoseNet, PoseNetConfig
    from flope.pose.train import TrainConfig, epochs_for_minutes

    mc = PoseNetConfig(representation="svd9", width=8, crop_size=48, hidden=32)
    model = PoseNet(mc)
    g = torch.Generator().manual_seed(0)
    batches = [(torch.rand(8, 3, 48, 48, generator=g), torch.eye(3).repeat(8, 1, 1), torch.zeros(8, 2)) for _ in range(10)]
    t0 = time.perf_counter()
    for x, _, _ in batches[:4]:
        model(x).sum().backward()
    model.zero_grad(set_to_none=True)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    per_epoch = (time.perf_counter() - t0) / 4 * len(batches)
    few = epochs_for_minutes(model, batches, [], TrainConfig(model=mc, epochs=500, max_minutes=1e-6), "cpu")
    many = epochs_for_minutes(model, batches, [], TrainConfig(model=mc, epochs=500, max_minutes=1e4), "cpu")
    mid = epochs_for_minutes(model, batches, [], TrainConfig(model=mc, epochs=10**6, max_minutes=20 * per_epoch / 60), "cpu")
    assert few == 1 and many == 500
    assert 5 <= mid <= 80, (mid, per_epoch)           # about 20 epochs (timings on shared cores vary)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())   # the probe trains nothing
