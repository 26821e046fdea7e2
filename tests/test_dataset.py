"""BOP datasets: files, consistency with the scene, determinism, resume, refusal to overwrite."""

import json

import numpy as np
import pytest

from flope.dataset import BopDataset, RenderConfig, make_contact_sheet, render_dataset
from flope.errors import OutputExistsError
from flope.views import DepthSensorConfig
from flope.scene import Flower, GaussianCloud, Scene, save_scene
from flope.geometry.rotations import frame_from_z
from flope.views import ViewSamplerConfig

from conftest import disc_flower_cloud


@pytest.fixture(scope="module")
def toy_scene_dir(tmp_path_factory):
    """Three disc flowers over a green leaf disc, with a distant backdrop."""
    rng = np.random.default_rng(0)
    specs = [([0.0, 0.0, 0.5], [1, 0, 0.3]), ([0.0, 0.06, 0.52], [0.8, 0.5, 0.2]), ([0.02, -0.05, 0.45], [0.2, -1, 0.5])]
    parts, flowers = [], []
    for i, (c, nrm) in enumerate(specs):
        parts.append(disc_flower_cloud(c, nrm, 0.015, n=500, rng=rng, fid=i))
        flowers.append(Flower(i, np.array(c, float), frame_from_z(np.array(nrm, float)), 0.015))
    parts.append(disc_flower_cloud([-0.03, 0.0, 0.48], [1, 0, 0], 0.12, n=3000, rng=rng, fid=-1, rgb=(0.2, 0.5, 0.15)))
    parts.append(disc_flower_cloud([-1.5, 0.0, 0.5], [1, 0, 0], 2.0, n=3000, rng=rng, fid=-1, rgb=(0.6, 0.7, 0.8)))
    scene = Scene(GaussianCloud.concat(parts), flowers,
                  {"plant_bounds": [[-0.1, -0.15, 0.35], [0.05, 0.15, 0.65]]})
    d = tmp_path_factory.mktemp("toy") / "scene"
    save_scene(d, scene)
    return d


def small_cfg(**kw):
    base = dict(views=4, seed=3, width=160, height=120,
                sampler=ViewSamplerConfig(min_dist_m=0.12, max_dist_m=0.3, flower_target_prob=1.0, look_jitter_m=0.0))
    base.update(kw)
    return RenderConfig(**base)


def test_bop_files_consistent_with_scene(toy_scene_dir, tmp_path):
    from flope.scene import load_scene

    out = tmp_path / "ds"
    summary = render_dataset(toy_scene_dir, out, small_cfg())
    assert summary["rendered"] == 4
    scene = load_scene(toy_scene_dir)
    ds = BopDataset(out)
    assert len(ds) == 4
    cam = json.loads((out / "camera.json").read_text())
    assert cam["width"] == 160 and cam["depth_scale"] == 0.1
    n_visible = 0
    for v in ds:
        assert v.rgb.shape == (120, 160, 3) and v.rgb.dtype == np.uint8
        assert v.depth_m.dtype == np.float32 and v.depth_m.max() <= DepthSensorConfig().max_depth_m + 0.25  # the D405 model's range (+ its noise)
        for g in v.gts:
            f = scene.flower(g.flower_id)
            # a flower's cam_t_m2c taken back to the world by the camera pose is its annotated position
            p_world = v.world_from_camera[:3, :3] @ g.t_camera_flower_m + v.world_from_camera[:3, 3]
            np.testing.assert_allclose(p_world, f.position_world, atol=1e-6)
            np.testing.assert_allclose(v.world_from_camera[:3, :3] @ g.R_camera_flower, f.R_world_flower, atol=1e-6)
            m = g.mask_visib
            assert m.sum() == g.px_count_visib
            assert np.array_equal(m, v.flower_id_map == g.flower_id)
            if g.px_count_visib:
                n_visible += 1
                ys, xs = np.nonzero(m)
                assert list(g.bbox_visib) == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
                assert 0 < g.visib_fract <= 1.0
    assert n_visible >= 4  # every view targets a flower
    # mask files on disk agree with the id map
    v0 = ds[0]
    if v0.gts:
        from flope.dataset.bop import GtFlower

        g = ds.ground_truth(v0.im_id)[0]
        assert np.array_equal(g.mask_visib, v0.flower_id_map == g.flower_id)


