"""What ``flope fit`` does, as typed nested dataclasses (one field, one line, its unit).

``FitConfig()`` is the per-plant recipe of the committed models, shortened to one budget;
``FitConfig.smoke()`` a run of a few minutes on tiny renders (tests, checking an install).
``flope fit --config FILE`` reads a JSON object of fields to change (nested like the
dataclasses, e.g. ``{"detector": {"imgsz": 640}}``); every field is checked, nothing is evaluated.
"""

from __future__ import annotations

import math
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Optional

from ..errors import FlopeError, FormatError

STAGES = ("render", "detector", "tune", "verifier", "mask_net", "posenet", "eval", "write")
DEVICES = ("auto", "cpu", "cuda")


@dataclass
class RenderSetsConfig:
    width: int = 1280                # image width of every render, px
    height: int = 720                # image height of every render, px
    workers: int = 0                 # render processes (0: one per CPU core, at most 8)
    train_seed: int = 100            # camera seed of the training render
    val_seed: int = 200              # camera seed of the validation render (picks thresholds)
    test_seed: int = 300             # camera seed of the Table I test render(s) (only measures)
    probe_views: int = 3             # views rendered first to measure the seconds per view
    train_share: float = 0.70        # share of the sized views that go to the training render
    val_share: float = 0.12          # share that goes to the validation render
    test_share: float = 0.18         # share for Table I (split between the plant and --test-scene)
    min_train_views: int = 40        # fewest training views, whatever the budget
    min_val_views: int = 12          # fewest validation views
    min_test_views: int = 12         # fewest views of each test render
    max_train_views: int = 3000      # most training views
    max_val_views: int = 200         # most validation views
    max_test_views: int = 200        # most views of each test render
    train_views: Optional[int] = None  # fixed training views (None: sized from the budget)
    val_views: Optional[int] = None    # fixed validation views (None: sized from the budget)
    test_views: Optional[int] = None   # fixed views per test render (None: sized from the budget)


