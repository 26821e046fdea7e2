"""Training PoseNet on rectified crops of a rendered BOP dataset (library call behind
``flope train pose``).

    from flope.pose.train import TrainConfig, train_posenet
    report = train_posenet("data/train_ds", "out/posenet", TrainConfig(epochs=40))

Loss: the twist-free chordal distance (:func:`flope.pose.rotations.symmetric_chordal_loss`)
plus ``center_weight`` × the smooth-L1 error of the 2D centre offset. Validation: the last
``val_fraction`` of the views (never seen in training), or a separate dataset.
Writes ``OUT/posenet.pt`` (state_dict), ``OUT/posenet.json`` (config, command, metrics,
history), ``OUT/posenet.onnx`` (``export_onnx``).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import FlopeError
from ..io_utils import write_json_atomic
from .data import AugmentConfig, CropBank, CropTrainSet, build_crop_bank
from .model import PoseNet, PoseNetConfig, count_parameters, decode_output
from .rotations import facing_angle_deg_torch, symmetric_chordal_loss

MODEL_FORMAT = "flope.posenet/1"


@dataclass
class TrainConfig:
    model: PoseNetConfig = field(default_factory=PoseNetConfig)
    aug: AugmentConfig = field(default_factory=AugmentConfig)
    epochs: int = 80
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    center_weight: float = 2.0
    val_fraction: float = 0.1
    store_size: int = 160
    store_margin: float = 2.0
    min_visib_fract: float = 0.3
    min_pixels: int = 60
    seed: int = 0
    threads: int = 1  # torch CPU threads; >1 is catastrophically slow on oversubscribed cores (OpenMP spin)
    max_minutes: float | None = None
    # with max_minutes: the number of epochs is chosen so the one-cycle schedule spans
    # max_minutes (the time per epoch measured on the first batches), at most ``epochs``: the
    # learning rate then anneals within the budget instead of being cut off mid-cycle
    epochs_to_fit_minutes: bool = False
    pretrained_path: str | None = None    # start from: a flope PoseNet (.pt + .json) or ImageNet ResNet-18 (width 64)
    # which masks the crops are cut with: "exact" (the renderer's labels), "detector" (the
    # student detector's own boxes and masks of the flowers it finds: what PoseNet gets behind
    # it at inference) or "both" (the two crop sets together)
    mask_source: str = "exact"
    detector_weights: str | None = None   # None: the committed student


def pick_device(device: str | None = None) -> torch.device:
    if device:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _dataset_root(dataset) -> Path:
    """The folder of a dataset given as a path or as a :class:`~flope.dataset.BopDataset`
    (a ``Path`` has a ``root`` attribute of its own, "/": not that one)."""
    return Path(dataset) if isinstance(dataset, (str, Path)) else Path(dataset.root)


def _bank_for(dataset, cfg: TrainConfig, cache_dir: Path | None, log) -> CropBank:
    """The crop bank of ``dataset`` for ``cfg.mask_source`` (cached per source in ``cache_dir``)."""
    if cfg.mask_source not in ("exact", "detector", "both"):
        raise FlopeError(f"TrainConfig.mask_source must be 'exact', 'detector' or 'both', got {cfg.mask_source!r}")
    root = _dataset_root(dataset)
    tag = f"s{cfg.store_size}_m{cfg.store_margin}_v{cfg.min_visib_fract}_p{cfg.min_pixels}"
    banks = []
    for src in (("exact", "detector") if cfg.mask_source == "both" else (cfg.mask_source,)):
        detect, name = None, f"{root.name}_{tag}.npz"
        if src == "detector":
            from ..detect.checkpoint import DEFAULT_WEIGHTS, _file_hash
            from ..detect.detector import FlowerDetector

            w = Path(cfg.detector_weights or DEFAULT_WEIGHTS)
            if not w.exists():
                raise FlopeError(f"{w}: detector weights not found (TrainConfig.detector_weights)")
            det = FlowerDetector(w, backend="onnx", threads=cfg.threads)
            # the cache is the crops of this detector with the second stages it loads (verifier, mask net)
            stages = [x.path for x in (det.verifier, det.mask_net) if x is not None and x.path is not None]
            key = _file_hash(w)[:12] + "".join("-" + _file_hash(Path(p))[:8] for p in stages)
            name = f"{root.name}_{tag}_det-{w.stem}-{key}.npz"

            def detect(view, _det=det):
                return _det.detect(view.rgb)
        cache = cache_dir / name if cache_dir is not None else None
        if cache is not None and cache.exists():
            log(f"crop cache {cache}")
            banks.append(CropBank.load(cache))
            continue
        log(f"crops from {'the exact labels' if src == 'exact' else 'detector ' + str(w)} ...")
        bank = build_crop_bank(dataset, cfg.store_size, cfg.store_margin, cfg.min_visib_fract, cfg.min_pixels, log=log,
                               detect=detect)
        if cache is not None:
            bank.save(cache)
        banks.append(bank)
    return banks[0] if len(banks) == 1 else CropBank.concat(banks)


@torch.no_grad()
def evaluate_bank(model: PoseNet, bank: CropBank, device=None, batch_size: int = 256) -> dict:
    """Facing-angle error (degrees) and centre error (crop px) of nominal crops of ``bank``."""
    from .data import render_sample

    model.eval()
    dev = device or next(model.parameters()).device
    cfg = model.cfg
    errs, cerr = [], []
    for s in range(0, len(bank), batch_size):
        items = [render_sample(bank, i, cfg.crop_size, cfg.crop_margin, None, AugmentConfig.none())
                 for i in range(s, min(len(bank), s + batch_size))]
        x = torch.from_numpy(np.stack([it[0] for it in items])).permute(0, 3, 1, 2).float().div(255).to(dev)
        R_t = torch.from_numpy(np.stack([it[1] for it in items])).float()
        off_t = torch.from_numpy(np.stack([it[2] for it in items])).float()
        R_p, off_p = decode_output(model(x).cpu(), cfg.representation)
        errs.append(facing_angle_deg_torch(R_p, R_t).numpy())
        cerr.append(((off_p - off_t).norm(dim=1) * cfg.crop_size / 2).numpy())
    e = np.concatenate(errs) if errs else np.zeros(0)
    c = np.concatenate(cerr) if cerr else np.zeros(0)
    return {"n": int(len(e)), "rot_mean_deg": float(e.mean()) if len(e) else None,
            "rot_median_deg": float(np.median(e)) if len(e) else None,
            "rot_p90_deg": float(np.percentile(e, 90)) if len(e) else None,
            "rot_lt15_frac": float((e < 15).mean()) if len(e) else None,
            "center_mean_crop_px": float(c.mean()) if len(c) else None}


def epochs_for_minutes(model, loader, val_bank, cfg: TrainConfig, dev, probe_batches: int = 4) -> int:
    """How many epochs fit in ``cfg.max_minutes``: a few training batches (forward and backward,
    no optimiser step, gradients cleared: the model is unchanged) and one validation pass are
    timed, and scaled by the batches per epoch; between 1 and ``cfg.epochs``. The model's state
    (weights and normalisation statistics) is as before."""
    import torch

    saved = {k: v.detach().clone() for k, v in model.state_dict().items()}
    n = min(probe_batches, len(loader))
    t0 = time.perf_counter()
    model.train()
    for k, (x, R_t, off_t) in enumerate(loader):
        if k >= n:
            break
        R_p, off_p = decode_output(model(x.to(dev)), cfg.model.representation)
        loss = symmetric_chordal_loss(R_p, R_t.to(dev)).mean() + cfg.center_weight * \
            torch.nn.functional.smooth_l1_loss(off_p, off_t.to(dev), beta=0.05)
        loss.backward()
        model.zero_grad(set_to_none=True)
    per_batch = (time.perf_counter() - t0) / max(n, 1)
    t1 = time.perf_counter()
    if len(val_bank):
        evaluate_bank(model, val_bank, dev)
    per_epoch = per_batch * len(loader) + (time.perf_counter() - t1)
    model.load_state_dict(saved)
    return int(np.clip(math.floor(cfg.max_minutes * 60.0 / max(per_epoch, 1e-6)), 1, cfg.epochs))


def train_posenet(dataset, out_dir: str | Path, cfg: TrainConfig = TrainConfig(), val_dataset=None,
                  cache_dir: str | Path | None = None, device: str | None = None, command: str | None = None,
                  log: Callable[[str], None] | None = print, extra_datasets=()) -> dict:
    """Train PoseNet on ``dataset`` (BopDataset or path); write the model to ``out_dir``; return the report.
    ``extra_datasets``: more BOP datasets (e.g. renders of other plants) whose crops all train;
    validation stays on ``dataset``'s last views (or ``val_dataset``)."""
    log = log or (lambda s: None)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(max(1, cfg.threads))
    dev = pick_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache_dir) if cache_dir else None
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
    root = _dataset_root(dataset)
    bank = _bank_for(dataset, cfg, cache, log)
    if len(bank) == 0:
        raise FlopeError(f"{root}: no flower has visib_fract >= {cfg.min_visib_fract} and >= {cfg.min_pixels} px")
    if val_dataset is not None:
        val_bank = _bank_for(val_dataset, cfg, cache, log)
        train_bank = bank
    else:
        views = np.unique(bank.view_ids)
        n_val = int(round(cfg.val_fraction * len(views)))
        val_views = views[len(views) - n_val:] if n_val else views[:0]
        is_val = np.isin(bank.view_ids, val_views)
        train_bank, val_bank = bank.subset(~is_val), bank.subset(is_val)
    for j, extra in enumerate(extra_datasets):
        eb = _bank_for(extra, cfg, cache, log)
        # view ids of another dataset must not collide with the first one's (or each other's)
        eb.view_ids = eb.view_ids + 10_000_000 * (j + 1)
        train_bank = CropBank.concat([train_bank, eb])
    log(f"train crops {len(train_bank)}, val crops {len(val_bank)}")
    model = PoseNet(cfg.model).to(dev)
    if cfg.pretrained_path:
        load_pretrained(model, cfg.pretrained_path)
    ds = CropTrainSet(train_bank, cfg.model.crop_size, cfg.model.crop_margin, cfg.aug, cfg.seed)
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.batch_size, shuffle=True, num_workers=0, drop_last=len(ds) > cfg.batch_size)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n_epochs = cfg.epochs
    if cfg.epochs_to_fit_minutes and cfg.max_minutes:
        n_epochs = epochs_for_minutes(model, loader, val_bank, cfg, dev)
        log(f"epochs sized to {cfg.max_minutes:.1f} min: {n_epochs} (at most {cfg.epochs})")
    steps = max(1, n_epochs * len(loader))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps, pct_start=0.1)
    history = []
    t0 = time.perf_counter()
    best = (math.inf, None)
    stopped_early = False
    for ep in range(n_epochs):
        ds.epoch = ep
        model.train()
        tl, tn = 0.0, 0
        for x, R_t, off_t in loader:
            x, R_t, off_t = x.to(dev), R_t.to(dev), off_t.to(dev)
            R_p, off_p = decode_output(model(x), cfg.model.representation)
            l_rot = symmetric_chordal_loss(R_p, R_t).mean()
            l_c = torch.nn.functional.smooth_l1_loss(off_p, off_t, beta=0.05)
            loss = l_rot + cfg.center_weight * l_c
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            tl += float(loss.detach()) * len(x)
            tn += len(x)
        vm = evaluate_bank(model, val_bank, dev) if len(val_bank) else {}
        rec = {"epoch": ep + 1, "train_loss": tl / max(tn, 1), "seconds": time.perf_counter() - t0, **vm}
        history.append(rec)
        log(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rec.items()}))
        score = vm.get("rot_mean_deg") if vm else rec["train_loss"]
        if score is not None and score < best[0]:
            best = (score, {k: v.detach().cpu().clone() for k, v in model.state_dict().items()})
        if cfg.max_minutes and (time.perf_counter() - t0) / 60 > cfg.max_minutes and ep + 1 < n_epochs:
            log(f"stopping after {ep + 1} epochs: max_minutes={cfg.max_minutes}")
            stopped_early = True
            break
    if best[1] is not None:
        model.load_state_dict(best[1])
    model.eval()
    final = evaluate_bank(model, val_bank, dev) if len(val_bank) else {}
    path = out / "posenet.pt"
    torch.save({k: v.cpu() for k, v in model.state_dict().items()}, path)
    report = {
        "format": MODEL_FORMAT, "model": cfg.model.to_json(), "train": _cfg_json(cfg),
        "dataset": str(root), "extra_datasets": [str(_dataset_root(e)) for e in extra_datasets],
        "val_dataset": str(_dataset_root(val_dataset)) if val_dataset is not None else None,
        "n_train_crops": int(len(train_bank)), "n_val_crops": int(len(val_bank)), "parameters": count_parameters(model),
        "val": final, "history": history, "train_seconds": time.perf_counter() - t0, "stopped_early": stopped_early,
        "epochs_planned": n_epochs,
        "command": command or " ".join(sys.argv), "torch": torch.__version__,
    }
    try:
        export_onnx(model, out / "posenet.onnx")
        report["onnx"] = "posenet.onnx"
    except (RuntimeError, ImportError, ValueError) as e:  # ONNX export is optional
        report["onnx_error"] = f"{type(e).__name__}: {e}"
    report["size_bytes"] = {p.name: p.stat().st_size for p in out.glob("posenet.*") if p.suffix in (".pt", ".onnx")}
    write_json_atomic(out / "posenet.json", report)
    log(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); val {final}")
    return report


