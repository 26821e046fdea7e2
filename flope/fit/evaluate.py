"""The last two stages of a fit: Table I with the new models (and with the committed default
models, "without fit", for comparison), then the model folder itself.

``eval`` runs :func:`flope.estimator.evaluate.evaluate_table1` on the test render of the plant
(and of ``--test-scene``) with the fit's models as one :class:`~flope.models.folder.ModelFolder`
(the files under ``OUT/work/``, byte for byte the ones ``write`` copies), writing under
``OUT/work/eval/``. ``write`` copies the networks into OUT with plain names, writes
``models.json`` (:func:`~flope.models.folder.write_models_json`: what it was trained on, the
command, the validation and Table I figures) and reads the folder back.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import FlopeError
from ..models.folder import MODELS_JSON, ModelFolder, NetworkFiles, read_model_folder, write_models_json
from .renders import set_folder
from .training import copy_file, fresh_dir, kept_second_stages, tuned_detector

TABLE1_KEYS = ("det_success_pct", "precision_pct", "pose_success_pct", "fps", "n_true_flowers", "n_views")
TABLE1_MEANS = {"det_err_px": "det_err_px", "trans_err_cm": "trans_err_cm", "rot_err_deg": "rot_err_deg"}


def _num(x, nd: int = 3):
    return round(float(x), nd) if isinstance(x, (int, float)) and math.isfinite(float(x)) else None


def work_folder(run, estimator: dict | None = None) -> ModelFolder:
    """The fit's networks as a model folder, in place under ``OUT/work/``, with the estimator
    settings chosen on the validation render (``estimator``; default: the eval stage's choice)."""
    w = run.state.work
    if estimator is None:
        rec = run.state.record("eval") or {}
        estimator = ((rec.get("result") or {}).get("estimator") or {}).get("chosen") or {}
    keep = kept_second_stages(run)
    return ModelFolder(root=w, detector=NetworkFiles(tuned_detector(run)),
                       verifier=NetworkFiles(w / "verifier" / "verifier.pt", onnx=w / "verifier" / "verifier.onnx")
                       if keep["verifier"] else None,
                       mask_net=NetworkFiles(w / "masknet" / "masknet.pt", onnx=w / "masknet" / "masknet.onnx")
                       if keep["mask_net"] else None,
                       posenet=(NetworkFiles(w / "posenet" / "posenet.pt", onnx=w / "posenet" / "posenet.onnx",
                                             config=w / "posenet" / "posenet.json"),), name="fit",
                       estimator=dict(estimator))


def choose_settings(run) -> dict:
    """The estimator settings of the plant (orientation, cup rule): the ones with the lowest mean
    rotation error of the fit's PoseNet on the validation render (exact detections)."""
    from ..dataset import BopDataset
    from ..estimator.evaluate import EvalConfig, choose_estimator_settings
    from ..pose.infer import load_orienter

    ds = BopDataset(set_folder(run.state.work, "val"))
    n = len(ds) if run.config.eval.max_views is None else min(len(ds), run.config.eval.max_views)
    views = [ds[i] for i in range(n)]
    orienter = load_orienter(run.state.work / "posenet" / "posenet.pt", backend="auto", threads=run.threads)
    return choose_estimator_settings(views, orienter, EvalConfig())


def table1_figures(report: dict) -> dict:
    """The Table I figures kept in models.json: per path (teacher, student) the rates, the mean
    errors (px, cm, degrees) and FPS."""
    out = {}
    for path, s in (report.get("paths") or {}).items():
        row = {k: _num(s.get(k), 2) for k in TABLE1_KEYS}
        row.update({f"{name}_mean": _num((s.get(key) or {}).get("mean"), 3) for name, key in TABLE1_MEANS.items()})
        out[path] = row
    return out


def _table1(run, dataset: Path, out_dir: Path, models) -> dict:
    from ..estimator.evaluate import EvalConfig, evaluate_table1

    cfg = EvalConfig(max_views=run.config.eval.max_views)
    rep = evaluate_table1(dataset, out_dir, cfg, models=models, threads=run.threads, log=None)
    if "student" not in rep["paths"]:     # evaluate_table1 notes a student that did not load and goes on
        raise FlopeError(f"{out_dir}: Table I ran without the student path ({'; '.join(rep.get('notes', []))})")
    return rep


def _row_text(fig: dict) -> str:
    s = fig.get("student") or {}
    return (f"student: detected {s.get('det_success_pct')} %, rotation {s.get('rot_err_deg_mean')}°, "
            f"translation {s.get('trans_err_cm_mean')} cm, pose success {s.get('pose_success_pct')} %")


def run_eval(run, planned_s: float):
    out = fresh_dir(run.state.work / "eval")
    settings = choose_settings(run)
    run.progress.log("estimator settings on the validation render: " + "; ".join(
        f"{c['settings']} rotation {c['rot_mean_deg']:.1f}° mean" for c in settings["candidates"]
        if c["rot_mean_deg"] is not None) + f" -> {settings['chosen']}")
    sets = ["test"] + (["test_scene"] if run.test_scene is not None else [])
    runs = [("fit", work_folder(run, settings["chosen"]))] + ([("without_fit", ModelFolder.default())] if run.config.eval.compare_default else [])
    tick = run.progress.task("Table I (" + ", ".join(f"{m} on {s}" for s in sets for m, _ in runs) + ")",
                             len(sets) * len(runs))
    result, files, lines = {}, [], []
    for s in sets:
        entry = {"dataset": str(set_folder(run.state.work, s))}
        for name, models in runs:
            d = out / f"{name}_{s}"
            rep = _table1(run, set_folder(run.state.work, s), d, models)
            entry[name] = table1_figures(rep)
            files.append(d / "table1.json")
            tick()
        result[s] = entry
        lines.append(f"{s}: {_row_text(entry['fit'])}" +
                     (f"; without fit {_row_text(entry['without_fit']).split(': ', 1)[1]}" if "without_fit" in entry else ""))
    return files, {"sets": result, "estimator": settings}, "\n".join(lines)


# ----------------------------------------------------------------------------- the folder
def _metrics(run) -> dict:
    rec = run.state.record
    m = {"validation": {"dataset": "work/render/val",
                        "detector": {k: rec("tune")["result"].get(k) for k in ("f1", "success_pct", "precision_pct",
                                                                                "conf", "iou", "imgsz", "by_imgsz",
                                                                                "chosen", "fit_f1", "committed_f1")},
                        "verifier": {**{k: rec("verifier")["result"].get(k) for k in ("threshold", "f1", "student_alone_f1")},
                                     "kept": kept_second_stages(run)["verifier"]},
                        "mask_net": {**{k: rec("mask_net")["result"].get(k) for k in ("crop_dice", "crop_dice_input")},
                                     "kept": kept_second_stages(run)["mask_net"]},
                        "posenet": {k: rec("posenet")["result"].get(k) for k in ("rot_mean_deg", "rot_median_deg",
                                                                                 "val_crops")}}}
    for s, entry in rec("eval")["result"]["sets"].items():
        m[f"table1_{s}"] = {k: v for k, v in entry.items() if k != "dataset"}
    if rec("eval")["result"].get("estimator"):
        m["validation"]["estimator_settings"] = rec("eval")["result"]["estimator"]["candidates"]
    return m


def _trained_on(run) -> dict:
    from .state import scene_hashes

    r = run.state.record("render")["result"]
    t = {"scene": str(run.scene.resolve()), "scene_sha256": scene_hashes(run.scene),
         "renders": {k: {"seed": v["seed"], "views": v["views"]} for k, v in r["sets"].items()},
         "image_px": [r["width"], r["height"]], "appearance_randomised": r["appearance_randomised"],
         "started_from": {"detector": run.state.record("detector")["result"]["started_from"],
                          "posenet": run.state.record("posenet")["result"]["started_from"]},
         "device": run.device, "hours": run.config.hours}
    if run.test_scene is not None:
        t["test_scene"] = str(run.test_scene.resolve())
        t["test_scene_sha256"] = scene_hashes(run.test_scene)
    return t


def run_write(run, planned_s: float) -> tuple[list[Path], dict, str]:
    w, out = run.state.work, run.state.out
    keep = kept_second_stages(run)
    pairs = [(tuned_detector(run), "detector.pt")]
    for stage, folder, stem in (("verifier", "verifier", "verifier"), ("mask_net", "masknet", "masknet")):
        if keep[stage]:   # a second stage that did not help on the validation render is left out
            pairs += [(w / folder / f"{stem}.{x}", f"{stem}.{x}") for x in ("pt", "onnx", "json")]
    pairs += [(w / "posenet" / f"posenet.{x}", f"posenet.{x}") for x in ("pt", "json", "onnx")]
    files = [copy_file(src, out / name) for src, name in pairs if src.is_file()]
    path = write_models_json(out, detector=out / "detector.pt", posenet=[out / "posenet.pt"],
                             verifier=out / "verifier.pt" if keep["verifier"] else None,
                             mask_net=out / "masknet.pt" if keep["mask_net"] else None, name=run.scene.name,
                             command=run.command, trained_on=_trained_on(run), metrics=_metrics(run),
                             estimator=(run.state.record("eval")["result"].get("estimator") or {}).get("chosen"))
    folder = read_model_folder(out)
    return files + [path], {"models_json": str(path), "summary": folder.summary()}, f"{MODELS_JSON}: {len(files)} files"
