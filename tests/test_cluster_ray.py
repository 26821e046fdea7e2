"""flope render --ray on a real two-node Ray cluster started by the test (`ray start`), against
the plain render: byte-identical labels, a worker lost mid-run, a driver stopped and resumed,
fsspec outputs, and the one-line errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import ray_test_cluster  # noqa: F401  (first: it gives this process the test cluster's auth token)

ray = pytest.importorskip("ray")
pytest.importorskip("fsspec")

from conftest import write_toy_scene  # noqa: E402
from flope.dataset import RenderConfig, render_dataset  # noqa: E402
from flope.errors import FlopeError  # noqa: E402
from flope.views import ViewSamplerConfig  # noqa: E402

LABELS = ("scene_gt.json", "scene_gt_info.json", "scene_camera.json")
VIEWS, W, H, SEED = 8, 160, 120, 3
SAMPLER = dict(min_dist_m=0.12, max_dist_m=0.3)  # what the CLI options below set


def _cfg(views=VIEWS, width=W, height=H) -> RenderConfig:
    return RenderConfig(views=views, seed=SEED, width=width, height=height, sampler=ViewSamplerConfig(**SAMPLER))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_toy_scene(tmp_path_factory.mktemp("scene") / "toy")


@pytest.fixture(scope="module")
def plain(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("plain") / "ds"
    render_dataset(scene, out, _cfg())
    return out


def _same_labels(a: Path, b: Path) -> None:
    for name in LABELS:
        assert (a / "synth/000000" / name).read_bytes() == (b / "synth/000000" / name).read_bytes(), name
    names = sorted(p.name for p in (b / "synth/000000/.parts").glob("*.json"))
    assert names == [f"{i:06d}.json" for i in range(VIEWS)]  # every view finished


def _flope(args: list[str], env: dict, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flope.cli", *args], env=env, capture_output=True, text=True,
                          timeout=240, **kw)


def _render_args(scene: Path, out: str, views=VIEWS, width=W, height=H) -> list[str]:
    return ["render", str(scene), out, "--views", str(views), "--seed", str(SEED), "--width", str(width),
            "--height", str(height), "--min-dist", "0.12", "--max-dist", "0.3", "--no-sheet"]


def test_ray_render_labels_match_the_plain_render_byte_for_byte(ray_cluster, scene, plain, tmp_path):
    """`flope render --ray` on the two-node cluster named by RAY_ADDRESS: the same labels, byte
    for byte, and the same image files as the render on one machine."""
    out = tmp_path / "ray_ds"
    env = dict(ray_cluster["env"], RAY_ADDRESS=ray_cluster["address"])
    r = _flope(_render_args(scene, str(out)) + ["--ray"], env)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    assert summary["rendered"] == VIEWS and summary["ray_tasks_at_once"] == 3  # 2 + 1 CPUs: both nodes used
    _same_labels(plain, out)
    for f in (plain / "synth/000000").rglob("*.png"):
        assert (out / f.relative_to(plain)).read_bytes() == f.read_bytes()


def test_ray_render_to_a_file_uri(ray_driver, scene, plain, tmp_path):
    """To a file:// URI the tasks upload each view (part file last) and the driver the label
    files: the same labels; a second run finds every view there and renders none."""
    from flope.cluster import render_dataset_ray

    remote = tmp_path / "remote"
    s = render_dataset_ray(scene, f"file://{remote}", _cfg(), options=ray_driver)
    assert s["rendered"] == VIEWS and s["out"] == f"file://{remote}"
    for name in LABELS:
        assert (remote / "synth/000000" / name).read_bytes() == (plain / "synth/000000" / name).read_bytes()
    assert json.loads((remote / "flope_dataset.json").read_text())["complete"] is True
    assert not list(remote.rglob(".*.up"))
    for f in (plain / "synth/000000").rglob("*.png"):
        assert (remote / f.relative_to(plain)).read_bytes() == f.read_bytes()
    # a view whose image went missing is rendered again, the others are kept
    (remote / "synth/000000/depth/000002.png").unlink()
    s = render_dataset_ray(scene, f"file://{remote}", _cfg(), options=ray_driver)
    assert (s["reused"], s["rendered"]) == (VIEWS - 1, 1)
    assert (remote / "synth/000000/depth/000002.png").read_bytes() == (plain / "synth/000000/depth/000002.png").read_bytes()


def crash_on_first_try(scene, cfg, views, root, dest_uri, threads, key):
    """A Ray task whose worker process dies (os._exit) the first time it runs the shard of view 0."""
    from flope.cluster import render_shard

    marker = Path(root).parent / "worker-died"
    if views[0][0] == 0 and not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)
    return render_shard(scene, cfg, views, root, dest_uri, threads, key)


def test_a_worker_that_dies_is_retried_and_the_dataset_is_complete(ray_driver, scene, plain, tmp_path):
    from dataclasses import replace

    from flope.cluster import render_dataset_ray

    out = tmp_path / "ds"
    s = render_dataset_ray(scene, out, _cfg(), options=replace(ray_driver, views_per_task=2), task=crash_on_first_try)
    assert (tmp_path / "worker-died").exists()  # the first try of view 0's task did die
    assert s["rendered"] == VIEWS
    _same_labels(plain, out)
    # without retries the lost task fails the render with one line, and the finished views stay
    out2 = tmp_path / "again" / "ds"
    with pytest.raises(FlopeError, match=r"a render task failed .*run the same command again to resume"):
        render_dataset_ray(scene, out2, _cfg(), options=replace(ray_driver, views_per_task=2, max_retries=0),
                           task=crash_on_first_try)
    assert (tmp_path / "again" / "worker-died").exists()


@pytest.mark.slow  # about a minute on 2 shared cores: a CLI driver started, killed, the render resumed
def test_a_stopped_driver_resumes(ray_cluster, ray_driver, scene, tmp_path):
    """The driver (`flope render --ray --ray-address`) is killed once a few views are done; the
    same render finishes the dataset, keeping the views done before, with the labels of a plain
    render."""
    from flope.cluster import render_dataset_ray

    views, width, height = 16, 240, 180
    out = tmp_path / "ds"
    args = _render_args(scene, str(out), views, width, height) + ["--ray", "--ray-address", ray_cluster["address"]]
    proc = subprocess.Popen([sys.executable, "-m", "flope.cli", *args], env=ray_cluster["env"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = out / "synth/000000/.parts"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and proc.poll() is None and len(list(parts.glob("*.json"))) < 2:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    done_before = len(list(parts.glob("*.json")))
    assert 2 <= done_before < views, done_before
    assert json.loads((out / "flope_dataset.json").read_text())["complete"] is False
    s = render_dataset_ray(scene, out, _cfg(views, width, height), options=ray_driver)
    assert s["reused"] >= done_before - 3 and s["reused"] + s["rendered"] == views and s["rendered"] > 0
    ref = tmp_path / "plain"
    render_dataset(scene, ref, _cfg(views, width, height))
    for name in LABELS:
        assert (ref / "synth/000000" / name).read_bytes() == (out / "synth/000000" / name).read_bytes()


def test_outputs_are_validated_with_one_line_errors(scene, tmp_path, monkeypatch, capsys):
    from flope.cli import main

    def run(args: list[str]) -> tuple[int, str]:
        with pytest.raises(SystemExit) as e:
            main(args)
        return e.value.code, capsys.readouterr().err

    for uri, msg in (("nope://bucket/ds", "unknown storage protocol 'nope'"),
                     ("s3://bucket/ds", "the s3:// protocol needs a package that is not installed")):
        code, err = run(_render_args(scene, uri) + ["--ray"])
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    code, err = run(_render_args(scene, f"file://{tmp_path}/x"))
    assert code == 2 and "a URI output needs --ray" in err
    # without ray installed, --ray names the extra to install
    monkeypatch.setitem(sys.modules, "ray", None)
    code, err = run(_render_args(scene, str(tmp_path / "x")) + ["--ray"])
    assert code == 2 and 'this command needs ray: pip install "flope[ray]"' in err, err
    assert not (tmp_path / "x").exists()


def test_memory_store_uploads_whole_files_and_lists_sizes(tmp_path):
    """The fsspec layer on memory:// (in this process): uploads, sizes, downloads, and a remote
    render's resume check (a part counts only when all its files are there at their sizes)."""
    from flope.cluster.ray_render import _remote_files_ok
    from flope.cluster.storage import RemoteOutput, parse_output

    t = parse_output("memory://bucket/ds")
    assert isinstance(t, RemoteOutput) and t.sizes() == {}
    a = tmp_path / "a.bin"
    a.write_bytes(b"x" * 1000)
    t.upload(a, "synth/000000/rgb/000000.jpg")
    t.upload(a, "flope_dataset.json")
    assert t.sizes() == {"synth/000000/rgb/000000.jpg": 1000, "flope_dataset.json": 1000}
    t.download("synth/000000/rgb/000000.jpg", tmp_path / "back" / "x.jpg")
    assert (tmp_path / "back" / "x.jpg").read_bytes() == a.read_bytes()
    ok = _remote_files_ok(t.sizes())
    assert ok(tmp_path, {"synth/000000/rgb/000000.jpg": [1000, "h"]})
    assert not ok(tmp_path, {"synth/000000/rgb/000000.jpg": [999, "h"]})
    assert not ok(tmp_path, {"synth/000000/depth/000000.png": [1000, "h"]}) and not ok(tmp_path, {})
    # file:// goes through a temporary name: no partial file under the final name
    f = parse_output(f"file://{tmp_path}/store")
    f.upload(a, "synth/000000/.parts/000000.json")
    assert (tmp_path / "store/synth/000000/.parts/000000.json").read_bytes() == a.read_bytes()
    assert [p.name for p in (tmp_path / "store/synth/000000/.parts").iterdir()] == ["000000.json"]
    import fsspec

    fsspec.filesystem("memory").rm("/bucket", recursive=True)


