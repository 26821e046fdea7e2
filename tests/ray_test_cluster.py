"""A real two-node Ray cluster on 127.0.0.1 for the tests (`ray start`, token auth), used through
the ``ray_cluster`` / ``ray_driver`` fixtures of ``conftest.py``. Import this module before
``ray``: it gives this process the cluster's auth token, which Ray reads once."""

from __future__ import annotations

import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOKEN = secrets.token_hex(32)  # the test cluster's own auth token
# this process joins the test cluster as a driver too
os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=TOKEN)


def cluster_env() -> dict:
    """The environment of the cluster's nodes and of drivers started as subprocesses."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]), RAY_USAGE_STATS_ENABLED="0",
               RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=TOKEN)
    env.setdefault("NUMBA_CACHE_DIR", str(Path(sys.prefix) / "numba-cache"))
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cluster_procs(temp_dir: str) -> list:
    """The processes of the test's own cluster: those whose command line names its temp dir,
    and their descendants (Ray's agents and workers rename themselves)."""
    import psutil

    found = {}
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            if p.pid != os.getpid() and any(temp_dir in a for a in (p.info["cmdline"] or [])):
                found[p.pid] = p
                for c in p.children(recursive=True):
                    found[c.pid] = c
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return list(found.values())


@contextmanager
def two_node_cluster():
    """A head node (2 CPUs) and a second node (1 CPU) on 127.0.0.1, in a temp dir of their own;
    yields ``{"address", "temp_dir", "env"}``. Torn down by stopping exactly the processes of
    this cluster (`ray stop` would stop every Ray cluster of the machine's user)."""
    import psutil
    import ray

    temp_dir = tempfile.mkdtemp(prefix="fr", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    port = _free_port()
    env = cluster_env()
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
        procs = _cluster_procs(temp_dir)
        for p in procs:
            try:
                p.terminate()
            except psutil.NoSuchProcess:
                pass
        _, alive = psutil.wait_procs(procs, timeout=4)
        for p in alive:
            p.kill()
        psutil.wait_procs(alive, timeout=4)
        shutil.rmtree(temp_dir, ignore_errors=True)
