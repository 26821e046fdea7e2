"""BOP datasets: files, consistency with the scene, determinism, resume, refusal to overwrite."""

import json

import numpy as np
import pytest

from flope.dataset import BopDataset, RenderConfig, make_contact_sheet, render_dataset
from flope.errors import FormatError, OutputExistsError
from flope.views import DepthSensorConfig
from flope.scene import Flower, GaussianCloud, Scene, save_scene
from flope.geometry.rotations import frame_from_z
from flope.views import ViewSamplerConfig

from conftest import disc_flower_cloud, write_toy_scene


@pytest.fixture(scope="module")
def toy_scene_dir(tmp_path_factory):
    """Three disc flowers over a green leaf disc, with a distant backdrop."""
    return write_toy_scene(tmp_path_factory.mktemp("toy") / "scene")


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


@pytest.mark.slow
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
    # the views whose files were written before the stop are reused (the writer thread may have
    # finished one more than progress had reported), the rest rendered
    assert summary["reused"] >= 2 and summary["reused"] + summary["rendered"] == 4
    clean = tmp_path / "clean"
    render_dataset(toy_scene_dir, clean, small_cfg())
    sd = "synth/000000"
    for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json", "rgb/000003.jpg"):
        assert (out / sd / name).read_bytes() == (clean / sd / name).read_bytes()
    again = render_dataset(toy_scene_dir, out, small_cfg())  # finished: nothing to do
    assert again["rendered"] == 0


