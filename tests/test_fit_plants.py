"""``flope fit A B C --out OUT``: several plants into ``OUT/<name>``, one after another through the
CLI and as Ray tasks on the real two-node test cluster (``conftest.ray_driver``): real smoke fits,
both tasks at once, a worker lost after a plant's render resumed from its fit.json, a re-run that
skips every stage, what each task asks of the cluster, and the checks made before anything runs."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import pytest

import ray_test_cluster  # noqa: F401  (first: it gives this process the test cluster's auth token)
from conftest import write_toy_scene
from flope.errors import FlopeError
from flope.fit.config import STAGES, FitConfig
from flope.fit.plants import fit_plants, plant_outs
from flope.fit.progress import FitProgress
from flope.fit.run import fit_args
from flope.fit.state import FIT_JSON, FitState


def _cfg() -> FitConfig:
    """The smoke fit, one thread per plant, Table I on one view with the new models only."""
    base = FitConfig.smoke()
    return replace(base, device="cpu", threads=1, render=replace(base.render, val_views=3, test_views=2),
                   eval=replace(base.eval, compare_default=False, max_views=1))


@pytest.fixture(scope="module")
def plants(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("plants")
    return [write_toy_scene(root / name) for name in ("alpha", "beta")]


def _stages(out: Path) -> dict:
    return json.loads((out / FIT_JSON).read_text())["stages"]


def test_scene_names_and_out_are_checked_before_anything_runs(plants, tmp_path):
    other = tmp_path / "elsewhere" / "alpha"
    write_toy_scene(other)
    out = tmp_path / "models"
    with pytest.raises(FlopeError, match=rf"{plants[0]} and {other}: two scenes with the folder name 'alpha'"):
        fit_plants([plants[0], plants[1], other], out, _cfg())
    with pytest.raises(FlopeError, match="--out must lie outside the scene folder"):
        plant_outs(plants, plants[1] / "models")
    with pytest.raises(FlopeError, match="not a scene folder"):
        plant_outs([plants[0], tmp_path / "nothing"], out)
    FitState.open(tmp_path / "one", fit_args(plants[0], None, _cfg()), "flope fit")
    with pytest.raises(FlopeError, match="holds fit.json, the model folder of one plant"):
        plant_outs(plants, tmp_path / "one")
    assert plant_outs(plants, out) == [(plants[0], out / "alpha"), (plants[1], out / "beta")]
    assert not out.exists()


def test_cli_fits_several_plants_one_after_another(plants, tmp_path):
    """`flope fit gamma alpha --out OUT` (no --ray): gamma's OUT/gamma holds a fit with other
    arguments, so it fails in one line; alpha is still fitted into OUT/alpha; exit status 2."""
    from typer.testing import CliRunner

    from flope.cli import app
    from flope.models.folder import read_model_folder

    gamma = write_toy_scene(tmp_path / "gamma")
    out = tmp_path / "models"
    FitState.open(out / "gamma", fit_args(gamma, None, replace(_cfg(), hours=1.5)), "flope fit")
    cfg = _cfg().to_json()
    for k in ("hours", "device", "seed"):
        cfg.pop(k)
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    r = CliRunner().invoke(app, ["fit", str(gamma), str(plants[0]), "--out", str(out), "--hours", "0.05",
                                 "--device", "cpu", "--config", str(tmp_path / "cfg.json")])
    assert r.exit_code == 2, r.output
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 2 and errors[0].startswith(f"error: {gamma}: ") and "--hours differs" in errors[0]
    assert errors[1] == "error: 1 of 2 plants failed"
    assert f"wrote {out / 'alpha' / 'models.json'}" in r.stdout
    folder = read_model_folder(out / "alpha")
    assert folder.detector.path == out / "alpha" / "detector.pt" and len(folder.posenet) == 1
    assert all(rec["status"] == "done" for rec in _stages(out / "alpha").values())
    assert json.loads((out / "gamma" / FIT_JSON).read_text())["args"]["config"]["hours"] == 1.5  # untouched


class DieOnceAtDetector(FitProgress):
    """The worker process dies (os._exit) the first time a plant's detector stage starts."""

    def __init__(self, marker: Path):
        self.marker = marker

    def stage_started(self, name, index, count, planned_s, eta_s):
        if name == "detector" and not self.marker.exists():
            self.marker.write_text(str(os.getpid()))
            os._exit(1)


def die_once_at_beta_detector(scene, out, config, test_scene, overwrite, command, threads, render_retries):
    from flope.cluster.ray_fit import fit_plant

    progress = DieOnceAtDetector(Path(out).parent / "worker-died") if Path(scene).name == "beta" else None
    return fit_plant(scene, out, config, test_scene, overwrite, command, threads, render_retries, progress)


@pytest.fixture(scope="module")
def fitted_on_ray(ray_driver, plants, tmp_path_factory):
    from flope.cluster import fit_plants_ray

    out = tmp_path_factory.mktemp("ray") / "models"
    lines: list[str] = []
    reports = fit_plants_ray(plants, out, _cfg(), options=ray_driver, log=lines.append, task=die_once_at_beta_detector,
                             poll_s=0.5)
    return out, reports, lines


