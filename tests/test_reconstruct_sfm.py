"""pycolmap SfM on rendered views of the embedded plant: poses after similarity alignment,
metric scale and gravity from depth, triangulation with known poses, images that do not register."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from flope.errors import FlopeError
from flope.geometry import d405_color_camera, pose_errors_after_alignment, transform_poses, umeyama_similarity
from flope.reconstruct.align import align_model, scale_from_depth, truth_report
from flope.reconstruct.inputs import Capture, load_capture
from flope.reconstruct.sfm import run_sfm, triangulate_known

W, H, N = 320, 240, 24


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """24 views over half a circle around the default plant, 0.8 m away, RGB + D405 depth."""
    from flope.plant import make_default_plant
    from flope.testing.capture import plant_centre, render_capture, sweep_poses, write_images

    scene = make_default_plant(0)
    cam = d405_color_camera(W, H)
    poses = sweep_poses(plant_centre(scene), N, radius_m=0.8, height_m=0.25, arc_deg=180.0)
    rgbs, depths = render_capture(scene, poses, cam, depth_noise=True, seed=0)
    root = tmp_path_factory.mktemp("sweep")
    write_images(root / "images", rgbs)
    return {"scene": scene, "cam": cam, "poses": poses, "depths": depths, "root": root}


@pytest.fixture(scope="module")
def sfm(sweep):
    cap = load_capture(sweep["root"] / "images", intrinsics=sweep["cam"].K)
    model, notes = run_sfm(cap, sweep["root"] / "work", matching="exhaustive", threads=2)
    return cap, model, notes


def test_umeyama_recovers_a_similarity(rng):
    from flope.geometry import random_rotmat, similarity_matrix

    src = rng.normal(size=(20, 3))
    T = similarity_matrix(random_rotmat(rng), 0.37, rng.normal(size=3))
    assert np.allclose(umeyama_similarity(src, src @ T[:3, :3].T + T[:3, 3]), T, atol=1e-10)


def test_sfm_recovers_the_camera_poses(sweep, sfm):
    cap, model, notes = sfm
    assert len(model.image_index) == N and notes == []
    err = pose_errors_after_alignment(model.world_from_camera, sweep["poses"][model.image_index])
    # measured: rotation 0.62 deg median (0.68 max), centres 1.4 mm median (3.9 mm max)
    assert err["rotation_deg"].max() < 2.0, err["rotation_deg"]
    assert np.median(err["translation_m"]) < 0.006 and err["translation_m"].max() < 0.015, err["translation_m"]
    assert model.summary()["mean_reprojection_px"] < 1.0 and len(model.xyz) > 1000


def test_metric_scale_and_gravity_from_depth(sweep, sfm):
    cap, model, _ = sfm
    cap_d = Capture(cap.source, cap.kind, cap.names, cap.images, cap.K, depths=sweep["depths"])
    s, info = scale_from_depth(model, sweep["depths"])
    assert info["samples"] > 1000
    al = align_model(model, cap_d, poses_given=False)
    assert al.scale_from == "depth" and al.up_from == "ground plane"
    rep = truth_report(transform_poses(al.world_from_model, model.world_from_camera), sweep["poses"][model.image_index])
    # measured: scale error 0.2 %, up 1.0 deg; the plant region holds the true plant's centre
    assert rep["scale_error"] < 0.02 and rep["up_error_deg"] < 3.0, rep
    assert rep["after_rigid"]["translation_mm"]["median"] < 30.0, rep
    lo, hi = np.array(al.plant_bounds)
    assert lo[2] <= 0.01 and hi[2] > 0.3 and np.all(hi - lo < 2.0)
    # without depth, metric poses or a marker there is no scale: one line saying what to pass
    with pytest.raises(FlopeError, match="no metric scale.*--marker-size"):
        align_model(model, cap, poses_given=False)


def test_known_pose_triangulation_lands_on_the_plant(sweep):
    from scipy.spatial import cKDTree

    cap = load_capture(sweep["root"] / "images", intrinsics=sweep["cam"].K)
    cap.world_from_camera, cap.poses_metric = sweep["poses"], True
    model, _ = triangulate_known(cap, sweep["root"] / "work_known", threads=2)
    assert len(model.xyz) > 1000 and np.allclose(model.world_from_camera, sweep["poses"])
    lo, hi = sweep["scene"].bounds(plant_only=True)
    on_plant = np.all((model.xyz > lo) & (model.xyz < hi), axis=1)
    assert on_plant.sum() > 200
    dist, _ = cKDTree(sweep["scene"].gaussians.means).query(model.xyz[on_plant])
    # measured: 7.5 mm median to the nearest plant Gaussian (a pixel spans 5 mm at 0.8 m)
    assert np.median(dist) < 0.012, np.median(dist)


def test_images_that_share_no_features_are_refused(tmp_path):
    from flope.testing.capture import write_images

    flat = [np.full((H, W, 3), 90 + 10 * i, np.uint8) for i in range(5)]
    write_images(tmp_path / "flat", flat)
    cap = load_capture(tmp_path / "flat", intrinsics=d405_color_camera(W, H).K)
    with pytest.raises(FlopeError, match="share too few features") as e:
        run_sfm(cap, tmp_path / "work")
    assert "\n" not in str(e.value)
    with pytest.raises(FlopeError, match="too few for SfM"):
        run_sfm(Capture(cap.source, cap.kind, cap.names[:2], cap.images[:2], cap.K[:2]), tmp_path / "work2")


def test_sfm_estimates_the_focal_length_without_intrinsics(sweep, tmp_path):
    """Images with no intrinsics (a video, a photo folder): one focal length is estimated."""
    from flope.testing.capture import plant_centre, render_capture, sweep_poses, write_images

    cam = d405_color_camera(320, 180)          # square pixels: fx = fy = 161.25
    poses = sweep_poses(plant_centre(sweep["scene"]), 16, radius_m=0.8, height_m=0.25, arc_deg=120.0)
    rgbs, _ = render_capture(sweep["scene"], poses, cam, depth_noise=False)
    cap = load_capture(write_images(tmp_path / "images", rgbs))
    assert cap.K is None
    model, _ = run_sfm(cap, tmp_path / "work", matching="exhaustive", threads=2)
    assert len(model.image_index) >= 14
    f = model.K[0, 0, 0]
    assert np.allclose(model.K[:, 0, 0], f) and np.allclose(model.K[:, 1, 1], f)
    # measured: 160.8 px, 0.3 % off the true 161.25 px
    assert abs(f / cam.fx - 1) < 0.05, f
    err = pose_errors_after_alignment(model.world_from_camera, poses[model.image_index])
    assert err["rotation_deg"].max() < 3.0, err["rotation_deg"]