@dataclass
class BudgetConfig:
    render: float = 0.17             # share of --hours for rendering the three sets
    detector: float = 0.50           # share for the student detector's training (its F1 still rises with epochs)
    tune: float = 0.04               # share for its input size and score / NMS thresholds
    verifier: float = 0.04           # share for the verifier (sized by views and epochs, not by its share)
    mask_net: float = 0.03           # share for the mask net (likewise)
    posenet: float = 0.17            # share for PoseNet
    eval: float = 0.05               # share for Table I (new models and the committed ones)

    def shares(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


@dataclass
class DetectorFitConfig:
    imgsz: int = 576                 # training image size (long side), px; the tune stage picks the inference size
    batch: int = 0                   # images per batch (0: 8 on CPU, 32 on CUDA)
    epochs: Optional[int] = None     # fixed epochs (None: as many as the budget allows, Ultralytics time=)
    train_fraction_of_budget: float = 0.90  # share of the stage's seconds given to Ultralytics' time=
    optimizer: str = "AdamW"         # Ultralytics optimizer (fine-tuning from the committed student)
    lr: float = 0.0012               # initial learning rate (Ultralytics lr0)
    warmup_epochs: float = 0.3       # Ultralytics warm-up epochs
    close_mosaic: int = 2            # last epochs without mosaic augmentation
    cache: bool = True               # keep the resized training images in RAM
    loader_workers: int = -1         # data-loader processes (-1: 2 on CPU, 8 on CUDA)
    amp: bool = True                 # mixed precision on CUDA (bfloat16 where the GPU has it, else fp16)
    start_from: Optional[str] = None  # flope detector checkpoint to fine-tune (None: the committed student)


@dataclass
class TuneFitConfig:
    max_views: Optional[int] = None  # validation views the thresholds are chosen on (None: all)
    imgsz_steps: int = 2             # inference sizes tried above the training size (0: that size only)
    imgsz_step: int = 128            # px between the sizes tried: 576, 704, 832 for the default
    imgsz_f1_margin: float = 0.005   # a larger (slower) size is taken only when its F1 beats the smaller ones' by this


@dataclass
class VerifierFitConfig:
    epochs: int = 12                 # epochs of each of its two trainings
    max_views: Optional[int] = None  # training views whose candidates it learns (None: all)
    candidate_conf: float = 0.02     # student score above which candidates are verified


@dataclass
class MaskNetFitConfig:
    epochs: int = 8                  # training epochs
    max_views: Optional[int] = None  # training views whose detections it learns (None: all)
    max_samples: Optional[int] = None  # most training detections (None: all)


@dataclass
class PoseNetFitConfig:
    epochs: int = 400                # most epochs: the number is sized to the stage's budget (the best epoch is kept)
    lr: float = 0.001                # peak learning rate (one-cycle), lower than from scratch
    batch: int = 64                  # crops per batch
    masks: str = "both"              # crop masks: exact, detector (the new student's) or both
    mask_jitter_px: int = 3          # random erode / dilate of the crop masks, crop px
    mask_warp_prob: float = 0.6      # share of crops whose mask is bent by a smooth random field
    mask_warp_px: float = 8.0        # amplitude of that field, crop px
    train_fraction_of_budget: float = 0.75  # share of the stage's seconds given to the epochs (the rest: crops)
    start_from: Optional[str] = None  # PoseNet .pt (with .json) to fine-tune (None: the committed posenet.pt)


@dataclass
class EvalFitConfig:
    compare_default: bool = True     # also run Table I with the committed default models
    max_views: Optional[int] = None  # test views evaluated (None: all)


@dataclass
class FitConfig:
    hours: float = 1.5               # wall-time budget of the whole fit, hours
    device: str = "auto"             # auto (CUDA when torch sees a GPU), cpu or cuda
    seed: int = 0                    # seed of every training stage (data order, initialisation)
    threads: int = 0                 # CPU threads per network (0: the CPU count, at most 8)
    render: RenderSetsConfig = field(default_factory=RenderSetsConfig)     # the three renders
    budget: BudgetConfig = field(default_factory=BudgetConfig)             # --hours split over the stages
    detector: DetectorFitConfig = field(default_factory=DetectorFitConfig)
    tune: TuneFitConfig = field(default_factory=TuneFitConfig)
    verifier: VerifierFitConfig = field(default_factory=VerifierFitConfig)
    mask_net: MaskNetFitConfig = field(default_factory=MaskNetFitConfig)
    posenet: PoseNetFitConfig = field(default_factory=PoseNetFitConfig)
    eval: EvalFitConfig = field(default_factory=EvalFitConfig)

    @classmethod
    def smoke(cls, hours: float = 0.05) -> "FitConfig":
        """Every stage on tiny renders (320×240, a handful of views), one epoch each: minutes on
        two CPU cores. Checks the pipeline, not the models."""
        return cls(hours=hours, threads=2,
                   render=RenderSetsConfig(width=320, height=240, workers=1, probe_views=2, train_views=8,
                                           val_views=4, test_views=3, min_train_views=2, min_val_views=2,
                                           min_test_views=2),
                   detector=DetectorFitConfig(imgsz=160, batch=4, epochs=1, cache=False, loader_workers=0,
                                              close_mosaic=0),
                   tune=TuneFitConfig(imgsz_steps=1, imgsz_step=64),
                   verifier=VerifierFitConfig(epochs=1), mask_net=MaskNetFitConfig(epochs=1),
                   posenet=PoseNetFitConfig(epochs=1, batch=16))

    def validate(self) -> None:
        """A :class:`~flope.errors.FlopeError` naming the first field out of range."""
        def bad(name: str, problem: str):
            raise FlopeError(f"FitConfig.{name}: {problem}")

        if not (isinstance(self.hours, (int, float)) and math.isfinite(self.hours) and 0 < self.hours <= 1000):
            bad("hours", f"must be a number of hours in (0, 1000], got {self.hours!r}")
        if self.device not in DEVICES:
            bad("device", f"must be one of {', '.join(DEVICES)}, got {self.device!r}")
        r = self.render
        for k in ("width", "height"):
            if not 32 <= getattr(r, k) <= 8192:
                bad(f"render.{k}", f"must be in 32..8192 px, got {getattr(r, k)}")
        if len({r.train_seed, r.val_seed, r.test_seed}) != 3:
            bad("render.val_seed", "the training, validation and test renders need three different seeds")
        for k in ("train_share", "val_share", "test_share"):
            if not 0 < getattr(r, k) <= 1:
                bad(f"render.{k}", f"must be in (0, 1], got {getattr(r, k)}")
        for kind in ("train", "val", "test"):
            lo, hi, fixed = (getattr(r, f"min_{kind}_views"), getattr(r, f"max_{kind}_views"),
                             getattr(r, f"{kind}_views"))
            if not 1 <= lo <= hi:
                bad(f"render.min_{kind}_views", f"must be at least 1 and at most max_{kind}_views ({hi}), got {lo}")
            if fixed is not None and fixed < 1:
                bad(f"render.{kind}_views", f"must be at least 1, got {fixed}")
        if r.probe_views < 1 or r.workers < 0:
            bad("render.probe_views" if r.probe_views < 1 else "render.workers", "out of range")
        shares = self.budget.shares()
        for k, v in shares.items():
            if not 0 < v < 1:
                bad(f"budget.{k}", f"must be a share in (0, 1), got {v}")
        if abs(sum(shares.values()) - 1.0) > 1e-6:
            bad("budget", f"the shares must add up to 1, they add up to {sum(shares.values()):.4f}")
        d = self.detector
        if not 32 <= d.imgsz <= 4096 or d.imgsz % 32:
            bad("detector.imgsz", f"must be a multiple of 32 in 32..4096, got {d.imgsz}")
        t = self.tune
        if t.imgsz_steps < 0:
            bad("tune.imgsz_steps", f"must be at least 0, got {t.imgsz_steps}")
        if t.imgsz_steps and (t.imgsz_step < 32 or t.imgsz_step % 32):
            bad("tune.imgsz_step", f"must be a positive multiple of 32, got {t.imgsz_step}")
        if d.imgsz + t.imgsz_steps * t.imgsz_step > 4096:
            bad("tune.imgsz_steps", f"the largest size tried, {d.imgsz + t.imgsz_steps * t.imgsz_step} px, is over 4096")
        if not 0 <= t.imgsz_f1_margin < 1:
            bad("tune.imgsz_f1_margin", f"must be in [0, 1), got {t.imgsz_f1_margin}")
        if d.epochs is not None and d.epochs < 1:
            bad("detector.epochs", f"must be at least 1 (or null), got {d.epochs}")
        for name, frac in (("detector", d.train_fraction_of_budget), ("posenet", self.posenet.train_fraction_of_budget)):
            if not 0 < frac <= 1:
                bad(f"{name}.train_fraction_of_budget", f"must be in (0, 1], got {frac}")
        for name in ("verifier", "mask_net", "posenet"):
            if getattr(self, name).epochs < 1:
                bad(f"{name}.epochs", "must be at least 1")
        if self.posenet.masks not in ("exact", "detector", "both"):
            bad("posenet.masks", f"must be exact, detector or both, got {self.posenet.masks!r}")
        for name, p in (("detector.start_from", d.start_from), ("posenet.start_from", self.posenet.start_from)):
            if p is not None and not Path(p).is_file():
                bad(name, f"{p}: no such file")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, obj: Any, path: str | Path | None = None, base: Optional["FitConfig"] = None) -> "FitConfig":
        """``base`` (default: ``FitConfig()``) with the fields of the JSON object ``obj`` changed;
        a :class:`~flope.errors.FormatError` naming ``path`` and the field for an unknown field or
        a value of the wrong type."""
        cfg = _merge(base or cls(), obj, path, "")
        cfg.validate()
        return cfg


