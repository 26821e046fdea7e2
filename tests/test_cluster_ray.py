"""flope render --ray on a real two-node Ray cluster started by the test (`ray start`), against
the plain render: byte-identical labels, a worker lost mid-run, a driver stopped and resumed,
fsspec outputs, and the one-line errors."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("fsspec")

from conftest import write_toy_scene  # noqa: E402
from flope.dataset import RenderConfig, render_dataset  # noqa: E402
from flope.views import ViewSamplerConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LABELS = ("scene_gt.json", "scene_gt_info.json", "scene_camera.json")
VIEWS, W, H, SEED = 8, 160, 120, 3
SAMPLER = dict(min_dist_m=0.12, max_dist_m=0.3, flower_target_prob=1.0, look_jitter_m=0.0)


def _cfg(views=VIEWS, width=W, height=H) -> RenderConfig:
    return RenderConfig(views=views, seed=SEED, width=width, height=height, sampler=ViewSamplerConfig(**SAMPLER))


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]), RAY_USAGE_STATS_ENABLED="0")
    env.setdefault("NUMBA_CACHE_DIR", str(Path(sys.prefix) / "numba-cache"))
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cluster_pids(temp_dir: str) -> list[int]:
    """The processes of the test's own cluster: those whose command line names its temp dir."""
    import psutil

    pids = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            if any(temp_dir in a for a in (p.info["cmdline"] or [])):
                pids.append(p.info["pid"])
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return pids


@pytest.fixture(scope="module")
def cluster():
    """A head node (2 CPUs) and a second node (1 CPU) on 127.0.0.1, in a temp dir of their own.
    Torn down by stopping exactly the processes of this cluster (`ray stop` would stop every
    Ray cluster of the machine's user)."""
    import psutil

    temp_dir = tempfile.mkdtemp(prefix="fr", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    port = _free_port()
    env = _env()
    common = ["--node-ip-address", "127.0.0.1", "--disable-usage-stats", "--object-store-memory", str(80 << 20)]
    head = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--num-cpus", "2", "--port", str(port),
            "--temp-dir", temp_dir, "--include-dashboard=false"] + common
    try:
        subprocess.run(head, env=env, check=True, capture_output=True, timeout=120)
        node = [sys.executable, "-m", "ray.scripts.scripts", "start", "--address", f"127.0.0.1:{port}", "--num-cpus", "1",
                "--temp-dir", temp_dir] + common
        subprocess.run(node, env=env, check=True, capture_output=True, timeout=120)
        yield {"address": f"127.0.0.1:{port}", "temp_dir": temp_dir, "env": env}
    finally:
        if ray.is_initialized():
            ray.shutdown()
        procs = [psutil.Process(pid) for pid in _cluster_pids(temp_dir) if pid != os.getpid()]
        for p in procs:
            try:
                p.terminate()
            except psutil.NoSuchProcess:
                pass
        _, alive = psutil.wait_procs(procs, timeout=10)
        for p in alive:
            p.kill()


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


def test_ray_render_labels_match_the_plain_render_byte_for_byte(cluster, scene, plain, tmp_path):
    """`flope render --ray` on the two-node cluster, to a local folder and to a file:// URI:
    the same labels, byte for byte, and the same image files as the render on one machine."""
    out = tmp_path / "ray_ds"
    r = _flope(_render_args(scene, str(out)) + ["--ray", "--ray-address", cluster["address"]], cluster["env"])
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    assert summary["rendered"] == VIEWS and summary["ray_tasks_at_once"] == 3  # 2 + 1 CPUs: both nodes used
    _same_labels(plain, out)
    for f in (plain / "synth/000000").rglob("*.png"):
        assert (out / f.relative_to(plain)).read_bytes() == f.read_bytes()
    # the same through RAY_ADDRESS, to a file:// URI (uploaded by the tasks, not written in place)
    remote = tmp_path / "remote"
    env = dict(cluster["env"], RAY_ADDRESS=cluster["address"])
    r = _flope(_render_args(scene, f"file://{remote}") + ["--ray"], env)
    assert r.returncode == 0, r.stderr[-2000:]
    for name in LABELS:
        assert (remote / "synth/000000" / name).read_bytes() == (plain / "synth/000000" / name).read_bytes()
    assert json.loads((remote / "flope_dataset.json").read_text())["complete"] is True
    assert not [p for p in remote.rglob(".*.up")]
    # a second run finds every view there and renders none
    r = _flope(_render_args(scene, f"file://{remote}") + ["--ray"], env)
    assert r.returncode == 0 and json.loads(r.stdout[r.stdout.index("{"):])["reused"] == VIEWS


