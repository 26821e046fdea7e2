"""3D Gaussian Splatting training (Kerbl et al. 2023, INRIA's recipe, scaled down).

    cloud = train_gaussians(images, cameras, world_from_camera, init_xyz, init_rgb, TrainConfig(), out_dir)

Inputs: ``images`` (H, W, 3) float32 in [0, 1]; ``cameras`` :class:`PinholeCamera` of each
image; ``world_from_camera`` 4×4 (OpenCV camera axes); ``init_xyz`` (M, 3) world metres and
``init_rgb`` (M, 3) in [0, 1] (SfM or back-projected depth points); optional ``depths``
(H, W) **z-depth** metres (0 = unknown) for a depth loss. Views in ``test_ids`` are held
out (never trained on) and evaluated every ``eval_every`` iterations.

Recipe: one view per iteration (a shuffled epoch order); loss (1-λ)·L1 + λ·(1-SSIM), λ = 0.2,
plus ``depth_weight`` × L1 of the expected z-depth where ``depths`` > 0; Adam (eps 1e-15)
with INRIA's per-group learning rates (means: ``means_lr_init`` × scene extent decaying
exponentially to ``means_lr_final`` × extent); adaptive density control
(:mod:`flope.reconstruct.densify`), opacity resets, one more SH degree every
``sh_increase_every`` iterations. Scene extent = 1.1 × the largest distance of a camera
centre from their mean (INRIA).

Rasterizer: on CUDA with gsplat importable, :func:`gsplat.rasterization` (its pixel-centre
convention converted as in :mod:`flope.render.gsplat_backend`; that path needs a CUDA machine
and is not exercised by flope's tests); otherwise flope's CPU differentiable rasterizer
(:func:`flope.render.grad.render_differentiable`).

Checkpoints (``out_dir/checkpoint.pt``, every ``checkpoint_every`` iterations and at the end)
hold tensors only (parameters, Adam moments, densification statistics, iteration) and load
with ``weights_only=True``; a second call with the same inputs resumes from it. The training
configuration sits beside it in ``train_config.json``, and the evaluation history in
``train_log.json``; a checkpoint of another configuration is refused.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from ..errors import FlopeError, FormatError
from ..geometry.camera import PinholeCamera
from ..io_utils import atomic_path, read_json, write_json_atomic
from ..scene.gaussians import GaussianCloud, rgb_to_sh_dc
from .densify import PARAM_NAMES, DensifyStats, densify_and_prune, inverse_sigmoid, reset_opacity
from .metrics import psnr, ssim, ssim_torch

CHECKPOINT = "checkpoint.pt"
CONFIG = "train_config.json"
LOG = "train_log.json"


@dataclass
class TrainConfig:
    """3DGS training settings (INRIA defaults where they apply; iteration counts scaled down)."""

    iterations: int = 7000
    resolution_scale: float = 1.0          # images and cameras are resized by this factor
    sh_degree: int = 3
    sh_increase_every: int = 1000          # active SH degree += 1 every this many iterations
    # learning rates (INRIA)
    means_lr_init: float = 1.6e-4          # × scene extent
    means_lr_final: float = 1.6e-6         # × scene extent, reached at the last iteration
    sh_dc_lr: float = 2.5e-3
    sh_rest_lr: float = 2.5e-3 / 20
    opacity_lr: float = 0.05
    scaling_lr: float = 5e-3
    rotation_lr: float = 1e-3
    ssim_weight: float = 0.2               # loss = (1-w) L1 + w (1 - SSIM)
    depth_weight: float = 0.0              # × L1 of expected z-depth vs ``depths`` (where > 0)
    # adaptive density control
    densify_from: int = 500
    densify_until: int = 3500
    densify_every: int = 100
    grad_threshold: float = 2e-4           # mean ‖dL/dmeans2d‖ in NDC units
    percent_dense: float = 0.01
    min_opacity: float = 0.005
    max_screen_px: float = 20.0            # prune wider Gaussians (after the first opacity reset)
    opacity_reset_every: int = 3000
    max_gaussians: int = 300_000
    init_opacity: float = 0.1
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    device: str = "auto"                   # 'auto' | 'cpu' | 'cuda'
    seed: int = 0
    num_threads: Optional[int] = None      # numba threads of the CPU rasterizer (None: numba's)
    # bookkeeping (may change between a run and its resumption)
    checkpoint_every: int = 500
    eval_every: int = 500
    log_every: int = 10

    _VOLATILE = ("checkpoint_every", "eval_every", "log_every", "device", "num_threads")

    def check(self) -> None:
        if self.iterations < 1:
            raise FlopeError(f"TrainConfig.iterations must be >= 1, got {self.iterations}")
        if not (0 < self.resolution_scale <= 1.0):
            raise FlopeError(f"TrainConfig.resolution_scale must be in (0, 1], got {self.resolution_scale}")
        if not (0 <= self.sh_degree <= 3):
            raise FlopeError(f"TrainConfig.sh_degree must be in 0..3, got {self.sh_degree}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise FlopeError(f"TrainConfig.device must be 'auto', 'cpu' or 'cuda', got {self.device!r}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise FlopeError("TrainConfig.device is 'cuda' but torch.cuda.is_available() is False")
        for name in ("checkpoint_every", "eval_every", "log_every", "densify_every", "sh_increase_every",
                     "opacity_reset_every", "max_gaussians"):
            if getattr(self, name) < 1:
                raise FlopeError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")

    def fingerprint(self) -> dict:
        d = asdict(self)
        for k in self._VOLATILE:
            d.pop(k, None)
        d["background"] = list(d["background"])
        return d


@dataclass
class TrainProgress:
    """What the progress callback gets: ``test_psnr`` / ``test_ssim`` are set on evaluation
    iterations (means over ``test_ids``), None otherwise."""

    iteration: int
    iterations: int
    loss: float
    psnr: float                 # of the training view of this iteration
    n_gaussians: int
    elapsed_s: float
    eta_s: float
    test_psnr: Optional[float] = None
    test_ssim: Optional[float] = None
    densified: dict = field(default_factory=dict)


def _resize(img: np.ndarray, w: int, h: int, nearest: bool = False) -> np.ndarray:
    import cv2
    if img.shape[1] == w and img.shape[0] == h:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def _check_inputs(images, cameras, poses, init_xyz, init_rgb, depths, test_ids):
    n = len(images)
    if n == 0:
        raise FlopeError("train_gaussians: images: no images")
    if len(cameras) != n or len(poses) != n:
        raise FlopeError(f"train_gaussians: {n} images but {len(cameras)} cameras and {len(poses)} poses")
    for i, (im, cam, T) in enumerate(zip(images, cameras, poses)):
        im = np.asarray(im)
        if im.shape != (cam.height, cam.width, 3):
            raise FlopeError(f"train_gaussians: images[{i}]: shape {im.shape}, camera says "
                             f"({cam.height}, {cam.width}, 3)")
        if not np.all(np.isfinite(im)):
            raise FlopeError(f"train_gaussians: images[{i}]: non-finite values")
        T = np.asarray(T, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise FlopeError(f"train_gaussians: world_from_camera[{i}]: expected a finite 4x4 matrix")
    xyz, rgb = np.asarray(init_xyz, np.float64), np.asarray(init_rgb, np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise FlopeError(f"train_gaussians: init_xyz: expected (M, 3) with M >= 1, got {xyz.shape}")
    if rgb.shape != xyz.shape:
        raise FlopeError(f"train_gaussians: init_rgb: expected {xyz.shape}, got {rgb.shape}")
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(rgb))):
        raise FlopeError("train_gaussians: init_xyz/init_rgb: non-finite values")
    if depths is not None:
        if len(depths) != n:
            raise FlopeError(f"train_gaussians: depths: {len(depths)} depth images for {n} images")
        for i, (d, cam) in enumerate(zip(depths, cameras)):
            if np.asarray(d).shape != (cam.height, cam.width):
                raise FlopeError(f"train_gaussians: depths[{i}]: shape {np.asarray(d).shape}, "
                                 f"expected ({cam.height}, {cam.width})")
    bad = [int(i) for i in test_ids if not (0 <= int(i) < n)]
    if bad:
        raise FlopeError(f"train_gaussians: test_ids: {bad} out of range 0..{n - 1}")
    if len(set(int(i) for i in test_ids)) >= n:
        raise FlopeError("train_gaussians: test_ids: every view is held out; nothing to train on")


def scene_extent(world_from_camera: Sequence[np.ndarray]) -> float:
    """INRIA's scene radius: 1.1 × max distance of the camera centres from their mean."""
    c = np.array([np.asarray(T, np.float64)[:3, 3] for T in world_from_camera])
    r = float(np.linalg.norm(c - c.mean(axis=0), axis=1).max()) if len(c) > 1 else 0.0
    return 1.1 * r if r > 0 else 1.0


