"""Differentiable rasterizer: forward equals flope.render.rasterize, the numba backward equals
autograd through the dense PyTorch compositing, and finite differences agree on the full render."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from flope.geometry import look_at_world_from_camera  # noqa: E402
from flope.geometry.camera import PinholeCamera  # noqa: E402
from flope.render import rasterize  # noqa: E402
from flope.render.grad import composite, project_gaussians, render_differentiable  # noqa: E402
from flope.render.grad.dense import composite_dense  # noqa: E402
from flope.testing.render import random_cloud  # noqa: E402

BG = (0.2, 0.3, 0.4)


def _params(cloud, dtype=torch.float64):
    arrs = dict(means=cloud.means, quats=cloud.quats_wxyz, log_scales=cloud.log_scales,
                opacity_logits=cloud.opacity_logit, sh=cloud.sh)
    return {k: torch.tensor(np.asarray(v), dtype=dtype, requires_grad=True) for k, v in arrs.items()}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_equals_numba_rasterize(dtype):
    rng = np.random.default_rng(0)
    cloud = random_cloud(rng, 400, sh_degree=3, spread=0.1)
    cam = PinholeCamera(80, 60, 70.0, 72.0, 39.0, 30.5)
    for eye in ([0.5, -0.6, 0.3], [-0.4, 0.2, 0.6]):
        T = look_at_world_from_camera(eye, [0, 0, 0])
        ref = rasterize(cloud, cam, T, backend="numba", background_rgb=BG)
        out = render_differentiable(_params(cloud, dtype), cam, T, background=BG, sh_degree=3)
        assert out["rgb"].dtype == dtype
        rgb = out["rgb"].detach().clamp(0, 1).numpy()
        assert np.abs(rgb - ref.rgb).max() < 1e-4
        assert np.abs(out["alpha"].detach().numpy() - ref.alpha).max() < 1e-4
        assert ref.alpha.max() > 0.9 and (ref.alpha < 0.01).mean() > 0.05  # a real, partly empty image
        # expected depth lies between the nearest and farthest Gaussian where something is drawn
        d = out["depth"].detach().numpy()
        solid = ref.alpha > 0.5
        assert solid.any() and np.all(d[solid] > 0.3) and np.all(d[solid] < 1.5)


def test_sh_degree_and_culling_follow_rasterize():
    rng = np.random.default_rng(3)
    cloud = random_cloud(rng, 200, sh_degree=3, spread=0.3)  # some behind the near plane
    cam = PinholeCamera(48, 40, 40.0, 40.0, 23.5, 19.5)
    T = look_at_world_from_camera([0.0, -0.35, 0.1], [0, 0, 0])
    for deg in (0, 1, 3):
        ref = rasterize(cloud, cam, T, backend="numba", background_rgb=BG, sh_degree=deg)
        out = render_differentiable(_params(cloud), cam, T, background=BG, sh_degree=deg)
        assert np.abs(out["rgb"].detach().clamp(0, 1).numpy() - ref.rgb).max() < 1e-4


def _scene_2d(rng, n=20, W=16, H=12):
    """Random screen-space Gaussians over a 16×12 image (float64, requires grad)."""
    m = torch.tensor(np.c_[rng.uniform(-2, W + 1, n), rng.uniform(-2, H + 1, n)], requires_grad=True)
    s = rng.uniform(1.0, 4.0, (n, 2))
    rho = rng.uniform(-0.6, 0.6, n)
    cov = np.stack([s[:, 0] ** 2, rho * s[:, 0] * s[:, 1], s[:, 1] ** 2], 1)
    det = cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2
    conic = torch.tensor(np.stack([cov[:, 2] / det, -cov[:, 1] / det, cov[:, 0] / det], 1), requires_grad=True)
    feats = torch.tensor(rng.uniform(0, 1, (n, 5)), requires_grad=True)
    opac = torch.tensor(rng.uniform(0.05, 0.9, n), requires_grad=True)
    depths = torch.tensor(rng.uniform(0.5, 2.0, n))
    valid = torch.ones(n, dtype=torch.bool)
    return m, conic, feats, opac, depths, valid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_composite_backward_equals_dense_autograd(seed):
    rng = np.random.default_rng(seed)
    W, H = 16, 12
    m, conic, feats, opac, depths, valid = _scene_2d(rng, 20, W, H)
    if seed == 2:  # near-opaque: exercises the 0.99 clamp and the T < 1e-4 termination
        with torch.no_grad():
            opac.copy_(torch.tensor(rng.uniform(0.95, 0.9999, 20)))
            conic.mul_(0.05)
    cam = PinholeCamera(W, H, 10.0, 10.0, 7.5, 5.5)
    bg = torch.tensor([0.2, 0.3, 0.4, 0.0, 0.0], dtype=torch.float64)
    weights = torch.tensor(rng.normal(size=(H, W, 5)))
    out, _ = composite(m, conic, feats, opac, depths, valid, cam, bg, tile=8)
    ref = composite_dense(m, conic, feats, opac, depths, valid, W, H, bg)
    assert torch.allclose(out, ref, atol=1e-12, rtol=0)
    g1 = torch.autograd.grad((out * weights).sum(), [m, conic, feats, opac])
    g2 = torch.autograd.grad((ref * weights).sum(), [m, conic, feats, opac])
    for a, b, name in zip(g1, g2, ["means2d", "conics", "feats", "opacities"]):
        assert b.abs().max() > 1e-3, name  # a real gradient
        assert torch.allclose(a, b, atol=1e-9, rtol=1e-7), (name, (a - b).abs().max())
    if seed == 2:  # the termination really happened: without it T would drop below 1e-5
        with torch.no_grad():
            v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                                  indexing="ij")
            dx, dy = u[..., None] - m[:, 0], v[..., None] - m[:, 1]
            q = conic[:, 0] * dx * dx + 2 * conic[:, 1] * dx * dy + conic[:, 2] * dy * dy
            a = torch.clamp(opac * torch.exp(-0.5 * q), max=0.99)
            t_all = torch.where(a >= 1 / 255, 1 - a, torch.ones_like(a)).prod(-1)
            feats1 = feats.detach().clone()
            feats1[:, 4] = 1.0
            t_ref = 1 - composite_dense(m, conic, feats1, opac, depths, valid, W, H, bg)[..., 4]
        assert t_all.min() < 1e-5 and t_ref.min() >= 1e-4 - 1e-12


def test_composite_gradcheck():
    rng = np.random.default_rng(5)
    W, H = 16, 12
    m, conic, feats, opac, depths, valid = _scene_2d(rng, 8, W, H)
    cam = PinholeCamera(W, H, 10.0, 10.0, 7.5, 5.5)
    bg = torch.tensor([0.2, 0.3, 0.4, 0.0, 0.0], dtype=torch.float64)

    def f(m_, c_, f_, o_):
        return composite(m_, c_, f_, o_, depths, valid, cam, bg, tile=8)[0]
    assert torch.autograd.gradcheck(f, (m, conic, feats, opac), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_full_render_gradcheck():
    rng = np.random.default_rng(7)
    cloud = random_cloud(rng, 6, sh_degree=1, spread=0.04, log_scale_range=(-3.5, -2.8), sh_rest_std=0.2)
    cloud.opacity_logit[:] = np.clip(cloud.opacity_logit, -1.5, 1.5)
    cam = PinholeCamera(16, 12, 14.0, 14.0, 7.5, 5.5)
    T = look_at_world_from_camera([0.0, -0.25, 0.05], [0, 0, 0])
    p = _params(cloud)
    keys = ["means", "quats", "log_scales", "opacity_logits", "sh"]
    w = torch.tensor(rng.normal(size=(12, 16, 3)))
    wd = torch.tensor(rng.normal(size=(12, 16)))

    def f(*xs):
        out = render_differentiable(dict(zip(keys, xs)), cam, T, background=BG, sh_degree=1)
        return (out["rgb"] * w).sum() + (out["alpha"] * wd).sum() + 0.1 * (out["depth"] * out["alpha"]).sum()
    assert f(*[p[k] for k in keys]).abs() > 0
    assert torch.autograd.gradcheck(f, tuple(p[k] for k in keys), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_projection_matches_reference_projection():
    from flope.render.reference import project_reference
    rng = np.random.default_rng(11)
    cloud = random_cloud(rng, 50, sh_degree=2, spread=0.1)
    cam = PinholeCamera(64, 48, 60.0, 60.0, 31.5, 23.5)
    T = look_at_world_from_camera([0.4, -0.5, 0.2], [0, 0, 0])
    keep, mean2d, z, conic, rgb, opac = project_reference(cloud, cam, T, 0.01, 100.0, 2)
    p = _params(cloud)
    pr = project_gaussians(p["means"], p["quats"], p["log_scales"], p["opacity_logits"], p["sh"], cam, T, 2)
    assert np.array_equal(pr.valid.numpy(), keep)
    for a, b in [(pr.means2d, mean2d), (pr.conics, conic), (pr.colours, rgb), (pr.opacities, opac), (pr.depths, z)]:
        assert np.allclose(a.detach().numpy()[keep], b[keep], rtol=1e-5, atol=1e-6)