def _merge(dc, obj: Any, path, prefix: str):
    if not isinstance(obj, dict):
        raise FormatError(path, prefix.rstrip(".") or "<root>", "must be a JSON object")
    hints = typing.get_type_hints(type(dc))
    names = {f.name for f in fields(dc)}
    changes = {}
    for k, v in obj.items():
        name = f"{prefix}{k}"
        if k not in names:
            raise FormatError(path, name, "unknown field")
        cur = getattr(dc, k)
        if is_dataclass(cur):
            changes[k] = _merge(cur, v, path, f"{name}.")
        else:
            changes[k] = _scalar(hints[k], v, path, name)
    return replace(dc, **changes)


def _scalar(hint, v, path, name: str):
    args = typing.get_args(hint)
    optional = type(None) in args
    base = next((a for a in args if a is not type(None)), hint) if args else hint
    if v is None:
        if optional:
            return None
        raise FormatError(path, name, "must not be null")
    if base is bool:
        ok = isinstance(v, bool)
    elif base is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif base is float:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        v = float(v) if ok else v
    elif base is str:
        ok = isinstance(v, str) and len(v) <= 4096
    else:  # pragma: no cover - every field is one of the four
        ok = False
    if not ok:
        raise FormatError(path, name, f"expected {'null or ' if optional else ''}{base.__name__}, got {v!r}"[:200])
    return v


def config_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted names of the fields whose values differ between two ``FitConfig.to_json()`` dicts."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += config_differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}")
    return out