def init_params(xyz: np.ndarray, rgb: np.ndarray, sh_degree: int, init_opacity: float) -> dict[str, torch.Tensor]:
    """INRIA initialisation: isotropic scales = RMS distance to the 3 nearest neighbours,
    identity rotations, opacity ``init_opacity``, DC colour from ``rgb``, higher SH zero."""
    from scipy.spatial import cKDTree
    xyz = np.asarray(xyz, np.float64)
    n = len(xyz)
    if n > 1:
        k = min(4, n)
        d, _ = cKDTree(xyz).query(xyz, k=k)
        d2 = np.mean(d[:, 1:] ** 2, axis=1)
    else:
        d2 = np.array([1e-4])
    d2 = np.maximum(d2, 1e-7)
    K = (sh_degree + 1) ** 2
    f32 = torch.float32
    return {
        "means": torch.tensor(xyz, dtype=f32),
        "quats": torch.tensor(np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), dtype=f32),
        "log_scales": torch.tensor(np.repeat(0.5 * np.log(d2)[:, None], 3, axis=1), dtype=f32),
        "opacity_logits": torch.full((n,), inverse_sigmoid(init_opacity), dtype=f32),
        "sh_dc": torch.tensor(rgb_to_sh_dc(np.clip(rgb, 0, 1))[:, None, :], dtype=f32),
        "sh_rest": torch.zeros((n, K - 1, 3), dtype=f32),
    }