def test_fit_render_stage_through_ray(ray_driver, scene, tmp_path):
    """`flope fit --ray`: the fit's render stage through a RayRunner writes the same sets, label
    for label, as on this machine, and counts the cluster's task slots as its workers."""
    from dataclasses import replace

    from flope.cluster import RayRunner
    from flope.fit.config import FitConfig
    from flope.fit.progress import FitProgress
    from flope.fit.renders import run_render_stage
    from flope.fit.run import fit_args
    from flope.fit.state import FitState

    base = FitConfig(hours=1.0, device="cpu")
    cfg = replace(base, render=replace(base.render, width=W, height=H, workers=1, probe_views=2, train_views=3,
                                       val_views=2, test_views=2))
    results = {}
    for name, runner in (("local", None), ("ray", RayRunner(ray_driver))):
        st = FitState.open(tmp_path / name, fit_args(scene, None, cfg), "flope fit")
        st.begin("render", 60.0)
        _, results[name] = run_render_stage(st, scene, None, cfg, 60.0, FitProgress(), runner=runner)
        if runner is not None:
            assert st.record("render")["plan"]["workers"] == 3
    for s in ("train", "val", "test"):
        assert results["ray"]["sets"][s]["views"] == results["local"]["sets"][s]["views"]
        for name in LABELS:
            rel = Path("work/render") / s / "synth/000000" / name
            assert (tmp_path / "ray" / rel).read_bytes() == (tmp_path / "local" / rel).read_bytes(), (s, name)
