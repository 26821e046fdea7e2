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
