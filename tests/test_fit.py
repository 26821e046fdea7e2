"""``flope fit``: the budget split, the render sizes, the config file, the fit record (resume,
refused arguments), PoseNet fine-tuning from a flope PoseNet, and (slow) the whole pipeline on
a tiny plant through the CLI: killed after its render stage, resumed, re-run, refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flope.errors import FlopeError, FormatError, OutputExistsError
from flope.fit.budget import MIN_SHARE, planned_seconds, remaining_seconds
from flope.fit.config import STAGES, FitConfig, RenderSetsConfig
from flope.fit.renders import evaluation_render_config, size_sets, training_render_config
from flope.fit.state import FIT_JSON, FitState

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- budget
def test_budget_split_shares_and_carries():
    shares = {"a": 0.5, "b": 0.3, "c": 0.2}
    assert planned_seconds(1000, shares, {}) == {"a": 500, "b": 300, "c": 200}
    # a finished 100 s early: b gets its share plus those 100 s; c (not started) its share
    assert planned_seconds(1000, shares, {"a": 400}) == {"a": 500, "b": 400, "c": 200}
    # b finished too, 50 s over its 400: c gets 150
    assert planned_seconds(1000, shares, {"a": 400, "b": 450}) == {"a": 500, "b": 400, "c": 150}
    # a big overrun leaves b at least MIN_SHARE of its share
    assert planned_seconds(1000, shares, {"a": 2000})["b"] == pytest.approx(MIN_SHARE * 300)
    plan = planned_seconds(1000, shares, {"a": 400})
    assert remaining_seconds(plan, {"a": 400}, "b", 100) == pytest.approx(300 + 200)


def test_default_budget_covers_every_stage_but_write():
    shares = FitConfig().budget.shares()
    assert list(shares) == [s for s in STAGES if s != "write"]
    assert sum(shares.values()) == pytest.approx(1.0)
    plan = planned_seconds(1.5 * 3600, shares, {})
    assert sum(plan.values()) == pytest.approx(5400)


def test_render_sets_sized_by_budget_shares_and_limits():
    cfg = RenderSetsConfig()
    v = size_sets(cfg, 1000.0, per_view_s=1.0, fixed_s=0.0, with_test_scene=False)
    n = 1000 / 1.1
    assert v == {"train": int(0.70 * n), "val": int(0.12 * n), "test": int(0.18 * n)}
    # the test share is split with a second test plant; minimums win on a tiny budget
    v2 = size_sets(cfg, 1000.0, 1.0, 0.0, with_test_scene=True)
    assert v2["test"] == v2["test_scene"] == int(0.09 * n)
    tiny = size_sets(cfg, 5.0, 1.0, 0.0, with_test_scene=False)
    assert tiny == {"train": cfg.min_train_views, "val": cfg.min_val_views, "test": cfg.min_test_views}
    huge = size_sets(cfg, 1e7, 1.0, 0.0, with_test_scene=False)
    assert huge["train"] == cfg.max_train_views
    fixed = size_sets(RenderSetsConfig(train_views=7), 1e7, 1.0, 0.0, False)
    assert fixed["train"] == 7
    # a fixed cost per render is paid before views are shared out
    assert size_sets(cfg, 1000.0, 1.0, 100.0, False)["train"] < v["train"]


def test_training_renders_alone_take_the_appearance_preset():
    from flope.fit import renders

    train = training_render_config(10, 100, 320, 240, 1)
    val = evaluation_render_config(10, 100, 320, 240, 1)
    preset = renders._appearance_preset()
    if preset is None:           # this renderer has no appearance randomisation
        assert train == val
    else:
        assert train.appearance == preset and val.appearance != preset


# ----------------------------------------------------------------------------- config
def test_config_json_changes_nested_fields_and_names_bad_ones(tmp_path):
    cfg = FitConfig.from_json({"detector": {"imgsz": 640, "epochs": 3}, "render": {"train_views": None}})
    assert cfg.detector.imgsz == 640 and cfg.detector.epochs == 3 and cfg.render.train_views is None
    assert cfg.posenet == FitConfig().posenet
    with pytest.raises(FormatError, match=r"detector\.imgz: unknown field"):
        FitConfig.from_json({"detector": {"imgz": 640}}, tmp_path / "c.json")
    with pytest.raises(FormatError, match=r"verifier\.epochs: expected int"):
        FitConfig.from_json({"verifier": {"epochs": "12"}})
    with pytest.raises(FormatError, match=r"detector\.cache: expected bool"):
        FitConfig.from_json({"detector": {"cache": 1}})
    with pytest.raises(FlopeError, match=r"FitConfig\.budget: the shares must add up to 1"):
        FitConfig.from_json({"budget": {"render": 0.5}})
    with pytest.raises(FlopeError, match=r"detector\.imgsz"):
        FitConfig.from_json({"detector": {"imgsz": 100}})
    with pytest.raises(FlopeError, match="three different seeds"):
        FitConfig.from_json({"render": {"val_seed": 100}})


def test_tune_tries_larger_inputs_and_takes_the_smallest_near_the_best():
    from types import SimpleNamespace

    from flope.fit.training import pick_size, tune_sizes

    assert tune_sizes(SimpleNamespace(config=FitConfig())) == [576, 704, 832]
    cfg = FitConfig.from_json({"detector": {"imgsz": 640}, "tune": {"imgsz_steps": 1, "imgsz_step": 64}})
    assert tune_sizes(SimpleNamespace(config=cfg)) == [640, 704]
    assert tune_sizes(SimpleNamespace(config=FitConfig.from_json({"tune": {"imgsz_steps": 0}}))) == [576]
    f1 = {576: {"f1": 0.910}, 704: {"f1": 0.930}, 832: {"f1": 0.933}}
    assert pick_size(f1, 0.005) == 704          # 832 is not worth its cost
    assert pick_size(f1, 0.0) == 832
    assert pick_size(f1, 0.05) == 576
    for bad, field in (({"imgsz_step": 100}, "tune.imgsz_step"), ({"imgsz_steps": -1}, "tune.imgsz_steps"),
                       ({"imgsz_steps": 40}, "tune.imgsz_steps"), ({"imgsz_f1_margin": 1.0}, "tune.imgsz_f1_margin")):
        with pytest.raises(FlopeError, match=field.replace(".", r"\.")):
            FitConfig.from_json({"tune": bad})


def test_cli_config_may_not_set_what_options_set(tmp_path):
    from flope.fit.cli import load_config

    p = tmp_path / "c.json"
    p.write_text(json.dumps({"hours": 3}))
    with pytest.raises(FlopeError, match="set it with --hours"):
        load_config(p, 1.5, "auto", 0)
    p.write_text(json.dumps({"tune": {"max_views": 5}}))
    cfg = load_config(p, 0.5, "cpu", 4)
    assert (cfg.hours, cfg.device, cfg.seed, cfg.tune.max_views) == (0.5, "cpu", 4, 5)
    with pytest.raises(FlopeError, match="--device"):
        load_config(None, 1.0, "gpu", 0)


# ----------------------------------------------------------------------------- the record
@pytest.fixture
def toy_scene(tmp_path):
    from conftest import write_toy_scene

    return write_toy_scene(tmp_path / "scene")


def test_other_arguments_into_the_same_out_are_refused(toy_scene, tmp_path):
    from dataclasses import replace

    from flope.fit import fit
    from flope.fit.run import fit_args

    base = FitConfig(hours=1.5, device="cpu")
    out = tmp_path / "models"
    FitState.open(out, fit_args(toy_scene, None, base), "flope fit ...")
    with pytest.raises(FlopeError, match=r"--hours differs from the fit already in .*\(1\.5 there, 2\.0 now\).*--overwrite"):
        fit(toy_scene, out, replace(base, hours=2.0))
    with pytest.raises(FlopeError, match="--device differs"):
        fit(toy_scene, out, replace(base, device="auto"))
    with pytest.raises(FlopeError, match="--seed differs"):
        fit(toy_scene, out, replace(base, seed=1))
    with pytest.raises(FlopeError, match=r"--config field detector\.imgsz differs"):
        fit(toy_scene, out, FitConfig.from_json({"detector": {"imgsz": 640}}, base=base))
    with pytest.raises(FlopeError, match="--test-scene differs"):
        fit(toy_scene, out, base, test_scene=toy_scene)
    other = tmp_path / "other"
    other.mkdir()
    (other / "gaussians.ply").write_bytes((toy_scene / "gaussians.ply").read_bytes())
    with pytest.raises(FlopeError, match="SCENE differs"):
        fit(other, out, base)
    with (toy_scene / "flowers.json").open("a") as f:   # the same folder, other content
        f.write("\n")
    with pytest.raises(FlopeError, match="SCENE's files"):
        fit(toy_scene, out, base)
    assert json.loads((out / FIT_JSON).read_text())["args"]["config"]["hours"] == 1.5   # untouched
    assert not (out / "work").exists()


def test_cli_reports_the_differing_argument_in_one_line(toy_scene, tmp_path):
    from typer.testing import CliRunner

    from flope.cli import app
    from flope.fit.run import fit_args

    out = tmp_path / "models"
    FitState.open(out, fit_args(toy_scene, None, FitConfig(hours=1.5, device="cpu")), "flope fit ...")
    r = CliRunner().invoke(app, ["fit", str(toy_scene), "--out", str(out), "--hours", "0.5", "--device", "cpu"])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--hours differs" in lines[0], r.output


def test_fit_command_is_mounted_with_its_options():
    from typer.testing import CliRunner

    from flope.cli import app

    r = CliRunner().invoke(app, ["fit", "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    for opt in ("--out", "--hours", "--device", "--test-scene", "--overwrite", "--seed", "--config"):
        assert opt in r.output, opt


def test_out_must_be_new_empty_or_a_fit(toy_scene, tmp_path):
    from flope.fit import fit
    from flope.fit.run import fit_args

    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError, match="holds no fit.json"):
        fit(toy_scene, busy, FitConfig(device="cpu"))
    with pytest.raises(FlopeError, match="outside the scene folder"):
        fit(toy_scene, toy_scene / "models", FitConfig(device="cpu"))
    # --overwrite removes the earlier fit's own files and nothing else
    out = tmp_path / "models"
    st = FitState.open(out, fit_args(toy_scene, None, FitConfig(hours=1.5)), "flope fit ...")
    (st.work / "render").mkdir(parents=True)
    (out / "detector.pt").write_bytes(b"x")
    (out / "notes.txt").write_text("mine")
    new = FitState.open(out, fit_args(toy_scene, None, FitConfig(hours=2.0)), "flope fit ...", overwrite=True)
    assert not (out / "detector.pt").exists() and not new.work.exists()
    assert (out / "notes.txt").read_text() == "mine" and new.obj["args"]["config"]["hours"] == 2.0


def test_a_stage_with_a_changed_output_is_not_finished(toy_scene, tmp_path):
    from flope.fit.run import fit_args

    out = tmp_path / "models"
    st = FitState.open(out, fit_args(toy_scene, None, FitConfig()), "cmd")
    f = out / "work" / "a.bin"
    f.parent.mkdir(parents=True)
    f.write_bytes(b"one")
    for name in ("render", "detector"):
        st.begin(name, 10.0)
        st.finish(name, 3.0, [f], {"key": name})
    assert st.finished("render") and st.actual_seconds() == {"render": 3.0, "detector": 3.0}
    again = FitState.open(out, fit_args(toy_scene, None, FitConfig()), "cmd")     # same arguments: resumed
    assert again.finished("detector")
    f.write_bytes(b"two")
    assert not again.finished("render") and again.actual_seconds() == {}
    again.begin("render", 5.0)          # running it again drops the stages after it
    assert again.record("detector") is None and again.record("render")["attempts"] == 2


# ----------------------------------------------------------------------------- PoseNet start
def test_posenet_training_starts_from_a_flope_posenet(tmp_path):
    import torch

    from flope.models import DEFAULT_MODELS_DIR
    from flope.pose.model import PoseNet, PoseNetConfig
    from flope.pose.train import load_pretrained

    src = DEFAULT_MODELS_DIR / "posenet.pt"
    model = PoseNet(PoseNetConfig())
    load_pretrained(model, src)
    ref = torch.load(src, map_location="cpu", weights_only=True)
    for k, v in model.state_dict().items():
        assert torch.equal(v, ref[k]), k
    with pytest.raises(FlopeError, match="another architecture"):
        load_pretrained(PoseNet(PoseNetConfig(width=8)), src)


# ----------------------------------------------------------------------------- end to end
def _env():
    env = dict(os.environ, PYTHONPATH=str(REPO), YOLO_OFFLINE="1", YOLO_AUTOINSTALL="false", MPLBACKEND="Agg")
    return env


def _flope(*args):
    return [sys.executable, "-m", "flope.cli", *map(str, args)]


@pytest.mark.slow
def test_fit_end_to_end_killed_resumed_refused(tmp_path):
    """The whole pipeline on a three-flower plant (320×240, a handful of views, one epoch each)."""
    from flope.models.folder import read_model_folder
    from flope.plant import BrambleParams, make_bramble_plant
    from flope.scene import save_scene

    scene = tmp_path / "plant"
    save_scene(scene, make_bramble_plant(BrambleParams(n_flowers=3, background=False), seed=3))
    cfg = FitConfig.smoke().to_json()
    for k in ("hours", "device", "seed"):
        cfg.pop(k)
    cfg["render"].update(val_views=3, test_views=2)
    cfg_path = tmp_path / "smoke.json"
    cfg_path.write_text(json.dumps(cfg))
    out = tmp_path / "models"
    args = _flope("fit", scene, "--out", out, "--hours", "0.05", "--device", "cpu", "--config", cfg_path)

    # 1. killed once its render stage has finished, while the detector trains
    proc = subprocess.Popen(args, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 240:
            assert proc.poll() is None, proc.communicate()[0][-3000:]
            try:
                st = json.loads((out / FIT_JSON).read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                st = {}
            if (st.get("stages", {}).get("detector") or {}).get("status") == "running":
                break           # the render has finished and the detector is training
            time.sleep(0.2)
        else:
            pytest.fail("the detector stage did not start in 240 s")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed = json.loads((out / FIT_JSON).read_text())["stages"]
    rendered = killed["render"]
    assert not (out / "models.json").exists()

    # 2. resumed: the render is not repeated, every other stage runs, the folder reads back
    r = subprocess.run(args, env=_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    assert "render: finished earlier, skipped" in r.stderr
    st = json.loads((out / FIT_JSON).read_text())
    assert st["stages"]["render"] == rendered
    assert killed["render"]["status"] == "done" and killed["detector"]["status"] == "running"
    assert "detector: interrupted in an earlier run" in r.stderr      # started again from its beginning
    assert st["stages"]["detector"]["attempts"] == 2 and st["stages"]["render"]["attempts"] == 1
    for name in STAGES:
        rec = st["stages"][name]
        assert rec["status"] == "done" and rec["seconds"] >= 0 and rec["outputs"], name
    folder = read_model_folder(out)
    assert folder.detector.path == out / "detector.pt" and len(folder.posenet) == 1
    m = folder.metrics
    val = m["validation"]
    # a second stage is in the folder exactly when it beat going without it on the validation render
    assert val["verifier"]["kept"] == (val["verifier"]["f1"] > val["verifier"]["student_alone_f1"])
    assert val["mask_net"]["kept"] == (val["mask_net"]["crop_dice"] > val["mask_net"]["crop_dice_input"])
    assert (folder.verifier is not None) == val["verifier"]["kept"] == (out / "verifier.pt").exists()
    assert (folder.mask_net is not None) == val["mask_net"]["kept"] == (out / "masknet.pt").exists()
    det = folder.build_detector(threads=1)          # the second stages are the fit's own, or none
    assert (det.verifier is None) if not val["verifier"]["kept"] else det.verifier.path == out / "verifier.pt"
    # the student kept is the one with the better validation F1: the fitted or the committed one
    d = val["detector"]
    assert d["chosen"] == ("fit" if d["fit_f1"] >= d["committed_f1"] else "committed")
    assert d["f1"] == max(d["fit_f1"], d["committed_f1"])
    # the fitted student was tuned at its training size and one larger (the smoke config); the
    # size kept is the one chosen, stored in its checkpoint and the folder
    by = {int(k): v for k, v in d["by_imgsz"].items()}
    assert set(by) == {160, 224} and all(v["detect_ms"] > 0 for v in by.values())
    from flope.detect.checkpoint import load_checkpoint
    from flope.fit.training import pick_size

    meta = load_checkpoint(out / "detector.pt")["meta"]
    assert folder.detector.params["imgsz"] == d["imgsz"] == meta["imgsz"]
    if d["chosen"] == "fit":
        assert d["imgsz"] == pick_size(by, FitConfig().tune.imgsz_f1_margin) and meta["train_imgsz"] == 160
        assert d["fit_f1"] == by[d["imgsz"]]["f1"]
    assert {"fit", "without_fit"} <= set(m["table1_test"])
    assert m["table1_test"]["fit"]["student"]["n_views"] == 2
    # the estimator settings: the candidate with the lowest validation rotation error, in the folder
    cands = [c for c in val["estimator_settings"] if c["rot_mean_deg"] is not None]
    assert len(val["estimator_settings"]) == 3 and cands
    assert folder.estimator == min(cands, key=lambda c: c["rot_mean_deg"])["settings"]
    assert folder.trained_on["renders"]["train"] == {"seed": 100, "views": 8}
    assert folder.trained_on["scene_sha256"]["gaussians.ply"] == st["args"]["scene_sha256"]["gaussians.ply"]
    assert "flope fit" in folder.command and "--hours 0.05" in folder.command
    for row in ("render", "detector", "posenet", "eval"):
        assert row in r.stdout                       # the table at the end

    # 3. the same again: every stage skipped, the folder unchanged
    before = (out / "models.json").read_bytes()
    r = subprocess.run(args, env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert all(f"{name}: finished earlier, skipped" in r.stderr for name in STAGES)
    assert (out / "models.json").read_bytes() == before
    read_model_folder(out)

    # 4. other arguments into the same OUT: one line naming the argument
    r = subprocess.run(_flope("fit", scene, "--out", out, "--hours", "0.1", "--device", "cpu", "--config", cfg_path),
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().startswith("error: ") and "--hours differs" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1

    # 5. the folder is what `flope eval table1 --models` takes
    r = subprocess.run(_flope("eval", "table1", out / "work" / "render" / "test", "--models", out,
                              "--out", tmp_path / "table1", "--paths", "student", "--max-views", "1"),
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    t1 = json.loads((tmp_path / "table1" / "table1.json").read_text())
    assert t1["student_detector"] == str(out / "detector.pt")
    assert t1["student_verifier"] == (str(out / "verifier.pt") if folder.verifier is not None else None)
