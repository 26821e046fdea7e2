"""3DGS training: held-out PSNR rises on a procedural scene, resume continues exactly from the
checkpoint, density control clones/splits/prunes, the result round-trips through .ply."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from flope.errors import FlopeError, FormatError  # noqa: E402
from flope.geometry import look_at_world_from_camera  # noqa: E402
from flope.geometry.camera import PinholeCamera  # noqa: E402
from flope.reconstruct.densify import DensifyStats, densify_and_prune, reset_opacity  # noqa: E402
from flope.reconstruct.metrics import psnr, ssim, ssim_torch  # noqa: E402
from flope.reconstruct.train import TrainConfig, init_params, to_cloud, train_gaussians  # noqa: E402
from flope.render import rasterize  # noqa: E402
from flope.scene.gaussians import read_ply, write_ply  # noqa: E402
from flope.testing.render import random_cloud  # noqa: E402

TEST_IDS = [3, 9]


@pytest.fixture(scope="module")
def scene():
    """200 Gaussians, 12 views at 64×48 rendered by flope.render.rasterize, perturbed init."""
    rng = np.random.default_rng(0)
    cloud = random_cloud(rng, 200, sh_degree=1, spread=0.08, log_scale_range=(-4.0, -2.8))
    cloud.opacity_logit[:] = np.abs(cloud.opacity_logit) + 1.0
    cam = PinholeCamera(64, 48, 60.0, 60.0, 31.5, 23.5)
    poses = []
    for k in range(12):
        az = 2 * np.pi * k / 12
        el = 0.3 + 0.3 * np.sin(3 * az)
        eye = 0.45 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at_world_from_camera(eye, [0, 0, 0]))
    renders = [rasterize(cloud, cam, T) for T in poses]
    images = [r.rgb for r in renders]
    xyz = cloud.means + rng.normal(0, 0.01, cloud.means.shape)
    rgb = np.clip(cloud.rgb_dc + rng.normal(0, 0.2, (200, 3)), 0, 1)
    return images, [cam] * 12, poses, xyz, rgb, [r.depth for r in renders]


def _cfg(**kw):
    base = dict(iterations=300, sh_degree=1, sh_increase_every=100, densify_from=10_000, eval_every=100,
                checkpoint_every=100, log_every=50, num_threads=1)
    base.update(kw)
    return TrainConfig(**base)


def _heldout_psnr(cloud, scene):
    images, cams, poses, _, _ = scene[:5]
    return float(np.mean([psnr(rasterize(cloud, cams[i], poses[i]).rgb, images[i]) for i in TEST_IDS]))


def test_training_raises_heldout_psnr(scene, tmp_path):
    images, cams, poses, xyz, rgb = scene[:5]
    before = _heldout_psnr(to_cloud(init_params(xyz, rgb, 1, 0.1)), scene)
    seen = []
    cloud = train_gaussians(images, cams, poses, xyz, rgb, _cfg(), tmp_path, progress=seen.append, test_ids=TEST_IDS)
    after = _heldout_psnr(cloud, scene)
    assert after > before + 5.0, (before, after)
    evals = [p for p in seen if p.test_psnr is not None]
    assert [p.iteration for p in evals] == [100, 200, 300]
    assert abs(evals[-1].test_psnr - after) < 0.05  # the trainer's renderer is flope's image model
    assert seen[-1].iteration == 300 and seen[-1].eta_s == 0.0 and np.isfinite(seen[-1].loss)
    log = json.loads((tmp_path / "train_log.json").read_text())
    assert [e["iteration"] for e in log] == [100, 200, 300]
    # the written .ply reads back identically and renders the same image
    write_ply(tmp_path / "gaussians.ply", cloud)
    back = read_ply(tmp_path / "gaussians.ply")
    assert len(back) == len(cloud) and back.sh_degree == 1
    a = rasterize(cloud, cams[3], poses[3]).rgb
    b = rasterize(back, cams[3], poses[3]).rgb
    assert np.abs(a - b).max() < 1e-5
    # a finished run returns its checkpoint without training again
    again = []
    cloud2 = train_gaussians(images, cams, poses, xyz, rgb, _cfg(), tmp_path, progress=again.append,
                             test_ids=TEST_IDS)
    assert again == [] and np.array_equal(cloud2.means, cloud.means)


class _Stop(Exception):
    pass


def test_resume_continues_from_checkpoint(scene, tmp_path):
    images, cams, poses, xyz, rgb = scene[:5]
    cfg = _cfg(iterations=60, checkpoint_every=20, densify_from=15, densify_until=50, densify_every=15,
               grad_threshold=1e-3, log_every=1, eval_every=1000)
    full = train_gaussians(images, cams, poses, xyz, rgb, cfg, tmp_path / "full", test_ids=TEST_IDS)

    def interrupt(p):
        if p.iteration == 50:
            raise _Stop()
    with pytest.raises(_Stop):
        train_gaussians(images, cams, poses, xyz, rgb, cfg, tmp_path / "cut", progress=interrupt, test_ids=TEST_IDS)
    ck = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert int(ck["iteration"]) == 40
    seen = []
    resumed = train_gaussians(images, cams, poses, xyz, rgb, cfg, tmp_path / "cut", progress=seen.append,
                              test_ids=TEST_IDS)
    assert seen[0].iteration == 41
    assert len(resumed) == len(full) != 200  # densification ran (before and after the checkpoint)
    for f in ("means", "sh", "opacity_logit", "log_scales", "quats_wxyz"):
        assert np.allclose(getattr(resumed, f), getattr(full, f), atol=1e-5), f
    # another configuration in the same folder is refused, naming the field
    with pytest.raises(FormatError, match="ssim_weight"):
        train_gaussians(images, cams, poses, xyz, rgb, replace(cfg, ssim_weight=0.5), tmp_path / "cut")


def test_bad_inputs_are_named(scene, tmp_path):
    images, cams, poses, xyz, rgb = scene[:5]
    with pytest.raises(FlopeError, match=r"images\[2\]"):
        train_gaussians(images[:2] + [images[2][:10]] + images[3:], cams, poses, xyz, rgb, _cfg(), tmp_path)
    with pytest.raises(FlopeError, match="init_rgb"):
        train_gaussians(images, cams, poses, xyz, rgb[:5], _cfg(), tmp_path)
    with pytest.raises(FlopeError, match="test_ids"):
        train_gaussians(images, cams, poses, xyz, rgb, _cfg(), tmp_path, test_ids=[12])
    with pytest.raises(FlopeError, match="resolution_scale"):
        train_gaussians(images, cams, poses, xyz, rgb, _cfg(resolution_scale=0.0), tmp_path)
    # a checkpoint that lacks a tensor is refused, naming the file and the tensor
    bad = tmp_path / "bad"
    bad.mkdir()
    torch.save({"iteration": torch.tensor(5), "n_views": torch.tensor(12)}, bad / "checkpoint.pt")
    with pytest.raises(FormatError, match=r"checkpoint\.pt: param\.means"):
        train_gaussians(images, cams, poses, xyz, rgb, _cfg(), bad)
    (bad / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match="checkpoint.pt: checkpoint"):
        train_gaussians(images, cams, poses, xyz, rgb, _cfg(), bad)


def test_depth_loss_pulls_expected_depth(scene, tmp_path):
    """With depth supervision the rendered expected z-depth moves towards the given depth
    (here the true median depth + 3 cm); without it, it stays near the true depth."""
    images, cams, poses, xyz, rgb = scene[:5]
    target = [np.where(d > 0, d + 0.03, 0.0).astype(np.float32) for d in scene[5]]
    from flope.render.grad import render_differentiable

    def residual(cloud, i=0):
        p = {"means": torch.tensor(cloud.means), "quats": torch.tensor(cloud.quats_wxyz),
             "log_scales": torch.tensor(cloud.log_scales), "opacity_logits": torch.tensor(cloud.opacity_logit),
             "sh": torch.tensor(cloud.sh)}
        out = render_differentiable(p, cams[i], poses[i], sh_degree=0)
        ok = (target[i] > 0) & (out["alpha"].detach().numpy() > 0.5)
        return float((out["depth"].detach().numpy()[ok] - target[i][ok]).mean())
    cfg = _cfg(iterations=100, depth_weight=10.0, means_lr_init=2e-3, means_lr_final=2e-3, eval_every=1000)
    a = train_gaussians(images, cams, poses, xyz, rgb, cfg, tmp_path / "d", depths=target)
    b = train_gaussians(images, cams, poses, xyz, rgb, replace(cfg, depth_weight=0.0), tmp_path / "n")
    ra, rb = residual(a), residual(b)
    assert rb < -0.01 and ra > rb + 0.5 * abs(rb), (ra, rb)
    with pytest.raises(FlopeError, match=r"depths\[0\]"):
        train_gaussians(images, cams, poses, xyz, rgb, cfg, tmp_path / "e", depths=[d[:5] for d in target])


def _adam_params(n=4):
    p = {
        "means": torch.zeros(n, 3), "quats": torch.tensor([[1.0, 0, 0, 0]] * n),
        "log_scales": torch.log(torch.tensor([[0.001] * 3, [0.05] * 3, [0.001] * 3, [0.001] * 3])),
        "opacity_logits": torch.tensor([2.0, 2.0, -8.0, 2.0]),
        "sh_dc": torch.arange(n * 3, dtype=torch.float32).reshape(n, 1, 3), "sh_rest": torch.zeros(n, 3, 3),
    }
    p = {k: torch.nn.Parameter(v) for k, v in p.items()}
    opt = torch.optim.Adam([{"params": [p[k]], "lr": 1e-3, "name": k} for k in p], eps=1e-15)
    sum(v.sum() for v in p.values()).backward()
    opt.step()
    return p, opt


def test_densify_clone_split_prune_keep_adam_state():
    p, opt = _adam_params()
    stats = DensifyStats(4)
    # Gaussian 0: small, high gradient -> clone; 1: large, high gradient -> split;
    # 2: transparent -> pruned; 3: low gradient -> kept as is
    stats.grad[:] = torch.tensor([1.0, 1.0, 0.0, 0.0])
    stats.count[:] = 1
    m_before = opt.state[p["sh_dc"]]["exp_avg"].clone()
    s1 = p["log_scales"].detach()[1].exp()
    res = densify_and_prune(p, opt, stats, grad_threshold=0.5, percent_dense=0.01, extent=1.0, min_opacity=0.005,
                            max_screen_px=None, max_gaussians=100, generator=torch.Generator().manual_seed(0))
    assert res["cloned"] == 1 and res["split"] == 1 and res["pruned"] == 1
    n = p["means"].shape[0]
    assert n == 5  # kept 0 and 3, + clone of 0, + 2 halves of 1
    dc = p["sh_dc"].detach()[:, 0, 0].tolist()
    assert np.allclose(dc, [0.0, 9.0, 0.0, 3.0, 3.0], atol=0.01)
    halves = p["log_scales"].detach()[3:].exp()
    assert torch.allclose(halves, (s1 / 1.6).expand(2, 3))
    st = opt.state[p["sh_dc"]]
    assert torch.equal(st["exp_avg"][:2], m_before[[0, 3]]) and torch.all(st["exp_avg"][2:] == 0)
    assert all(opt.state[g["params"][0]]["exp_avg"].shape[0] == n for g in opt.param_groups)
    assert stats.grad.shape == (n,) and torch.all(stats.grad == 0)
    # the cap keeps only the strongest candidates
    p, opt = _adam_params()
    stats = DensifyStats(4)
    stats.grad[:] = torch.tensor([1.0, 2.0, 0.0, 0.0])
    stats.count[:] = 1
    res = densify_and_prune(p, opt, stats, grad_threshold=0.5, percent_dense=0.01, extent=1.0, min_opacity=0.005,
                            max_screen_px=None, max_gaussians=5, generator=torch.Generator().manual_seed(0))
    assert res["split"] == 1 and res["cloned"] == 0
    reset_opacity(p, opt)
    assert torch.all(torch.sigmoid(p["opacity_logits"]) <= 0.01 + 1e-6)


def test_metrics():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (30, 40, 3))
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    assert psnr(a, a) == np.inf
    assert abs(psnr(a, b) - (-10 * np.log10(np.mean((a - b) ** 2)))) < 1e-9
    assert abs(ssim(a, a) - 1.0) < 1e-9
    # independent SSIM (scipy zero-padded Gaussian filtering, Wang et al. constants)
    from scipy.ndimage import correlate1d
    x = np.arange(11) - 5.0
    g = np.exp(-x * x / 4.5)
    g /= g.sum()

    def blur(z):
        return correlate1d(correlate1d(z, g, axis=0, mode="constant"), g, axis=1, mode="constant")
    vals = []
    for c in range(3):
        u, v = a[..., c], b[..., c]
        mu, mv = blur(u), blur(v)
        suu, svv, suv = blur(u * u) - mu * mu, blur(v * v) - mv * mv, blur(u * v) - mu * mv
        c1, c2 = 1e-4, 9e-4
        vals.append(((2 * mu * mv + c1) * (2 * suv + c2)) / ((mu * mu + mv * mv + c1) * (suu + svv + c2)))
    assert abs(ssim(a, b) - np.mean(vals)) < 1e-9 and ssim(a, b) < 0.99
    # the numba blur's gradient (the same blur, self-adjoint) agrees with finite differences
    ta = torch.tensor(a[:13, :17], requires_grad=True)
    tb = torch.tensor(b[:13, :17])
    assert torch.autograd.gradcheck(lambda x: ssim_torch(x, tb), (ta,))