def to_cloud(params: dict[str, torch.Tensor]) -> GaussianCloud:
    """The trained parameters as a flope :class:`GaussianCloud` (pre-activation values)."""
    p = {k: v.detach().cpu().to(torch.float32).numpy() for k, v in params.items()}
    q = p["quats"] / np.maximum(np.linalg.norm(p["quats"], axis=1, keepdims=True), 1e-12)
    return GaussianCloud(means=p["means"], sh=np.concatenate([p["sh_dc"], p["sh_rest"]], axis=1),
                         opacity_logit=p["opacity_logits"], log_scales=p["log_scales"], quats_wxyz=q)


def prefer_passive_threads() -> bool:
    """Pick numba's ``workqueue`` threading layer when no numba parallel kernel has run yet.

    PyTorch and numba's ``omp`` layer load two OpenMP runtimes whose idle threads spin; on a
    small machine every torch op then waits for a time slice after each numba kernel (tens
    of ms per iteration). Returns whether numba's layer is (now) not ``omp``."""
    import numba
    from numba.np.ufunc import parallel as npar
    if not getattr(npar, "_is_initialized", True):
        numba.config.THREADING_LAYER = "workqueue"
        return True
    try:
        return numba.threading_layer() != "omp"
    except ValueError:
        return False


def _gsplat():
    try:
        import gsplat
        return gsplat
    except Exception:
        return None


def _render(params, cam: PinholeCamera, T: np.ndarray, bg, deg: int, device, gsplat_mod, train: bool = True):
    """dict(rgb, alpha, depth, means2d, radii (N,) px, visible (N,) bool) for one view."""
    if gsplat_mod is None:
        from ..render.grad import render_differentiable
        out = render_differentiable(params, cam, T, background=bg, sh_degree=deg)
        if train:
            out["means2d"].retain_grad()
        b = out["binning"]
        out["radii"] = torch.as_tensor(b.radius, dtype=torch.float32)
        out["visible"] = torch.as_tensor(b.visible)
        return out
    from ..geometry.rotations import invert_rigid
    sh = torch.cat([params["sh_dc"], params["sh_rest"]], dim=1)
    k = (deg + 1) ** 2
    viewmat = torch.as_tensor(invert_rigid(np.asarray(T, np.float64)), dtype=torch.float32, device=device)[None]
    Km = torch.tensor([[cam.fx, 0.0, cam.cx + 0.5], [0.0, cam.fy, cam.cy + 0.5], [0.0, 0.0, 1.0]],
                      dtype=torch.float32, device=device)[None]
    colors, alphas, meta = gsplat_mod.rasterization(
        means=params["means"], quats=params["quats"], scales=params["log_scales"].exp(),
        opacities=torch.sigmoid(params["opacity_logits"]), colors=sh[:, :k], sh_degree=deg, viewmats=viewmat,
        Ks=Km, width=cam.width, height=cam.height, near_plane=0.01, far_plane=100.0, eps2d=0.3,
        packed=False, render_mode="RGB+ED", rasterize_mode="classic")
    means2d = meta["means2d"]
    if train:
        means2d.retain_grad()
    radii = meta["radii"][0]
    if radii.dim() == 2:  # newer gsplat: per-axis radii
        radii = radii.max(dim=-1).values
    alpha = alphas[0, ..., 0]
    bgt = torch.tensor(bg, dtype=torch.float32, device=device)
    return {"rgb": colors[0, ..., :3] + (1.0 - alpha)[..., None] * bgt, "alpha": alpha, "depth": colors[0, ..., 3], "means2d": means2d,
            "radii": radii.float(), "visible": radii > 0}


