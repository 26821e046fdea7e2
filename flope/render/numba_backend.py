"""Fast CPU rasterizer (numba, tile based, parallel over tiles).

Stages (each a separate kernel, gsplat style; see :mod:`flope.render._kernels`):

1. ``project``: per Gaussian, camera transform, near/far cull, EWA 2D covariance (INRIA
   Jacobian clamp, +0.3 px² dilation), conic, SH colour, and the **support ellipse**
   q = dᵀΣ2D⁻¹d <= q_max with q_max = 2 ln(255·opacity): exactly the pixels where
   opacity·exp(-q/2) >= 1/255, i.e. where the Gaussian can pass the alpha threshold. (This is
   gsplat's opacity-aware extent, at most 3.33σ; low-opacity Gaussians get far smaller
   supports than INRIA's 3σ square.)
2. ``sort``: argsort of z (float64, ties broken by index) once for all Gaussians; exact ellipse–tile overlap
   test per candidate tile; a stable counting sort by tile of the depth-ordered stream gives
   depth-sorted per-tile lists without any per-tile sort.
3. ``blend``: the blend-stage fields of every intersection are first copied into tile order
   (one streaming 48-byte record each); then, per tile (parallel, heaviest tiles first, chunk
   size 1), per Gaussian in depth order, per tile row its support ellipse covers: one
   branch-free pass over the row's 16 pixels that LLVM compiles to 8-wide SIMD (float32, a
   polynomial exp, masks instead of branches; tile_size 16 is the fast path, other sizes use a
   generic loop). INRIA termination per pixel; a tile stops as soon as all its pixels have
   terminated.

**Blend** (``n_blends``): one (Gaussian, pixel) pair evaluated in the inner loop whose alpha
is >= 1/255, i.e. a pixel centre inside the Gaussian's support ellipse, in a tile that had not
yet saturated (pixels of that tile that had already terminated still count). Lanes of a row
outside the ellipse are computed by the SIMD pass but are not blends.

The result equals :func:`flope.render.reference.rasterize_reference` up to float32 rounding:
the support test, the row range and the tile test only skip pairs whose alpha is < 1/255.
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry.camera import PinholeCamera
from ..geometry.rotations import invert_rigid
from . import _kernels as K
from .prepare import PreparedGaussians
from .types import EPS_2D, RenderOutput, jacobian_clamp_limits

try:  # numba >= 0.57
    from numba import parallel_chunksize as _chunksize
except ImportError:  # pragma: no cover
    _chunksize = None


def project(prep: PreparedGaussians, camera: PinholeCamera, world_from_camera: np.ndarray, near: float,
            far: float, sh_degree: int, tile_size: int):
    """Stage 1+2 (projection and SH colour). Returns (params (N,16) f32, z (N,) f64,
    rect (N,4) int32 tile ranges, ntiles (N,) int64 exact tile counts; culled Gaussians have
    ntiles = 0)."""
    wfc = np.asarray(world_from_camera, dtype=np.float64)
    cfw = invert_rigid(wfc)
    n = len(prep)
    params = np.empty((n, K.N_PARAMS), np.float32)
    z = np.empty(n, np.float64)
    rect = np.empty((n, 4), np.int32)
    ntiles = np.zeros(n, np.int64)
    if n:
        lims = jacobian_clamp_limits(camera)
        K.project_kernel(prep.means, prep.cov3d, prep.opacity, prep.sh, int(sh_degree),
                         np.ascontiguousarray(cfw[:3, :3]), np.ascontiguousarray(cfw[:3, 3]),
                         np.ascontiguousarray(wfc[:3, 3]), float(camera.fx), float(camera.fy),
                         float(camera.cx), float(camera.cy), int(camera.width), int(camera.height),
                         float(near), float(far), *(float(v) for v in lims), float(EPS_2D),
                         int(tile_size), params, z, rect, ntiles)
    return params, z, rect, ntiles


def sort_into_tiles(params: np.ndarray, z: np.ndarray, rect: np.ndarray, ntiles: np.ndarray,
                    camera: PinholeCamera, tile_size: int):
    """Stage 3: depth order + exact tile intersection + counting sort by tile.
    Returns (tile_start (ntiles+1,) int64, tile_gauss (M,) int32, ntx, nty)."""
    ntx = (camera.width + tile_size - 1) // tile_size
    nty = (camera.height + tile_size - 1) // tile_size
    n_t = ntx * nty
    valid = np.flatnonzero(ntiles > 0).astype(np.int32)
    order = valid[np.argsort(z[valid])]  # x86-simd-sort where available; made stable below
    K.fix_ties_kernel(order, z)
    offsets = np.zeros(ntiles.size + 1, np.int64)
    np.cumsum(ntiles, out=offsets[1:])
    m = int(offsets[-1])
    isect_tile = np.empty(m, np.int32)
    K.fill_tiles_kernel(params, rect, tile_size, ntx, offsets, isect_tile)
    tile_start = np.empty(n_t + 1, np.int64)
    tile_gauss = np.empty(m, np.int32)
    K.bin_kernel(order, offsets, isect_tile, n_t, tile_start, tile_gauss)
    return tile_start, tile_gauss, ntx, nty


def blend(tile_start, tile_gauss, params, fids, camera: PinholeCamera, tile_size: int, ntx: int,
          background_rgb):
    """Stage 4: composite. Returns (rgb, alpha, depth, ids, n_blends)."""
    H, W = camera.height, camera.width
    rgb = np.empty((H, W, 3), np.float32)
    alpha = np.empty((H, W), np.float32)
    depth = np.empty((H, W), np.float32)
    ids = np.empty((H, W), np.int32)
    ntiles = tile_start.size - 1
    work = np.diff(tile_start)
    tile_order = np.argsort(-work, kind="stable").astype(np.int32)  # heaviest first
    tile_blends = np.zeros(ntiles, np.int64)
    packed = np.empty((tile_gauss.size, K.N_PACKED), np.float32)
    K.gather_kernel(params, tile_gauss, packed)
    bg = np.asarray(background_rgb, dtype=np.float32).reshape(3)
    args = (tile_order, tile_start, tile_gauss, packed, params, fids, W, H, tile_size, ntx, bg, rgb, alpha, depth,
            ids, tile_blends)
    if _chunksize is not None:
        with _chunksize(1):
            K.blend_kernel(*args)
    else:  # pragma: no cover
        K.blend_kernel(*args)
    return rgb, alpha, depth, ids, int(tile_blends.sum()), packed


def alone_pixel_counts(tile_start, tile_gauss, packed, fids, camera: PinholeCamera, tile_size: int,
                       ntx: int) -> dict[int, int]:
    """``{flower id: pixel count of that flower rendered alone}`` for every flower with a
    Gaussian in some tile, from the view's own projection and tile lists (no second render):
    per tile, each flower's Gaussians (already depth sorted) are composited on their own."""
    fk = np.flatnonzero(fids[tile_gauss] >= 0)  # tile order, depth order within a tile
    if fk.size == 0:
        return {}
    ffid = fids[tile_gauss[fk]]
    ftile_start = np.searchsorted(fk, tile_start).astype(np.int64)
    work = np.diff(ftile_start)
    ftiles = np.flatnonzero(work).astype(np.int32)
    ftiles = ftiles[np.argsort(-work[ftiles], kind="stable")]  # heaviest first
    counts = np.zeros(fk.size, np.int64)
    args = (ftiles, ftile_start, fk, ffid, packed, camera.width, camera.height, tile_size, ntx, counts)
    if _chunksize is not None:
        with _chunksize(1):
            K.alone_count_kernel(*args)
    else:  # pragma: no cover
        K.alone_count_kernel(*args)
    ids = np.unique(ffid)
    per = np.bincount(np.searchsorted(ids, ffid), weights=counts, minlength=ids.size)
    return {int(f): int(c) for f, c in zip(ids, per) if c}


