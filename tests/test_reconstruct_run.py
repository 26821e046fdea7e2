"""flope reconstruct's stages on rendered captures of the embedded plant: the known-pose path
from a flope dataset, resuming, a capture with no scale refused and resumed, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from flope.errors import FlopeError, FlopeWarning
from flope.fit.progress import FitProgress
from flope.reconstruct.run import ReconstructConfig, reconstruct
from flope.reconstruct.state import STATE_JSON

W, H = 320, 240


class Recorder(FitProgress):
    def __init__(self):
        self.finished, self.lines = [], []

    def stage_finished(self, name, seconds, skipped):
        self.finished.append((name, skipped))

    def log(self, line):
        self.lines.append(line)


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    from flope.plant import make_default_plant
    from flope.scene import save_scene

    scene = make_default_plant(0)
    folder = save_scene(tmp_path_factory.mktemp("plant") / "plant", scene)
    return scene, folder


@pytest.fixture(scope="module")
def bop(plant, tmp_path_factory):
    from flope.dataset import RenderConfig, render_dataset

    out = tmp_path_factory.mktemp("bop") / "ds"
    render_dataset(plant[1], out, RenderConfig(views=8, width=W, height=H, seed=3))
    return out


def test_known_poses_from_a_flope_dataset(plant, bop, tmp_path):
    scene = plant[0]
    rec = Recorder()
    stages = reconstruct(bop, tmp_path / "out", ReconstructConfig(), until="init", progress=rec)
    assert list(stages) == ["sfm", "align", "init"] and all(s["status"] == "done" for s in stages.values())
    assert stages["sfm"]["result"]["mode"] == "known" and stages["sfm"]["result"]["registered"] == 8
    al = json.loads((tmp_path / "out" / "work" / "alignment.json").read_text())
    assert al["scale_from"] == "known poses" and np.allclose(al["world_from_model"], np.eye(4))
    assert "truth" not in al   # the poses were given: nothing to measure them against
    # the init points are the plant's surface, back-projected from the depth
    from scipy.spatial import cKDTree

    from flope.reconstruct.init import load_points

    xyz, rgb = load_points(tmp_path / "out" / "work" / "init.npz")
    assert len(xyz) > 2000 and stages["init"]["result"]["source"] == "depth" and rgb.min() >= 0 and rgb.max() <= 1
    lo, hi = scene.bounds(plant_only=True)
    inside = np.all((xyz > lo) & (xyz < hi), axis=1)
    dist, _ = cKDTree(scene.gaussians.means).query(xyz[inside])
    assert inside.sum() > 1000 and np.median(dist) < 0.004, np.median(dist)
    # a re-run resumes: every stage finished earlier is skipped
    rec2 = Recorder()
    reconstruct(bop, tmp_path / "out", ReconstructConfig(), until="init", progress=rec2)
    assert rec2.finished == [("sfm", True), ("align", True), ("init", True)]
    # a later stage's argument: that stage again, not the earlier ones
    rec3 = Recorder()
    stages = reconstruct(bop, tmp_path / "out", ReconstructConfig(voxel_m=0.01), until="init", progress=rec3)
    assert rec3.finished == [("sfm", True), ("align", True), ("init", False)]
    assert stages["init"]["result"]["points"] < len(xyz)
    # other SfM arguments are refused without --overwrite
    with pytest.raises(FlopeError, match="matching differs.*--overwrite"):
        reconstruct(bop, tmp_path / "out", ReconstructConfig(matching="sequential", voxel_m=0.01), until="init")


def test_not_a_reconstruction_folder_is_not_touched(bop, tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("x")
    with pytest.raises(FlopeError, match="not empty"):
        reconstruct(bop, tmp_path / "busy", until="sfm")
    assert [p.name for p in (tmp_path / "busy").iterdir()] == ["keep.txt"]


@pytest.fixture(scope="module")
def images_only(plant, tmp_path_factory):
    from flope.geometry import d405_color_camera
    from flope.testing.capture import plant_centre, render_capture, sweep_poses, write_images

    cam = d405_color_camera(W, H)
    poses = sweep_poses(plant_centre(plant[0]), 16, radius_m=0.8, arc_deg=120.0)
    rgbs, _ = render_capture(plant[0], poses, cam, depth_noise=False)
    root = tmp_path_factory.mktemp("imgs")
    write_images(root / "images", rgbs)
    (root / "intrinsics.yaml").write_text(f"fx: {cam.fx}\nfy: {cam.fy}\ncx: {cam.cx}\ncy: {cam.cy}\nw: {W}\nh: {H}\n")
    return root


def test_no_scale_refused_then_resumed(images_only, tmp_path):
    cfg = ReconstructConfig(poses="sfm", intrinsics=str(images_only / "intrinsics.yaml"))
    out = tmp_path / "out"
    with pytest.raises(FlopeError, match="no metric scale.*--marker-size M.*--scale S"):
        reconstruct(images_only / "images", out, cfg, until="align")
    state = json.loads((out / STATE_JSON).read_text())
    assert state["stages"]["sfm"]["status"] == "done" and state["stages"]["align"]["status"] == "failed"
    assert (out / "work" / "sparse.npz").is_file()
    rec = Recorder()
    cfg.scale = 0.05
    stages = reconstruct(images_only / "images", out, cfg, until="align", progress=rec)
    assert rec.finished == [("sfm", True), ("align", False)]
    assert stages["align"]["result"]["scale_from"] == "given"


def test_cli_reports_one_line(images_only, tmp_path):
    from typer.testing import CliRunner

    from flope.cli import app

    r = CliRunner().invoke(app, ["reconstruct", str(images_only / "images"), str(tmp_path / "o"), "--poses", "known",
                                 "--until", "sfm"])
    assert r.exit_code == 2
    assert "has no camera poses" in r.output and "--poses sfm" in r.output
    assert not (tmp_path / "o").exists()   # refused before anything was written
    r = CliRunner().invoke(app, ["reconstruct", str(images_only / "images"), str(tmp_path / "o2"), "--poses", "guess"])
    assert r.exit_code == 2 and "--poses: expected known, sfm or auto" in r.output


def test_full_run_writes_a_flope_scene(plant, tmp_path):
    """Every stage on a small flope dataset (16 views at 128x96, 80 iterations on the CPU)."""
    pytest.importorskip("torch")
    import cv2

    from flope.dataset import RenderConfig, render_dataset
    from flope.scene import load_scene

    ds = render_dataset(plant[1], tmp_path / "ds", RenderConfig(views=16, width=128, height=96, seed=5))["out"]
    cfg = ReconstructConfig(iterations=80, device="cpu", max_init_points=20_000)
    stages = reconstruct(ds, tmp_path / "out", cfg, progress=Recorder())
    assert list(stages) == ["sfm", "align", "init", "train", "write"]
    out = tmp_path / "out"
    with pytest.warns(FlopeWarning, match="the scene has no flowers"):   # annotated next, with flope annotate
        scene = load_scene(out)
    assert len(scene.gaussians) > 1000 and scene.flowers == [] and scene.meta["units"] == "m"
    lo, hi = np.array(scene.meta["plant_bounds"])
    assert np.all(hi > lo)
    report = json.loads((out / "reconstruct.json").read_text())
    m = report["metrics"]
    assert m["test_views"] == 2 and len(m["psnr_db_per_view"]) == 2
    # the training improved on its start: the initial points rendered from the held-out views
    from flope.geometry import PinholeCamera
    from flope.reconstruct.init import load_points
    from flope.reconstruct.metrics import psnr
    from flope.reconstruct.train import init_params, to_cloud
    from flope.render import rasterize

    xyz, rgb = load_points(out / "work" / "init.npz")
    start = to_cloud(init_params(xyz, rgb, 0, 0.1))
    al = json.loads((out / "work" / "alignment.json").read_text())
    view_ids = report["stages"]["train"]["result"]["test_ids"]
    from flope.dataset import BopDataset

    views = BopDataset(ds)
    before = np.mean([psnr(rasterize(start, PinholeCamera.from_K(views[k].K, 128, 96), np.array(al["world_from_camera"][k]),
                                     backend="numba").rgb, views[k].rgb / 255.0) for k in view_ids])
    # measured: 6.4 dB at the start, 10.3 dB after 80 iterations (the greenhouse beyond the depth range stays black)
    assert np.isfinite(m["psnr_db"]) and m["psnr_db"] > before + 1.0 and 0.0 < m["ssim"] <= 1.0, (before, m)
    assert report["stages"]["train"]["result"]["iterations"] == 80
    sheet = cv2.imread(str(out / "preview.jpg"))
    assert sheet is not None and sheet.shape[1] == 2 * 320 + 4
    rec = Recorder()
    reconstruct(ds, out, cfg, progress=rec)
    assert all(skipped for _, skipped in rec.finished) and len(rec.finished) == 5