def load_pretrained(model: PoseNet, path: str | Path) -> None:
    """Start ``model`` from ``path``: a flope PoseNet (a ``.pt`` with its ``.json`` sidecar, loaded
    by :meth:`flope.pose.infer.Orienter.load`; its architecture must be ``model``'s) or, without a
    sidecar, torchvision ResNet-18 ImageNet weights (``width=64`` only)."""
    from .infer import Orienter, model_paths

    pt, js, _ = model_paths(path)
    if not js.is_file():
        model.load_imagenet(path)
        return
    src = Orienter.load(pt, backend="torch")
    if src.cfg != model.cfg:
        raise FlopeError(f"{pt}: a PoseNet of another architecture ({src.cfg}) than the one to train "
                         f"({model.cfg}); set TrainConfig.model to the config in {js.name}")
    model.load_state_dict(src._model.state_dict())


def _cfg_json(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    d["model"] = cfg.model.to_json()
    return d


def export_onnx(model: PoseNet, path: str | Path, opset: int = 17) -> Path:
    """Export the raw network (features, not yet projected to SO(3)) with a dynamic batch axis."""
    path = Path(path)
    model = model.eval().cpu()
    s = model.cfg.crop_size
    x = torch.zeros(1, 3, s, s)
    from ..io_utils import atomic_path

    with atomic_path(path) as tmp, torch.no_grad():
        torch.onnx.export(model, (x,), str(tmp), input_names=["crops"], output_names=["features"],
                          dynamic_axes={"crops": {0: "n"}, "features": {0: "n"}}, opset_version=opset, dynamo=False)
    return path
