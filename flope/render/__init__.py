"""Stage 3: CPU Gaussian-splatting rasterizer (+ a slow reference twin, + a gsplat backend).

    out = rasterize(gaussians, camera, world_from_camera, background_rgb=(0, 0, 0),
                    near=0.01, far=100.0, sh_degree=None, backend="auto", tile_size=16)

Conventions (docs/conventions.md): ``world_from_camera`` 4×4 with OpenCV camera axes (x right,
y down, z forward); pixel (u, v) = (column, row) with centres at integer coordinates
(u = fx·x/z + cx); depth is the **median z-depth**; wxyz quaternions; metres.

Image model: standard 3DGS (INRIA / gsplat), documented in :mod:`flope.render.reference`.
Backends: ``"numba"`` (tile-based CPU kernel, :mod:`flope.render.numba_backend`),
``"reference"`` (slow NumPy twin), ``"gsplat"`` (CUDA), ``"auto"`` = gsplat when CUDA and
gsplat import, else numba.
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry.camera import PinholeCamera
from ..scene.gaussians import GaussianCloud
from .prepare import PreparedGaussians, prepare_gaussians
from .types import RenderOutput

__all__ = ["rasterize", "RenderOutput", "prepare_gaussians", "PreparedGaussians", "warmup"]

_BACKENDS = ("auto", "numba", "reference", "gsplat")


def _resolve_degree(prep: PreparedGaussians, sh_degree: int | None) -> int:
    have = prep.sh_degree
    if sh_degree is None:
        return have
    d = int(sh_degree)
    if d < 0 or d > 3:
        raise ValueError(f"sh_degree must be in 0..3 or None, got {sh_degree}")
    return min(d, have)


def rasterize(gaussians: GaussianCloud | PreparedGaussians, camera: PinholeCamera, world_from_camera: np.ndarray,
              *, background_rgb=(0.0, 0.0, 0.0), near: float = 0.01, far: float = 100.0,
              sh_degree: int | None = None, backend: str = "auto", tile_size: int = 16,
              count_alone: bool = False) -> RenderOutput:
    """Render one view of a 3DGS scene.

    ``gaussians``: a :class:`GaussianCloud` (activated on every call) or a
    :class:`PreparedGaussians` from :func:`prepare_gaussians` (activate once per scene).
    ``world_from_camera``: (4, 4) pose, OpenCV camera axes. ``sh_degree``: None = all the
    cloud has (a larger request is clipped to it). Returns a :class:`RenderOutput`
    (rgb, median z-depth, alpha, flower_id, n_blends, timings in seconds per stage).
    ``count_alone``: also fill ``px_count_alone``, each flower's pixel count when its Gaussians
    are rendered alone (the numba backend takes it from the same pass; the others render each
    flower alone).
    """
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"world_from_camera must be a finite (4, 4) matrix, got shape {T.shape}")
    if not (0 < near < far):
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    if tile_size < 1:
        raise ValueError(f"tile_size must be positive, got {tile_size}")
    bg = tuple(float(c) for c in np.asarray(background_rgb, dtype=np.float64).reshape(3))
    t0 = time.perf_counter()
    prep = prepare_gaussians(gaussians)
    t_prep = time.perf_counter() - t0
    deg = _resolve_degree(prep, sh_degree)
    if backend == "auto":
        from .gsplat_backend import gsplat_available
        backend = "gsplat" if gsplat_available() else "numba"
    kw = dict(background_rgb=bg, near=float(near), far=float(far), tile_size=int(tile_size))
    if backend == "numba":
        from .numba_backend import rasterize_numba
        out = rasterize_numba(prep, camera, T, sh_degree=deg, count_alone=count_alone, **kw)
    elif backend == "reference":
        from .reference import rasterize_reference
        out = rasterize_reference(prep, camera, T, sh_degree=deg, **kw)
    else:
        from .gsplat_backend import rasterize_gsplat
        out = rasterize_gsplat(prep, camera, T, sh_degree=deg, **kw)
    if count_alone and out.px_count_alone is None:
        out.px_count_alone = count_alone_by_rendering(prep, camera, T, backend=backend, sh_degree=deg, **kw)
    if not isinstance(gaussians, PreparedGaussians):
        out.timings["prepare"] = t_prep
        out.timings["total"] = out.timings.get("total", 0.0) + t_prep
    return out


def count_alone_by_rendering(prep: PreparedGaussians, camera: PinholeCamera, world_from_camera: np.ndarray,
                             **kw) -> dict[int, int]:
    """``{flower id: pixels of that flower in a render of its Gaussians alone}`` for every flower
    id of ``prep``, one full-frame render per flower (the definition ``count_alone`` computes)."""
    out = {}
    for fid in np.unique(prep.flower_id[prep.flower_id >= 0]).tolist():
        alone = prepare_gaussians(prep.cloud.subset(prep.flower_id == fid))
        n = int((rasterize(alone, camera, world_from_camera, **kw).flower_id == fid).sum())
        if n:
            out[int(fid)] = n
    return out


def warmup() -> None:
    """Compile (or load from numba's on-disk cache) the numba kernels with a tiny render."""
    from ..geometry.rotations import look_at_world_from_camera
    rng = np.random.default_rng(0)
    n = 8
    cloud = GaussianCloud(rng.normal(0, 0.05, (n, 3)), rng.normal(0, 1, (n, 16, 3)), np.zeros(n),
                          np.full((n, 3), -3.0), np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros(n, np.int32))
    cam = PinholeCamera(32, 24, 30.0, 30.0, 15.5, 11.5)
    rasterize(cloud, cam, look_at_world_from_camera([0, -1, 0], [0, 0, 0]), backend="numba")