def test_plants_fit_as_parallel_ray_tasks(fitted_on_ray, plants):
    from flope.models.folder import read_model_folder

    out, reports, lines = fitted_on_ray
    assert list(reports) == [str(p) for p in plants]
    for p in plants:
        r = reports[str(p)]
        assert not r.get("error"), r
        assert r["out"] == str((out / p.name).resolve()) and r["device"] == "cpu"
        folder = read_model_folder(out / p.name)
        assert folder.detector.path == out / p.name / "detector.pt" and len(folder.posenet) == 1
        args = json.loads((out / p.name / FIT_JSON).read_text())["args"]
        assert args["scene"] == str(p.resolve())
        assert folder.trained_on["scene_sha256"]["gaussians.ply"] == args["scene_sha256"]["gaussians.ply"]
    a, b = (reports[str(p)]["task"] for p in plants)
    assert a["pid"] != b["pid"] != os.getpid()
    assert a["started"] < b["finished"] and b["started"] < a["finished"]  # both ran at once
    # beta's first worker died as its detector started: the retry kept the render and ran the rest
    assert (out / "worker-died").exists()
    beta = _stages(out / "beta")
    assert beta["render"]["attempts"] == 1 and beta["detector"]["attempts"] == 2
    assert all(rec["status"] == "done" and rec["attempts"] == 1 for rec in _stages(out / "alpha").values())
    for name, stage in (("alpha", "render"), ("beta", "posenet"), ("alpha", "write")):
        assert any(ln.startswith(f"{name}: {stage} finished (") for ln in lines), (name, stage, lines)
    assert lines[0] == "2 plant(s) as Ray tasks of 1 CPU(s), 3 at a time"
    assert lines[-1].startswith(f"[2/2 plants done, {2 * len(STAGES)}/{2 * len(STAGES)} stages")


def test_a_ray_rerun_skips_every_finished_stage(fitted_on_ray, ray_driver, plants, tmp_path):
    """The same plants again, with a third whose OUT/gamma holds a fit with other arguments: the
    two skip every stage, gamma fails in one line and does not stop them."""
    from flope.cluster import fit_plants_ray
    from flope.fit.plants import failures

    out, _, _ = fitted_on_ray
    gamma = write_toy_scene(tmp_path / "gamma")
    FitState.open(out / "gamma", fit_args(gamma, None, replace(_cfg(), hours=1.5)), "flope fit")
    before = {p.name: (out / p.name / "models.json").read_bytes() for p in plants}
    lines: list[str] = []
    reports = fit_plants_ray([gamma, *plants], out, _cfg(), options=ray_driver, log=lines.append, poll_s=0.5)
    for p in plants:
        assert all(s["skipped"] for s in reports[str(p)]["stages"]), reports[str(p)]
        assert (out / p.name / "models.json").read_bytes() == before[p.name]
    assert list(failures(reports)) == [str(gamma)] and "--hours differs" in reports[str(gamma)]["error"]
    assert not any(" finished (" in ln for ln in lines)  # nothing ran again
    assert any(ln.startswith("gamma: failed: ") and "\n" not in ln for ln in lines), lines
    assert any(ln.startswith("alpha: done in ") and f"{len(STAGES)} stage(s) finished by an earlier run" in ln
               for ln in lines), lines
    assert lines[-1].startswith("[2/3 plants done, 1 failed, ")


def test_what_each_fit_task_asks_of_the_test_cluster(ray_driver, plants, tmp_path):
    """2 + 1 CPUs, no GPU: an even share of the CPUs per plant, no GPU asked for, and the
    requests the cluster cannot meet refused in one line before any task starts."""
    import ray

    from flope.cluster import fit_plants_ray
    from flope.cluster.ray_fit import task_resources

    assert task_resources(ray, replace(_cfg(), threads=0), 2) == (1, 0, 3)
    assert task_resources(ray, replace(_cfg(), threads=0, device="auto"), 1) == (2, 0, 1)
    assert task_resources(ray, replace(_cfg(), threads=2), 2) == (2, 0, 1)
    out = tmp_path / "models"
    with pytest.raises(FlopeError, match=r"--device cuda: the Ray cluster has no GPU"):
        fit_plants_ray(plants, out, replace(_cfg(), device="cuda"), options=ray_driver)
    with pytest.raises(FlopeError, match=r"threads: 3 CPUs per plant, but the largest node of the Ray cluster has 2"):
        fit_plants_ray(plants, out, replace(_cfg(), threads=3), options=ray_driver)
    assert not out.exists()


def test_one_plant_with_ray_is_one_task_into_its_own_folder(fitted_on_ray, ray_driver, plants):
    """`flope fit SCENE --out OUT --ray`: the whole fit is one Ray task (not this process) whose
    model folder is OUT itself; on a finished fit it resumes and skips every stage."""
    import os

    from flope.cluster import fit_plant_ray

    out, _, _ = fitted_on_ray
    folder = out / plants[0].name
    before = (folder / "models.json").read_bytes()
    lines: list[str] = []
    report = fit_plant_ray(plants[0], folder, _cfg(), options=ray_driver, log=lines.append, poll_s=0.5)
    assert not report.get("error"), report
    assert report["task"]["pid"] != os.getpid() and Path(report["out"]).resolve() == folder.resolve()
    assert all(s["skipped"] for s in report["stages"]) and (folder / "models.json").read_bytes() == before
    assert not (folder / plants[0].name).exists()
    assert lines[0] == "1 plant(s) as Ray tasks of 1 CPU(s), 3 at a time"
