import os

import numpy as np
import pytest

os.environ.setdefault("YOLO_OFFLINE", "1")
os.environ.setdefault("YOLO_AUTOINSTALL", "false")


def disc_flower_cloud(center, normal, radius, n=400, rng=None, fid=0, rgb=(0.95, 0.95, 0.92)):
    """Gaussians forming a flat white disc (a toy flower) centred at ``center`` facing ``normal``."""
    from flope.geometry.rotations import frame_from_z, rotmat_to_unitquat_wxyz
    from flope.scene import GaussianCloud
    from flope.scene.gaussians import rgb_to_sh_dc

    rng = rng or np.random.default_rng(0)
    R = frame_from_z(np.asarray(normal, float))
    r = radius * np.sqrt(rng.random(n))
    a = rng.random(n) * 2 * np.pi
    local = np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], 1)
    means = local @ R.T + np.asarray(center, float)
    q = np.repeat(rotmat_to_unitquat_wxyz(R)[None], n, 0)
    sh = np.repeat(rgb_to_sh_dc(np.array(rgb))[None, None], n, 0)
    return GaussianCloud(means, sh, np.full(n, 4.0), np.log(np.tile([radius / 8, radius / 8, radius / 80], (n, 1))),
                         q, np.full(n, fid, np.int32))


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def write_toy_scene(folder):
    """Save a toy scene to ``folder``: three disc flowers over a green leaf disc, with a
    distant backdrop. Returns ``folder``."""
    import numpy as np

    from flope.geometry.rotations import frame_from_z
    from flope.scene import Flower, GaussianCloud, Scene, save_scene

    rng = np.random.default_rng(0)
    specs = [([0.0, 0.0, 0.5], [1, 0, 0.3]), ([0.0, 0.06, 0.52], [0.8, 0.5, 0.2]), ([0.02, -0.05, 0.45], [0.2, -1, 0.5])]
    parts, flowers = [], []
    for i, (c, nrm) in enumerate(specs):
        parts.append(disc_flower_cloud(c, nrm, 0.015, n=500, rng=rng, fid=i))
        flowers.append(Flower(i, np.array(c, float), frame_from_z(np.array(nrm, float)), 0.015))
    parts.append(disc_flower_cloud([-0.03, 0.0, 0.48], [1, 0, 0], 0.12, n=3000, rng=rng, fid=-1, rgb=(0.2, 0.5, 0.15)))
    parts.append(disc_flower_cloud([-1.5, 0.0, 0.5], [1, 0, 0], 2.0, n=3000, rng=rng, fid=-1, rgb=(0.6, 0.7, 0.8)))
    save_scene(folder, Scene(GaussianCloud.concat(parts), flowers,
                             {"plant_bounds": [[-0.1, -0.15, 0.35], [0.05, 0.15, 0.65]]}))
    return folder


@pytest.fixture(scope="session")
def ray_cluster():
    """The two-node test cluster of ``tests/ray_test_cluster.py``, one for the whole test run."""
    from ray_test_cluster import two_node_cluster  # first: it sets the auth token before ray is imported

    pytest.importorskip("ray")

    with two_node_cluster() as c:
        yield c


@pytest.fixture(scope="module")
def ray_driver(ray_cluster):
    """This process connected to the test cluster as a Ray driver (one job per test module);
    yields the :class:`flope.cluster.RayOptions` naming it."""
    import ray

    from flope.cluster import RayOptions, connect

    try:
        connect(RayOptions(address=ray_cluster["address"]))
        yield RayOptions(address=ray_cluster["address"])
    finally:
        ray.shutdown()