def crash_on_first_try(scene, cfg, views, root, dest_uri, threads, key):
    """A Ray task whose worker process dies (os._exit) the first time it runs the shard of view 0."""
    from flope.cluster import render_shard

    marker = Path(root).parent / "worker-died"
    if views[0][0] == 0 and not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)
    return render_shard(scene, cfg, views, root, dest_uri, threads, key)


def test_a_worker_that_dies_is_retried_and_the_dataset_is_complete(cluster, scene, plain, tmp_path):
    from flope.cluster import RayOptions, render_dataset_ray

    out = tmp_path / "ds"
    s = render_dataset_ray(scene, out, _cfg(), options=RayOptions(address=cluster["address"], views_per_task=2),
                           task=crash_on_first_try)
    assert (tmp_path / "worker-died").exists()  # the first try of view 0's task did die
    assert s["rendered"] == VIEWS
    _same_labels(plain, out)
    # without retries the lost task fails the render with one line, and the finished views stay
    out2 = tmp_path / "again" / "ds"
    with pytest.raises(Exception, match=r"a render task failed .*run the same command again to resume"):
        render_dataset_ray(scene, out2, _cfg(), options=RayOptions(address=cluster["address"], views_per_task=2,
                                                                   max_retries=0), task=crash_on_first_try)
    ray.shutdown()


def test_a_stopped_driver_resumes(cluster, scene, tmp_path):
    """The driver is killed once a few views are done; the same command finishes the dataset,
    keeping the views done before, with the labels of a plain render."""
    views, width, height = 24, 320, 240
    out = tmp_path / "ds"
    args = _render_args(scene, str(out), views, width, height) + ["--ray", "--ray-address", cluster["address"]]
    proc = subprocess.Popen([sys.executable, "-m", "flope.cli", *args], env=cluster["env"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = out / "synth/000000/.parts"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 180 and proc.poll() is None and len(list(parts.glob("*.json"))) < 2:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    done_before = len(list(parts.glob("*.json")))
    assert 2 <= done_before < views, done_before
    r = _flope(args, cluster["env"])
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout[r.stdout.index("{"):])
    assert s["reused"] >= done_before - 3 and s["reused"] + s["rendered"] == views and s["rendered"] > 0
    ref = tmp_path / "plain"
    render_dataset(scene, ref, _cfg(views, width, height))
    for name in LABELS:
        assert (ref / "synth/000000" / name).read_bytes() == (out / "synth/000000" / name).read_bytes()


def test_outputs_are_validated_with_one_line_errors(scene, tmp_path):
    env = _env()
    for uri, msg in (("nope://bucket/ds", "unknown storage protocol 'nope'"),
                     ("s3://bucket/ds", "the s3:// protocol needs a package that is not installed")):
        r = _flope(_render_args(scene, uri) + ["--ray"], env)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = _flope(_render_args(scene, f"file://{tmp_path}/x"), env)
    assert r.returncode == 2 and "a URI output needs --ray" in r.stderr
    # without ray installed, --ray names the extra to install
    code = ("import sys; sys.modules['ray'] = None; from flope.cli import main; "
            f"sys.exit(main({_render_args(scene, str(tmp_path / 'x')) + ['--ray']!r}))")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and 'this command needs ray: pip install "flope[ray]"' in r.stderr, r.stderr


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
