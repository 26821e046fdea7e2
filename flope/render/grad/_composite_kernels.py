"""numba kernels of the differentiable compositor (see :mod:`flope.render.grad.composite`).

All arithmetic is float64. Per Gaussian ``g`` (rows of the input arrays): ``mean2d[g]`` (px),
``conic[g] = (a, b, c)`` with q = a dx² + 2 b dx dy + c dy², ``opac[g]``, ``feat[g]`` (F
channels blended with the weights T·alpha), ``qmax[g]`` (support: q <= qmax where
opacity·exp(-q/2) >= 1/255) and ``ey[g]`` (y half extent of that support, px).

Both passes visit, per tile, the Gaussians of the tile's depth-sorted list and, per Gaussian,
only the pixels of its support ellipse's rows and column spans (plus one pixel of margin); the
alpha threshold test itself decides which pixels blend, so the spans only skip pixels that
could not pass it. The backward pass repeats the forward pass's exact alpha arithmetic, so
both agree on which (Gaussian, pixel) pairs were blended.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .._kernels import _tile_hits
from ..types import ALPHA_MAX, ALPHA_MIN, T_MIN


@njit(inline="always")
def _row_span(mx, my, a, b, c, qmax, py, x0, xlast):
    """Pixel columns [c0, c1] of row ``py`` inside the support ellipse (one pixel margin);
    c1 < c0 when the row misses it."""
    dy = py - my
    disc = b * b * dy * dy - a * (c * dy * dy - qmax)
    if disc < 0.0:
        return 1, 0
    xc = mx - b * dy / a
    hw = math.sqrt(disc) / a
    c0 = max(x0, np.int64(math.ceil(xc - hw)) - 1)
    c1 = min(xlast, np.int64(math.floor(xc + hw)) + 1)
    return c0, c1


@njit(parallel=True, cache=True)
def forward_kernel(tile_start, tile_gauss, mean2d, conic, opac, feat, qmax, ey, width, height, tile, ntx,
                   out_feat, out_T, out_last):
    """Front-to-back compositing per tile (parallel over tiles).

    ``out_feat`` (H, W, F) = Σ T·alpha·feat (background not added), ``out_T`` (H, W) final
    transmittance, ``out_last`` (H, W) int64: index into ``tile_gauss`` of the last blended
    Gaussian (-1 if none). A pixel stops at the first Gaussian that would push T below T_MIN
    (that Gaussian is not blended)."""
    F = feat.shape[1]
    n_t = tile_start.size - 1
    for t in prange(n_t):
        ty = t // ntx
        tx = t - ty * ntx
        x0 = tx * tile
        y0 = ty * tile
        nrows = min(tile, height - y0)
        ncols = min(tile, width - x0)
        ylast = y0 + nrows - 1
        xlast = x0 + ncols - 1
        T = np.ones((nrows, ncols))
        acc = np.zeros((nrows, ncols, F))
        last = np.full((nrows, ncols), -1, np.int64)
        done = np.zeros((nrows, ncols), np.bool_)
        ndone = 0
        nvalid = nrows * ncols
        for k in range(tile_start[t], tile_start[t + 1]):
            g = tile_gauss[k]
            mx = mean2d[g, 0]
            my = mean2d[g, 1]
            a = conic[g, 0]
            b = conic[g, 1]
            c = conic[g, 2]
            o = opac[g]
            qm = qmax[g] * 1.0001
            eyg = ey[g] * 1.0001
            r0 = max(y0, np.int64(math.ceil(my - eyg)) - 1)
            r1 = min(ylast, np.int64(math.floor(my + eyg)) + 1)
            for py in range(r0, r1 + 1):
                c0, c1 = _row_span(mx, my, a, b, c, qm, py, x0, xlast)
                dy = py - my
                r = py - y0
                for px in range(c0, c1 + 1):
                    cc = px - x0
                    if done[r, cc]:
                        continue
                    dx = px - mx
                    q = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy
                    al = min(ALPHA_MAX, o * math.exp(-0.5 * q))
                    if al < ALPHA_MIN:
                        continue
                    Ti = T[r, cc]
                    tT = Ti * (1.0 - al)
                    if tT < T_MIN:
                        done[r, cc] = True
                        ndone += 1
                        continue
                    w = al * Ti
                    for f in range(F):
                        acc[r, cc, f] += w * feat[g, f]
                    T[r, cc] = tT
                    last[r, cc] = k
            if ndone >= nvalid:
                break
        for r in range(nrows):
            for cc in range(ncols):
                out_T[y0 + r, x0 + cc] = T[r, cc]
                out_last[y0 + r, x0 + cc] = last[r, cc]
                for f in range(F):
                    out_feat[y0 + r, x0 + cc, f] = acc[r, cc, f]


@njit(parallel=True, cache=True)
def backward_kernel(tile_start, tile_gauss, mean2d, conic, opac, feat, qmax, ey, width, height, tile, ntx,
                    bg, out_T, out_last, grad_out, g_mean, g_conic, g_opac, g_feat):
    """Back-to-front gradient pass (INRIA / gsplat): per pixel, from its final transmittance and
    its last blended Gaussian back to the first, T is recovered as T / (1 - alpha) and the
    colour behind each Gaussian (background included, ``bg`` (F,)) is accumulated.

    The output is ``out = Σ T·alpha·feat + T_final·bg``; ``grad_out`` (H, W, F) is dL/dout.
    Gradients are written per intersection (rows of ``g_*`` indexed like ``tile_gauss``), so
    tiles never write the same row; :func:`reduce_kernel` sums them per Gaussian."""
    F = feat.shape[1]
    n_t = tile_start.size - 1
    for t in prange(n_t):
        ty = t // ntx
        tx = t - ty * ntx
        x0 = tx * tile
        y0 = ty * tile
        nrows = min(tile, height - y0)
        ncols = min(tile, width - x0)
        ylast = y0 + nrows - 1
        xlast = x0 + ncols - 1
        T = np.empty((nrows, ncols))
        accum = np.empty((nrows, ncols, F))
        last = np.empty((nrows, ncols), np.int64)
        kmax = -1
        for r in range(nrows):
            for cc in range(ncols):
                T[r, cc] = out_T[y0 + r, x0 + cc]
                last[r, cc] = out_last[y0 + r, x0 + cc]
                kmax = max(kmax, last[r, cc])
                for f in range(F):
                    accum[r, cc, f] = bg[f]
        for k in range(kmax, tile_start[t] - 1, -1):
            g = tile_gauss[k]
            mx = mean2d[g, 0]
            my = mean2d[g, 1]
            a = conic[g, 0]
            b = conic[g, 1]
            c = conic[g, 2]
            o = opac[g]
            qm = qmax[g] * 1.0001
            eyg = ey[g] * 1.0001
            r0 = max(y0, np.int64(math.ceil(my - eyg)) - 1)
            r1 = min(ylast, np.int64(math.floor(my + eyg)) + 1)
            gmx = 0.0
            gmy = 0.0
            ga = 0.0
            gb = 0.0
            gc = 0.0
            go = 0.0
            for py in range(r0, r1 + 1):
                c0, c1 = _row_span(mx, my, a, b, c, qm, py, x0, xlast)
                dy = py - my
                r = py - y0
                for px in range(c0, c1 + 1):
                    cc = px - x0
                    if k > last[r, cc]:
                        continue
                    dx = px - mx
                    q = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy
                    G = math.exp(-0.5 * q)
                    raw = o * G
                    al = min(ALPHA_MAX, raw)
                    if al < ALPHA_MIN:
                        continue
                    Ti = T[r, cc] / (1.0 - al)  # transmittance in front of this Gaussian
                    T[r, cc] = Ti
                    w = al * Ti
                    dal = 0.0
                    for f in range(F):
                        gof = grad_out[y0 + r, x0 + cc, f]
                        g_feat[k, f] += w * gof
                        dal += (feat[g, f] - accum[r, cc, f]) * gof
                        accum[r, cc, f] = al * feat[g, f] + (1.0 - al) * accum[r, cc, f]
                    dal *= Ti
                    if raw < ALPHA_MAX:  # clamped alpha has no gradient
                        go += G * dal
                        dq = -0.5 * raw * dal
                        gmx -= dq * (2.0 * a * dx + 2.0 * b * dy)
                        gmy -= dq * (2.0 * b * dx + 2.0 * c * dy)
                        ga += dq * dx * dx
                        gb += dq * 2.0 * dx * dy
                        gc += dq * dy * dy
            g_mean[k, 0] = gmx
            g_mean[k, 1] = gmy
            g_conic[k, 0] = ga
            g_conic[k, 1] = gb
            g_conic[k, 2] = gc
            g_opac[k] = go


@njit(cache=True)
def reduce_kernel(tile_gauss, g_mean, g_conic, g_opac, g_feat, o_mean, o_conic, o_opac, o_feat, o_mean_abs):
    """Sum per-intersection gradients into per-Gaussian ones (serial, deterministic).
    ``o_mean_abs`` gets Σ over tiles of |dL/dmean2d| per component (gsplat's absgrad)."""
    F = g_feat.shape[1]
    for k in range(tile_gauss.size):
        g = tile_gauss[k]
        o_mean[g, 0] += g_mean[k, 0]
        o_mean[g, 1] += g_mean[k, 1]
        o_mean_abs[g, 0] += abs(g_mean[k, 0])
        o_mean_abs[g, 1] += abs(g_mean[k, 1])
        o_conic[g, 0] += g_conic[k, 0]
        o_conic[g, 1] += g_conic[k, 1]
        o_conic[g, 2] += g_conic[k, 2]
        o_opac[g] += g_opac[k]
        for f in range(F):
            o_feat[g, f] += g_feat[k, f]


@njit(parallel=True, cache=True)
def count_tiles_kernel(params, rect, tile, ntx, ntiles):
    """Exact number of tiles each Gaussian's support ellipse meets (flope.render's test)."""
    nothing = np.empty(0, np.int32)
    for g in prange(rect.shape[0]):
        ntiles[g] = _tile_hits(params, rect, g, tile, ntx, nothing, 0)