def _optimizer(params: dict, cfg: TrainConfig, extent: float) -> torch.optim.Adam:
    lrs = {"means": cfg.means_lr_init * extent, "quats": cfg.rotation_lr, "log_scales": cfg.scaling_lr,
           "opacity_logits": cfg.opacity_lr, "sh_dc": cfg.sh_dc_lr, "sh_rest": cfg.sh_rest_lr}
    return torch.optim.Adam([{"params": [params[k]], "lr": lrs[k], "name": k} for k in PARAM_NAMES], lr=0.0, eps=1e-15)


def _means_lr(cfg: TrainConfig, extent: float, it: int) -> float:
    t = min(max(it / cfg.iterations, 0.0), 1.0)
    return math.exp((1 - t) * math.log(cfg.means_lr_init * extent) + t * math.log(cfg.means_lr_final * extent))


def _save_checkpoint(out_dir: Path, it: int, params, opt, stats: DensifyStats, n_views: int) -> None:
    d: dict[str, torch.Tensor] = {"iteration": torch.tensor(it, dtype=torch.int64),
                                  "n_views": torch.tensor(n_views, dtype=torch.int64)}
    for k in PARAM_NAMES:
        p = params[k]
        d[f"param.{k}"] = p.detach().cpu()
        st = opt.state.get(p, {})
        if st:
            d[f"adam.{k}.exp_avg"] = st["exp_avg"].cpu()
            d[f"adam.{k}.exp_avg_sq"] = st["exp_avg_sq"].cpu()
            d[f"adam.{k}.step"] = torch.as_tensor(st["step"]).reshape(()).cpu().float()
    for k, v in stats.tensors().items():
        d[f"densify.{k}"] = v.cpu()
    with atomic_path(out_dir / CHECKPOINT) as tmp:
        torch.save(d, tmp)


def _load_checkpoint(path: Path, n_views: int, device):
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise FormatError(path, "checkpoint", f"cannot be read: {e}") from None
    need = ["iteration", "n_views"] + [f"param.{k}" for k in PARAM_NAMES] + [f"densify.{k}" for k in
                                                                             ("grad", "count", "max_radii")]
    for k in need:
        if not isinstance(d, dict) or k not in d or not isinstance(d[k], torch.Tensor):
            raise FormatError(path, k, "missing from the checkpoint")
    if int(d["n_views"]) != n_views:
        raise FormatError(path, "n_views", f"checkpoint was trained on {int(d['n_views'])} views, now {n_views}")
    n = d["param.means"].shape[0]
    for k in PARAM_NAMES:
        v = d[f"param.{k}"]
        if v.shape[0] != n or not torch.isfinite(v).all():
            raise FormatError(path, f"param.{k}", f"expected {n} finite rows")
        for m in ("exp_avg", "exp_avg_sq"):
            a = d.get(f"adam.{k}.{m}")
            if a is not None and (not isinstance(a, torch.Tensor) or a.shape != v.shape):
                raise FormatError(path, f"adam.{k}.{m}", f"expected shape {tuple(v.shape)}")
    return d


