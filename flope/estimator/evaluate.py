"""FloPE's Table I on a held-out plant: single-shot detection and 6-DoF pose accuracy, speed, size.

    from flope.estimator.evaluate import EvalConfig, evaluate_table1
    report = evaluate_table1("data/heldout_scene", "runs/table1", EvalConfig(views=100))

1. Views: a scene folder is rendered to a BOP dataset (``OUT/dataset``, 1280×720, simulated
   D405 depth; resumable, reused when the plan is unchanged); a BOP dataset folder is used as is.
2. Paths: **teacher** — the exact teacher (instances from the renderer's flower-id map, the
   stand-in for Grounding DINO + SAM on a rendered plant) -> the estimator; **student** — the
   YOLO11n-seg student (:class:`flope.detect.FlowerDetector`) -> the estimator. The same PoseNet
   serves both (as in the paper).
3. Matching: per view, predictions are matched one-to-one (Hungarian) to the ground-truth
   flowers by the distance of their 2D centres (at most ``match_px``); a ground-truth flower
   counts when it passes ``EvalConfig.visibility`` (:data:`flope.dataset.visibility.TABLE1_VISIBILITY`:
   visible fraction >= 0.3, >= 30 visible pixels at 1280 px wide, centre inside the image).
4. Metrics (FloPE's definitions, ``flope/detect``'s evaluation for 2D): detection error = 2D
   centre distance in pixels (at 1280×720); success < 20 px; translation error = distance of
   world positions (cm); rotation error = angle between facing directions (°); pose success =
   detection success and translation < 8 cm and rotation < 60°. Means and medians are over
   successful detections (the authors' code), rates over true flowers. Translation is also
   reported for depth-valid and depth-invalid flowers (apparent size, clipped to the depth
   around the mask) separately.
   FPS = frames / (detector + estimator seconds), one frame after the other; for the student
   path also ``fps_stream``: the same frames through ``Estimator.estimate_stream`` (the detector
   one frame ahead on a worker thread, so both cores work) and ``fps_stream_2det`` (two frames
   detected at once on two worker threads, ``detect_workers=2``), wall clock; model size = files on disk.

Writes ``OUT/table1.json``, ``OUT/table1.md``, ``OUT/hist_translation.png``, ``OUT/hist_rotation.png``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FlopeError
from ..dataset.visibility import TABLE1_VISIBILITY, VisibilityRule
from ..geometry.camera import REF_HEIGHT_PX, REF_WIDTH_PX
from ..io_utils import write_json_atomic, write_text_atomic

PAPER = {
    "teacher": {"det_err_px": 8.87, "det_success_pct": 93.47, "trans_err_cm": 3.02, "rot_err_deg": 29.78,
                "pose_success_pct": 65.43, "fps": 1.64, "fps_hw": "RTX 3090 Ti", "model_mb": 3860.0},
    "student": {"det_err_px": 8.97, "det_success_pct": 93.01, "trans_err_cm": 3.03, "rot_err_deg": 29.88,
                "pose_success_pct": 64.90, "fps": 15.5, "fps_hw": "RTX 3090 Ti", "fps_jetson": 3.45, "model_mb": 770.0},
}
TARGETS = {"trans_err_cm": 1.0, "rot_err_deg": 12.0, "pose_success_pct": 95.0, "fps": 15.0, "model_mb": 50.0}


@dataclass
class EvalConfig:
    views: int = 100
    seed: int = 1
    width: int = REF_WIDTH_PX
    height: int = REF_HEIGHT_PX
    success_px: float = 20.0        # at 1280×720
    match_px: float = 50.0          # at 1280×720
    trans_success_m: float = 0.08
    rot_success_deg: float = 60.0
    visibility: VisibilityRule = TABLE1_VISIBILITY   # which true flowers must be found
    max_views: int | None = None


def prepare_views(scene_or_dataset: str | Path, out_dir: str | Path, cfg: EvalConfig, progress=None):
    """A BopDataset of held-out views: the folder itself when it is a dataset, else rendered."""
    from ..dataset import BopDataset, RenderConfig, render_dataset

    p = Path(scene_or_dataset)
    if (p / "flope_dataset.json").exists() or (p / "synth").exists():
        return BopDataset(p)
    ds_dir = Path(out_dir) / "dataset"
    render_dataset(p, ds_dir, RenderConfig(views=cfg.views, seed=cfg.seed, width=cfg.width, height=cfg.height),
                   progress=progress)
    return BopDataset(ds_dir)


@dataclass
class _Acc:
    det_err: list = field(default_factory=list)      # per successful detection
    trans: list = field(default_factory=list)
    rot: list = field(default_factory=list)
    rot_net: list = field(default_factory=list)      # PoseNet alone
    depth_oriented: list = field(default_factory=list)
    depth_valid: list = field(default_factory=list)
    det_center_err: list = field(default_factory=list)  # detector's own centre, same flowers
    matched_err: list = field(default_factory=list)  # all matched (<= match_px)
    n_gt: int = 0
    n_pred: int = 0
    n_success_pose: int = 0
    seconds_detect: float = 0.0
    seconds_estimate: float = 0.0
    stage_ms: dict = field(default_factory=dict)
    n_views: int = 0


def _match_view(view, result, acc: _Acc, cfg: EvalConfig) -> None:
    from ..detect.matching import center_distances, hungarian

    scale = REF_WIDTH_PX / float(view.width)
    gts = [g for g in view.gts if g.px_count_visib > 0]
    is_true = np.array([cfg.visibility.is_true(g, view.height, view.width) for g in gts], bool)
    acc.n_gt += int(is_true.sum())
    ms = result.measurements
    acc.n_pred += len(ms)
    if not gts or not ms:
        return
    pc = np.array([m.center_px for m in ms])
    gc = np.array([g.center_px for g in gts])
    d = center_distances(pc, gc) * scale
    T = view.world_from_camera
    for r, c in hungarian(d, max_cost=cfg.match_px):
        if not is_true[c]:
            continue
        acc.matched_err.append(d[r, c])
        if d[r, c] >= cfg.success_px:
            continue
        g, m = gts[c], ms[r]
        p_true = T[:3, :3] @ g.t_camera_flower_m + T[:3, 3]
        te = float(np.linalg.norm(m.position_world - p_true)) if np.all(np.isfinite(m.position_world)) else np.inf
        zt = T[:3, :3] @ g.R_camera_flower[:, 2]
        re = float(np.degrees(np.arccos(np.clip(np.dot(m.facing_world, zt), -1, 1))))
        acc.det_err.append(d[r, c])
        acc.det_center_err.append(float(np.linalg.norm(m.center_px_detector - g.center_px) * scale))
        acc.trans.append(te)
        acc.rot.append(re)
        Rn = m.R_camera_flower_net if m.R_camera_flower_net is not None else m.R_camera_flower
        acc.rot_net.append(float(np.degrees(np.arccos(np.clip(np.dot(T[:3, :3] @ Rn[:, 2], zt), -1, 1)))))
        acc.depth_oriented.append(m.orientation_source != "net")
        acc.depth_valid.append(bool(m.depth_valid))
        if te < cfg.trans_success_m and re < cfg.rot_success_deg:
            acc.n_success_pose += 1


def _stats(x) -> dict:
    x = np.asarray([v for v in x if np.isfinite(v)], np.float64)
    if len(x) == 0:
        return {"n": 0, "mean": None, "median": None, "p90": None}
    return {"n": int(len(x)), "mean": float(x.mean()), "median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def _summary(acc: _Acc, model_bytes: int, cfg: EvalConfig) -> dict:
    tr = np.asarray(acc.trans, np.float64)
    dv = np.asarray(acc.depth_valid, bool)
    ro = np.asarray(acc.rot, np.float64)
    ok = (tr < cfg.trans_success_m) & (ro < cfg.rot_success_deg)      # pose successes
    sec = acc.seconds_detect + acc.seconds_estimate
    return {
        "n_views": acc.n_views, "n_true_flowers": acc.n_gt, "n_predictions": acc.n_pred,
        "n_detection_success": len(acc.det_err),
        "det_err_px": _stats(acc.det_err), "det_err_px_matched": _stats(acc.matched_err),
        "detector_center_err_px": _stats(acc.det_center_err),
        "det_success_pct": 100.0 * len(acc.det_err) / max(acc.n_gt, 1),
        "precision_pct": 100.0 * len(acc.det_err) / max(acc.n_pred, 1),
        "trans_err_cm": _stats(100 * tr), "trans_err_cm_depth_valid": _stats(100 * tr[dv]),
        "trans_err_cm_depth_invalid": _stats(100 * tr[~dv]), "depth_valid_pct": 100.0 * float(dv.mean()) if len(dv) else None,
        "rot_err_deg": _stats(acc.rot), "rot_err_deg_posenet_only": _stats(acc.rot_net),
        # the other reading of "means over successes": over the pose successes (< 8 cm, < 60°)
        "trans_err_cm_pose_success": _stats(100 * tr[ok]), "rot_err_deg_pose_success": _stats(ro[ok]),
        "rot_err_deg_depth_valid": _stats(ro[dv]) if len(dv) else _stats([]),
        "rot_err_deg_depth_invalid": _stats(ro[~dv]) if len(dv) else _stats([]),
        "depth_oriented_pct": 100.0 * float(np.mean(acc.depth_oriented)) if acc.depth_oriented else None,
        "pose_success_pct": 100.0 * acc.n_success_pose / max(acc.n_gt, 1),
        "pose_success_pct_of_detected": 100.0 * acc.n_success_pose / max(len(acc.det_err), 1),
        "fps": acc.n_views / sec if sec > 0 else None,
        "ms_per_frame": {"detect": 1e3 * acc.seconds_detect / max(acc.n_views, 1),
                         **{k: v / max(acc.n_views, 1) for k, v in acc.stage_ms.items()}},
        "model_mb": model_bytes / 1e6,
    }


def run_path(views, detect: Callable, estimator, cfg: EvalConfig, model_bytes: int, progress=None) -> tuple[dict, _Acc]:
    """Run one path (``detect(view) -> Detections``, then the estimator) over ``views``."""
    acc = _Acc()
    for i, view in enumerate(views):
        t0 = time.perf_counter()
        det = detect(view)
        t1 = time.perf_counter()
        res = estimator.estimate(view.rgb, view.depth_m, view.K, view.world_from_camera, detections=det)
        t2 = time.perf_counter()
        acc.seconds_detect += t1 - t0
        acc.seconds_estimate += t2 - t1
        for k, v in res.timings_ms.items():
            if k not in ("detect", "total"):
                acc.stage_ms[k] = acc.stage_ms.get(k, 0.0) + v
        acc.n_views += 1
        _match_view(view, res, acc, cfg)
        if progress:
            progress(i + 1)
    return _summary(acc, model_bytes, cfg), acc


def stream_fps(views, estimator, detect_workers: int = 1) -> float:
    """Frames per second of ``estimator.estimate_stream`` over ``views`` (wall clock): the
    detector ahead on ``detect_workers`` worker thread(s), the rest on this one (two cores)."""
    frames = [(v.rgb, v.depth_m, v.K, v.world_from_camera) for v in views]
    for _ in estimator.estimate_stream(frames[:2], detect_workers=detect_workers):  # warm-up
        pass
    t0 = time.perf_counter()
    n = sum(1 for _ in estimator.estimate_stream(frames, detect_workers=detect_workers))
    return n / max(time.perf_counter() - t0, 1e-9)


def _file_bytes(*paths) -> int:
    return int(sum(Path(p).stat().st_size for p in paths if p is not None and Path(p).exists()))


def evaluate_table1(scene_or_dataset: str | Path, out_dir: str | Path, cfg: EvalConfig = EvalConfig(),
                    posenet=None, detector_weights: str | Path | None = None,
                    backend: str = "auto", threads: int | None = None, paths: tuple[str, ...] = ("teacher", "student"),
                    log: Callable[[str], None] | None = print, models=None) -> dict:
    """Table I (see module doc). Returns the report (also written to ``out_dir``). ``models``: a
    model folder (:class:`~flope.models.ModelFolder` or its path; None: the committed default)
    whose PoseNet(s) and student (with its verifier and mask net) run; ``posenet`` (one PoseNet
    path or several, an ensemble) and ``detector_weights`` (a student checkpoint, its second
    stages then "auto") override the folder's."""
    from ..detect.teacher import ExactTeacher
    from ..models import resolve_models
    from ..pose.infer import model_files
    from .estimator import Estimator

    log = log or (lambda s: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = prepare_views(scene_or_dataset, out, cfg)
    idx = range(len(ds)) if cfg.max_views is None else range(min(len(ds), cfg.max_views))
    views = [ds[i] for i in idx]  # load once: the timing measures the estimator, not JPEG decoding
    folder = resolve_models(models)
    pose_models = posenet or folder.posenet_paths
    est = Estimator.default(model=pose_models, backend=backend, threads=threads, config=folder.estimator_config())
    files = model_files(pose_models, est.orienter.backend)
    pose_bytes = _file_bytes(*files)
    report = {"format": "flope.table1/1", "dataset": str(getattr(ds, "root", scene_or_dataset)), "config": asdict(cfg),
              "models": str(folder.root), "estimator_settings": dict(folder.estimator), "posenet": ", ".join(str(f) for f in files), "posenet_backend": est.orienter.backend, "paths": {}, "paper": PAPER,
              "targets": TARGETS, "notes": []}
    accs = {}
    if "teacher" in paths:
        teacher = ExactTeacher()
        log("teacher path (exact teacher from flower-id maps) ...")
        report["paths"]["teacher"], accs["teacher"] = run_path(views, teacher.label, est, cfg, pose_bytes)
        report["notes"].append("teacher = exact instances from the renderer's flower-id map (Grounding DINO + SAM "
                               "weights are not available offline); its FPS and size are those of PoseNet + mask lookup")
    if "student" in paths:
        try:
            from ..detect.detector import FlowerDetector

            det = (FlowerDetector(detector_weights, backend="onnx", threads=threads) if detector_weights is not None
                   else folder.build_detector(backend="onnx", threads=threads))
        except (FlopeError, FileNotFoundError, ImportError) as e:
            report["notes"].append(f"student path skipped: {e}")
            log(f"student path skipped: {e}")
        else:
            det_bytes = _file_bytes(det.weights)
            for v in (det.verifier, det.mask_net):   # the second stages are the student's too
                if v is not None and v.path is not None:
                    det_bytes += _file_bytes(v.path.with_suffix(".onnx") if v.backend == "onnx" else v.path)
            log(f"student path ({det.weights}{' + verifier ' + str(det.verifier.path) if det.verifier else ''}"
                f"{' + mask net ' + str(det.mask_net.path) if det.mask_net else ''}) ...")
            fn = lambda view: det.detect(view.rgb)  # noqa: E731
            report["paths"]["student"], accs["student"] = run_path(views, fn, est, cfg, pose_bytes + det_bytes)
            report["student_detector"] = str(det.weights)
            report["student_verifier"] = str(det.verifier.path) if det.verifier is not None else None
            report["student_mask_net"] = str(det.mask_net.path) if det.mask_net is not None else None
            streamer = Estimator(est.orienter, det, est.config)
            report["paths"]["student"]["fps_stream"] = stream_fps(views, streamer)
            if det.thread_safe:
                report["paths"]["student"]["fps_stream_2det"] = stream_fps(views, streamer, detect_workers=2)
    write_json_atomic(out / "table1.json", _jsonable(report))
    md = format_table1(report)
    write_text_atomic(out / "table1.md", md + "\n")
    _histograms(accs, out)
    log(md)
    return report


#: the estimator settings ``choose_estimator_settings`` compares (a model folder's ``estimator``)
ESTIMATOR_CANDIDATES = ({"orientation": "depth+net", "cup_sign": True},
                        {"orientation": "depth+net", "cup_sign": False},
                        {"orientation": "net"})


def choose_estimator_settings(views, orienter, cfg: EvalConfig = EvalConfig(),
                              candidates=ESTIMATOR_CANDIDATES) -> dict:
    """The estimator settings (a model folder's ``estimator`` field) with the lowest mean
    rotation error on ``views`` (validation views of the plant, never the test ones), on the
    exact teacher's detections so only the orientation differs. Returns ``{"chosen": settings,
    "candidates": [{"settings", "rot_mean_deg", "rot_median_deg", "pose_success_pct"}, ...]}``."""
    from ..detect.teacher import ExactTeacher
    from ..models.folder import estimator_config
    from .estimator import Estimator

    teacher = ExactTeacher()
    dets = [teacher.label(v) for v in views]
    by_id = {id(v): d for v, d in zip(views, dets)}
    rows = []
    for c in candidates:
        s, _ = run_path(views, lambda v: by_id[id(v)], Estimator(orienter, None, estimator_config(c)), cfg, 0)
        r = s.get("rot_err_deg") or {}
        rows.append({"settings": dict(c), "rot_mean_deg": r.get("mean"), "rot_median_deg": r.get("median"),
                     "pose_success_pct": s.get("pose_success_pct")})
    ok = [r for r in rows if r["rot_mean_deg"] is not None and np.isfinite(r["rot_mean_deg"])]
    best = min(ok, key=lambda r: r["rot_mean_deg"]) if ok else rows[0]
    return {"chosen": best["settings"], "candidates": _jsonable(rows)}


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def _f(x, fmt="{:.2f}") -> str:
    return "–" if x is None else fmt.format(x)


def format_table1(report: dict) -> str:
    """Markdown Table I: ours (teacher, student) beside the paper's."""
    P = report["paths"]
    cols = [k for k in ("teacher", "student") if k in P]
    head = "| | " + " | ".join(f"ours: {c}" for c in cols) + " | paper: teacher | paper: student | target |"
    lines = [head, "|---" * (len(cols) + 4) + "|"]

    def row(name, fn, pkey, tkey=None, pfmt="{:.2f}"):
        vals = [fn(P[c]) for c in cols]
        pt = PAPER["teacher"].get(pkey)
        ps = PAPER["student"].get(pkey)
        tg = TARGETS.get(tkey or pkey)
        lines.append(f"| {name} | " + " | ".join(vals) + f" | {_f(pt, pfmt)} | {_f(ps, pfmt)} | {'' if tg is None else tg} |")

    row("2D detection error (px), mean", lambda s: _f(s["det_err_px"]["mean"]), "det_err_px")
    row("2D detection error (px), median", lambda s: _f(s["det_err_px"]["median"]), "-")
    row("2D detection success (%)", lambda s: _f(s["det_success_pct"]), "det_success_pct")
    row("3D translation error (cm), mean", lambda s: _f(s["trans_err_cm"]["mean"]), "trans_err_cm")
    row("3D translation error (cm), median", lambda s: _f(s["trans_err_cm"]["median"]), "-")
    row("  depth-valid flowers: mean / median (n)", lambda s: f"{_f(s['trans_err_cm_depth_valid']['mean'])} / "
        f"{_f(s['trans_err_cm_depth_valid']['median'])} ({s['trans_err_cm_depth_valid']['n']})", "-")
    row("  depth-invalid flowers: mean / median (n)", lambda s: f"{_f(s['trans_err_cm_depth_invalid']['mean'])} / "
        f"{_f(s['trans_err_cm_depth_invalid']['median'])} ({s['trans_err_cm_depth_invalid']['n']})", "-")
    row("3D rotation error (°), mean", lambda s: _f(s["rot_err_deg"]["mean"]), "rot_err_deg")
    row("3D rotation error (°), median", lambda s: _f(s["rot_err_deg"]["median"]), "-")
    row("  PoseNet alone (no depth refinement): mean / median", lambda s: f"{_f(s['rot_err_deg_posenet_only']['mean'])} / "
        f"{_f(s['rot_err_deg_posenet_only']['median'])}", "-")
    row("  depth-valid / depth-invalid flowers: mean", lambda s: f"{_f(s['rot_err_deg_depth_valid']['mean'])} / "
        f"{_f(s['rot_err_deg_depth_invalid']['mean'])}", "-")
    row("3D success (%) (<8 cm, <60°)", lambda s: _f(s["pose_success_pct"]), "pose_success_pct")
    row("  over the pose successes only: translation (cm) / rotation (°), mean",
        lambda s: f"{_f(s['trans_err_cm_pose_success']['mean'])} / {_f(s['rot_err_deg_pose_success']['mean'])}"
        if "trans_err_cm_pose_success" in s else "-", "-")
    row("FPS (this machine, 2 CPU cores; paper: RTX 3090 Ti)", lambda s: _f(s["fps"], "{:.1f}"), "fps", pfmt="{:.2f}")
    row("  streamed: detector one frame ahead on the second core", lambda s: _f(s.get("fps_stream"), "{:.1f}"), "-")
    row("  streamed: two frames detected at once (detect_workers=2)", lambda s: _f(s.get("fps_stream_2det"), "{:.1f}"), "-")
    row("Model size (MB)", lambda s: _f(s["model_mb"], "{:.1f}"), "model_mb", pfmt="{:.0f}")
    n = {c: P[c]["n_true_flowers"] for c in cols}
    lines.append("")
    lines.append(f"Views: {P[cols[0]]['n_views'] if cols else 0}; true flowers per path: {n}. "
                 "Means/medians over successful detections; rates over true flowers.")
    for note in report.get("notes", []):
        lines.append(f"- {note}")
    return "\n".join(lines)


def _histograms(accs: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for key, unit, scale, bins, fname in (("trans", "cm", 100.0, np.linspace(0, 10, 41), "hist_translation.png"),
                                          ("rot", "degrees", 1.0, np.linspace(0, 90, 46), "hist_rotation.png")):
        fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
        for name, acc in accs.items():
            x = np.asarray(getattr(acc, key), np.float64) * scale
            x = x[np.isfinite(x)]
            if len(x):
                ax.hist(np.clip(x, bins[0], bins[-1]), bins=bins, alpha=0.55,
                        label=f"{name} (median {np.median(x):.2f})")
        ax.set_xlabel(f"{'translation' if key == 'trans' else 'rotation (facing)'} error ({unit})")
        ax.set_ylabel("flowers")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / fname)
        plt.close(fig)