def rasterize_numba(gaussians: PreparedGaussians, camera: PinholeCamera, world_from_camera: np.ndarray, *,
                    background_rgb=(0.0, 0.0, 0.0), near: float = 0.01, far: float = 100.0,
                    sh_degree: int = 0, tile_size: int = 16, count_alone: bool = False) -> RenderOutput:
    t0 = time.perf_counter()
    params, z, rect, ntiles = project(gaussians, camera, world_from_camera, near, far, sh_degree, tile_size)
    t1 = time.perf_counter()
    tile_start, tile_gauss, ntx, _ = sort_into_tiles(params, z, rect, ntiles, camera, tile_size)
    t2 = time.perf_counter()
    rgb, alpha, depth, ids, nb, packed = blend(tile_start, tile_gauss, params, gaussians.flower_id, camera,
                                               tile_size, ntx, background_rgb)
    t3 = time.perf_counter()
    timings = {"project": t1 - t0, "sort": t2 - t1, "blend": t3 - t2}
    alone = None
    if count_alone:
        alone = alone_pixel_counts(tile_start, tile_gauss, packed, gaussians.flower_id, camera, tile_size, ntx)
        timings["alone"] = time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t0
    return RenderOutput(rgb=rgb, depth=depth, alpha=alpha, flower_id=ids, n_blends=nb, timings=timings,
                        px_count_alone=alone)