def _restore(d: dict, params: dict, opt, stats: DensifyStats, device) -> int:
    for g in opt.param_groups:
        k = g["name"]
        p = torch.nn.Parameter(d[f"param.{k}"].to(device))
        g["params"][0] = p
        params[k] = p
        if f"adam.{k}.exp_avg" in d:
            opt.state[p] = {"step": d[f"adam.{k}.step"].clone(), "exp_avg": d[f"adam.{k}.exp_avg"].to(device),
                            "exp_avg_sq": d[f"adam.{k}.exp_avg_sq"].to(device)}
    stats.grad = d["densify.grad"].to(device)
    stats.count = d["densify.count"].to(device)
    stats.max_radii = d["densify.max_radii"].to(device)
    return int(d["iteration"])


def _check_config(out_dir: Path, cfg: TrainConfig) -> None:
    path = out_dir / CONFIG
    fp = cfg.fingerprint()
    if path.exists():
        old = read_json(path)
        if not isinstance(old, dict):
            raise FormatError(path, "config", "expected a JSON object")
        for k, v in fp.items():
            if json.loads(json.dumps(v)) != old.get(k):
                raise FormatError(path, k, f"the checkpoint in {out_dir} was trained with {k}={old.get(k)!r}, "
                                           f"now {v!r}; use another output folder")
    else:
        write_json_atomic(path, fp)


def _evaluate(params, views, deg, bg, device, gsplat_mod) -> tuple[float, float]:
    ps, ss = [], []
    with torch.no_grad():
        for img, cam, T in views:
            out = _render(params, cam, T, bg, deg, device, gsplat_mod, train=False)
            pred = out["rgb"].detach().clamp(0, 1).cpu().numpy()
            ps.append(psnr(pred, img))
            ss.append(ssim(pred, img))
    return float(np.mean(ps)), float(np.mean(ss))


def train_gaussians(images: list[np.ndarray], cameras: list[PinholeCamera], world_from_camera: list[np.ndarray],
                    init_xyz: np.ndarray, init_rgb: np.ndarray, cfg: TrainConfig, out_dir: Path,
                    progress: Callable[[TrainProgress], None] | None = None, test_ids: Sequence[int] = (),
                    depths: list[np.ndarray] | None = None) -> GaussianCloud:
    """Train a 3DGS scene from posed images (see the module docstring); returns the cloud.

    On the CPU, PyTorch runs on one thread during training (its ops are small next to the
    numba kernels, and two thread pools on few cores wait on each other); numba uses
    ``cfg.num_threads``. Both are restored afterwards."""
    import numba
    cfg.check()
    prefer_passive_threads()
    torch_threads, numba_threads = torch.get_num_threads(), numba.get_num_threads()
    try:
        if cfg.num_threads is not None:
            numba.set_num_threads(max(1, min(int(cfg.num_threads), numba.config.NUMBA_NUM_THREADS)))
        torch.set_num_threads(1)
        return _train(images, cameras, world_from_camera, init_xyz, init_rgb, cfg, out_dir, progress, test_ids, depths)
    finally:
        torch.set_num_threads(torch_threads)
        numba.set_num_threads(numba_threads)