def test_deterministic_for_seed_and_parallel(toy_scene_dir, tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    render_dataset(toy_scene_dir, a, small_cfg())
    render_dataset(toy_scene_dir, b, small_cfg(workers=2))
    render_dataset(toy_scene_dir, c, small_cfg(seed=4))
    sd = "synth/000000"
    for name in ("rgb/000002.jpg", "depth/000002.png", "flower_id/000001.png", "scene_gt.json", "scene_camera.json"):
        assert (a / sd / name).read_bytes() == (b / sd / name).read_bytes(), name
    assert (a / sd / "scene_camera.json").read_bytes() != (c / sd / "scene_camera.json").read_bytes()


def test_interrupted_render_resumes(toy_scene_dir, tmp_path):
    out = tmp_path / "ds"

    class Stop(Exception):
        pass

    def progress(done, total):
        if done == 2:
            raise Stop

    with pytest.raises(Stop):
        render_dataset(toy_scene_dir, out, small_cfg(), progress=progress)
    with pytest.raises(Exception, match="did not finish"):
        BopDataset(out)
    summary = render_dataset(toy_scene_dir, out, small_cfg())
    assert summary["reused"] == 2 and summary["rendered"] == 2
    clean = tmp_path / "clean"
    render_dataset(toy_scene_dir, clean, small_cfg())
    sd = "synth/000000"
    for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json", "rgb/000003.jpg"):
        assert (out / sd / name).read_bytes() == (clean / sd / name).read_bytes()
    again = render_dataset(toy_scene_dir, out, small_cfg())  # finished: nothing to do
    assert again["rendered"] == 0


def test_never_silently_overwrites(toy_scene_dir, tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    with pytest.raises(OutputExistsError, match="not a flope dataset"):
        render_dataset(toy_scene_dir, out, small_cfg())
    assert (out / "precious.txt").read_text() == "keep me"
    other = tmp_path / "ds2"
    render_dataset(toy_scene_dir, other, small_cfg())
    with pytest.raises(OutputExistsError, match="other parameters"):
        render_dataset(toy_scene_dir, other, small_cfg(views=5))
    s = render_dataset(toy_scene_dir, other, small_cfg(views=5), overwrite=True)
    assert s["rendered"] == 5


def test_contact_sheet(toy_scene_dir, tmp_path):
    import cv2

    out = tmp_path / "ds"
    render_dataset(toy_scene_dir, out, small_cfg())
    png = make_contact_sheet(BopDataset(out), tmp_path / "sheet.png", n=4, cols=2, thumb_width=160)
    img = cv2.imread(str(png))
    assert img.shape[1] == 2 * 160 + 3 * 4
    # blue facing axes were drawn (pure-ish blue pixels exist)
    b, g, r = img[..., 0].astype(int), img[..., 1].astype(int), img[..., 2].astype(int)
    assert ((b > 200) & (r < 80) & (g < 120)).sum() > 10


def test_unoccluded_counts_match_flowers_rendered_alone(toy_scene_dir, tmp_path):
    from flope.dataset import bop
    from flope.dataset.render_job import ViewRenderer
    from flope.render import rasterize
    from flope.scene import load_scene
    from flope.views import sample_view_poses

    scene = load_scene(toy_scene_dir)
    cfg = small_cfg(width=320, height=240)
    vr = ViewRenderer(scene, cfg, tmp_path)
    checked = 0
    for T in sample_view_poses(scene, 6, seed=11, config=cfg.sampler):
        out = rasterize(vr.prepared, vr.cam, T)
        listed = bop.view_ground_truth(scene.flowers, T, vr.cam.K, 320, 240, out.flower_id, {})
        fast = vr.unoccluded_counts(listed, T)
        for g in listed:
            alone = vr.px_count_all(g["flower_id"], g["bbox_obj"], T)
            assert abs(fast[g["flower_id"]] - alone) <= max(3, 0.02 * alone), (g["flower_id"], fast, alone)
            checked += 1
    assert checked >= 6