def test_resume_redoes_views_whose_files_were_damaged(toy_scene_dir, tmp_path):
    """A resumed render trusts a finished view only while its files are the ones it wrote:
    a truncated JPEG, a deleted depth PNG, a flipped byte in a mask are rendered again, and
    the temporaries of interrupted atomic writes are removed."""
    out, clean = tmp_path / "ds", tmp_path / "clean"
    render_dataset(toy_scene_dir, clean, small_cfg())
    render_dataset(toy_scene_dir, out, small_cfg())
    sd = out / "synth/000000"
    meta = json.loads((out / "flope_dataset.json").read_text())
    meta["complete"] = False  # as an interrupted run leaves it
    (out / "flope_dataset.json").write_text(json.dumps(meta))
    jpg = sd / "rgb/000001.jpg"
    jpg.write_bytes(jpg.read_bytes()[: jpg.stat().st_size // 2])
    (sd / "depth/000002.png").unlink()
    mask = sorted((sd / "mask_visib").glob("000003_*.png"))[0]
    b = bytearray(mask.read_bytes())
    b[len(b) // 2] ^= 0xFF
    mask.write_bytes(bytes(b))
    stray = sd / "rgb/.000000.jpg.k3j2h1.jpg"
    stray.write_bytes(b"half a jpeg")
    summary = render_dataset(toy_scene_dir, out, small_cfg())
    assert summary["rendered"] == 3 and summary["reused"] == 1
    assert not stray.exists()
    for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json", "rgb/000001.jpg", "depth/000002.png",
                 f"mask_visib/{mask.name}"):
        assert (sd / name).read_bytes() == (clean / "synth/000000" / name).read_bytes(), name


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
    """px_count_all is each flower's pixel count in a full-frame render of its Gaussians alone:
    the counts taken from the view's own pass equal those renders exactly."""
    from flope.dataset.render_job import ViewRenderer
    from flope.render import count_alone_by_rendering, rasterize
    from flope.scene import load_scene
    from flope.views import sample_view_poses

    scene = load_scene(toy_scene_dir)
    cfg = small_cfg(width=320, height=240)
    vr = ViewRenderer(scene, cfg, tmp_path)
    checked = 0
    for T in sample_view_poses(scene, 6, seed=11, config=cfg.sampler):
        out = rasterize(vr.prepared, vr.cam, T, count_alone=True)
        alone = count_alone_by_rendering(vr.prepared, vr.cam, T, backend="numba")
        assert out.px_count_alone == alone
        v = vr.render(0, T)
        for g in v.gts:
            assert g["px_count_all"] == max(alone.get(g["flower_id"], 0), g["px_count_visib"])
            checked += 1
    assert checked >= 6


def test_flower_ids_that_do_not_fit_the_id_image_are_refused(tmp_path):
    """The id PNG holds id + 1 in a uint16: an id of 65535 or more would wrap into another
    flower's (or no flower's) mask, so the render refuses it naming the file and the field."""
    from flope.dataset.bop import MAX_FLOWER_ID

    g = disc_flower_cloud([0.0, 0.0, 0.3], [0.0, 0.0, -1.0], 0.02, fid=MAX_FLOWER_ID + 1)
    fl = Flower(MAX_FLOWER_ID + 1, np.array([0.0, 0.0, 0.3]), frame_from_z(np.array([0.0, 0.0, -1.0])), 0.02)
    save_scene(tmp_path / "scene", Scene(g, [fl], {}))
    with pytest.raises(FormatError, match=r"(gaussians\.ply: flower_id|flowers\.json: id): .*65535"):
        render_dataset(tmp_path / "scene", tmp_path / "ds", small_cfg())


def test_views_written_on_the_writer_thread_match_the_synchronous_path(toy_scene_dir, tmp_path):
    """render_views (files written on a thread while the next view renders) writes the same
    files, byte for byte, and the same labels as rendering and writing each view in turn; an
    error on the writer thread reaches the caller."""
    from flope.dataset.render_job import ViewRenderer, render_views
    from flope.scene import load_scene
    from flope.views import sample_view_poses

    scene = load_scene(toy_scene_dir)
    cfg = small_cfg(width=160, height=120)
    poses = sample_view_poses(scene, 4, seed=3, config=cfg.sampler)
    a, b = tmp_path / "a", tmp_path / "b"
    seen = []
    parts_a = render_views(ViewRenderer(scene, cfg, a), list(enumerate(poses)), on_done=lambda d: seen.append(d["im_id"]))
    vr_b = ViewRenderer(scene, cfg, b)
    parts_b = {i: vr_b.render_view(i, T) for i, T in enumerate(poses)}
    assert sorted(seen) == [0, 1, 2, 3]
    for i in range(4):
        assert parts_a[i]["gts"] == parts_b[i]["gts"] and parts_a[i]["files"] == parts_b[i]["files"]
        for rel, (size, _) in parts_a[i]["files"].items():
            assert (a / rel).read_bytes() == (b / rel).read_bytes() and (a / rel).stat().st_size == size
    bad = tmp_path / "bad"
    (bad / "synth" / "000000").mkdir(parents=True)
    (bad / "synth" / "000000" / "rgb").write_text("not a folder")
    with pytest.raises(OSError):
        render_views(ViewRenderer(scene, cfg, bad), list(enumerate(poses)))


@pytest.mark.parametrize("width,height", [(160, 120), (131, 37), (8, 1), (1, 9)])
def test_bilevel_mask_png_equals_the_whole_mask(width, height):
    """encode_png_bilevel from a box's rows decodes (cv2 and PIL) to the whole-image mask, for
    boxes at every edge, widths that are not a multiple of 8, a full-image box and an empty one."""
    import io

    import cv2
    from PIL import Image

    from flope.dataset.bop import encode_png_bilevel

    g = np.random.default_rng(width * 1000 + height)
    boxes = [(0, 0, width, height), (0, 0, 1, 1), (width - 1, height - 1, 1, 1), (0, 0, 0, 0)]
    for _ in range(6):
        x0, y0 = int(g.integers(0, width)), int(g.integers(0, height))
        boxes.append((x0, y0, int(g.integers(1, width - x0 + 1)), int(g.integers(1, height - y0 + 1))))
    for x0, y0, w, h in boxes:
        crop = g.random((h, w)) < 0.5
        whole = np.zeros((height, width), bool)
        whole[y0:y0 + h, x0:x0 + w] = crop
        data = encode_png_bilevel(height, width, x0, y0, crop)
        assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), whole * np.uint8(255))
        img = Image.open(io.BytesIO(data))
        assert img.mode == "1" and np.array_equal(np.asarray(img), whole)
    with pytest.raises(ValueError):
        encode_png_bilevel(height, width, width, 0, np.ones((1, 1), bool))


def test_view_writer_thread_runs_at_lower_priority(tmp_path):
    """The writer thread (and the file threads it starts) runs niced, so that the next view's
    render keeps the cores; the caller's own priority is untouched."""
    import os
    import sys
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from flope.dataset.render_job import ViewRenderer, ViewWriter
    from flope.scene import load_scene

    if not sys.platform.startswith("linux"):
        pytest.skip("per-thread nice values are Linux's")

    def nice_here():
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    def nice_of_a_thread_started_here():
        with ThreadPoolExecutor(1) as ex:
            return ex.submit(nice_here).result()

    vr = ViewRenderer(load_scene(write_toy_scene(tmp_path / "scene")), RenderConfig(views=1, seed=0, width=64, height=48),
                      tmp_path / "out")
    base = nice_here()
    with ViewWriter(vr, nice=5) as w:
        got = w._pool.submit(nice_here).result()
        child = w._pool.submit(nice_of_a_thread_started_here).result()
    assert got == min(19, base + 5) and child == got
    assert nice_here() == base