def _train(images, cameras, world_from_camera, init_xyz, init_rgb, cfg: TrainConfig, out_dir, progress, test_ids,
           depths) -> GaussianCloud:
    _check_inputs(images, cameras, world_from_camera, init_xyz, init_rgb, depths, test_ids)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _check_config(out_dir, cfg)
    use_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    device = torch.device("cuda" if use_cuda else "cpu")
    gs = _gsplat() if use_cuda else None
    if use_cuda and gs is None:
        device = torch.device("cpu")  # the CPU rasterizer works on CPU tensors
    torch.manual_seed(cfg.seed)

    views = []
    for i, (img, cam, T) in enumerate(zip(images, cameras, world_from_camera)):
        w = max(1, int(round(cam.width * cfg.resolution_scale)))
        h = max(1, int(round(cam.height * cfg.resolution_scale)))
        c = cam.scaled(w, h) if (w, h) != (cam.width, cam.height) else cam
        im = _resize(np.asarray(img, np.float32), w, h)
        dep = None if depths is None else _resize(np.asarray(depths[i], np.float32), w, h, nearest=True)
        views.append((im, c, np.asarray(T, np.float64), dep))
    test = sorted(set(int(i) for i in test_ids))
    train_ids = np.array([i for i in range(len(views)) if i not in test])
    test_views = [(views[i][0], views[i][1], views[i][2]) for i in test]
    extent = scene_extent([world_from_camera[i] for i in train_ids])
    bg = tuple(float(x) for x in cfg.background)

    params = {k: torch.nn.Parameter(v.to(device)) for k, v in init_params(init_xyz, init_rgb, cfg.sh_degree,
                                                                          cfg.init_opacity).items()}
    opt = _optimizer(params, cfg, extent)
    stats = DensifyStats(params["means"].shape[0], device)
    start = 0
    ck = out_dir / CHECKPOINT
    if ck.exists():
        start = _restore(_load_checkpoint(ck, len(views), device), params, opt, stats, device)
    log_path = out_dir / LOG
    history = read_json(log_path) if (start > 0 and log_path.exists()) else []
    if not isinstance(history, list):
        raise FormatError(log_path, "history", "expected a JSON list")
    images_t = [torch.as_tensor(v[0], device=device) for v in views]
    depths_t = [None if v[3] is None else torch.as_tensor(v[3], device=device) for v in views]
    t0 = time.perf_counter()
    it = start
    densified: dict = {}
    for it in range(start + 1, cfg.iterations + 1):
        epoch, pos = divmod(it - 1, len(train_ids))
        vi = int(np.random.default_rng([cfg.seed, epoch]).permutation(train_ids)[pos])
        img, cam, T, _ = views[vi]
        for g in opt.param_groups:
            if g["name"] == "means":
                g["lr"] = _means_lr(cfg, extent, it)
        deg = min(cfg.sh_degree, (it - 1) // cfg.sh_increase_every)
        out = _render(params, cam, T, bg, deg, device, gs)
        gt = images_t[vi]
        l1 = (out["rgb"] - gt).abs().mean()
        loss = (1 - cfg.ssim_weight) * l1 + cfg.ssim_weight * (1 - ssim_torch(out["rgb"], gt))
        if cfg.depth_weight > 0 and depths_t[vi] is not None:
            dgt = depths_t[vi]
            ok = dgt > 0
            if ok.any():
                loss = loss + cfg.depth_weight * (out["depth"][ok] - dgt[ok]).abs().mean()
        loss.backward()
        densified = {}
        with torch.no_grad():
            if it <= cfg.densify_until:
                g2d = out["means2d"].grad
                if g2d is not None:
                    g2d = g2d.reshape(-1, 2)
                    stats.add(g2d, out["visible"].reshape(-1), out["radii"].reshape(-1), cam.width, cam.height)
            opt.step()
            opt.zero_grad(set_to_none=True)
            if cfg.densify_from < it <= cfg.densify_until and it % cfg.densify_every == 0:
                gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + it)
                densified = densify_and_prune(
                    params, opt, stats, grad_threshold=cfg.grad_threshold, percent_dense=cfg.percent_dense,
                    extent=extent, min_opacity=cfg.min_opacity,
                    max_screen_px=cfg.max_screen_px if it > cfg.opacity_reset_every else None,
                    max_gaussians=cfg.max_gaussians, generator=gen)
            if it <= cfg.densify_until and it % cfg.opacity_reset_every == 0:
                reset_opacity(params, opt)
        test_p = test_s = None
        if test_views and (it % cfg.eval_every == 0 or it == cfg.iterations):
            test_p, test_s = _evaluate(params, test_views, deg, bg, device, gs)
            history.append({"iteration": it, "test_psnr": test_p, "test_ssim": test_s,
                            "n_gaussians": int(params["means"].shape[0]),
                            "elapsed_s": time.perf_counter() - t0})
            write_json_atomic(log_path, history)
        if it % cfg.checkpoint_every == 0 or it == cfg.iterations:
            _save_checkpoint(out_dir, it, params, opt, stats, len(views))
        if progress is not None and (it % cfg.log_every == 0 or test_p is not None or it == cfg.iterations
                                     or densified or it % cfg.checkpoint_every == 0):
            el = time.perf_counter() - t0
            eta = el / (it - start) * (cfg.iterations - it)
            mse = float(((out["rgb"].detach().clamp(0, 1) - gt) ** 2).mean())
            progress(TrainProgress(it, cfg.iterations, float(loss.detach()), -10 * math.log10(max(mse, 1e-12)),
                                   int(params["means"].shape[0]), el, eta, test_p, test_s, densified))
    return to_cloud(params)
