"""numba kernels of the fast CPU rasterizer (see :mod:`flope.render.numba_backend`).

Per-Gaussian record layout in ``params`` (float32, one row per Gaussian, P_* column indices):
mean2d x/y (px), conic A00/A01/A11 (Σ2D⁻¹), opacity, colour r/g/b, q_max (the Mahalanobis²
support radius where opacity·exp(-q/2) = 1/255), y half-extent of the support ellipse (px),
det(conic), camera z.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .sh import SH_C0, SH_C1, SH_C2, SH_C3
from .types import ALPHA_MAX, ALPHA_MIN, T_MIN

P_MX, P_MY, P_A, P_B, P_C, P_O, P_R, P_G, P_BL, P_QMAX, P_EY, P_DET, P_Z = range(13)
N_PARAMS = 16  # padded to 64 bytes per record
N_PACKED = 12  # per-intersection copy of columns 0..P_EY (48 bytes), read by the blend kernel

_C20, _C21, _C22, _C23, _C24 = SH_C2
_C30, _C31, _C32, _C33, _C34, _C35, _C36 = SH_C3
_LN255 = math.log(255.0)


@njit(parallel=True, fastmath=False, cache=True)
def project_kernel(means, cov3d, opacity, sh, degree, R, t, campos, fx, fy, cx, cy, width, height,
                   near, far, lim_xn, lim_xp, lim_yn, lim_yp, eps2d, tile, params, zdepth, rect, ntiles):
    """Stage 1 (+2): project every Gaussian, EWA 2D covariance, conic, SH colour, support,
    tile rectangle, and the exact number of tiles the support meets (``ntiles``, 0 = culled).
    Float64 arithmetic, float32 outputs. ``rect[i] = (tx0, ty0, tx1, ty1)`` inclusive tile
    range; tx1 < tx0 marks a culled Gaussian. ``zdepth`` float64 sort keys (inf if culled)."""
    n = means.shape[0]
    ntx = (width + tile - 1) // tile
    nothing = np.empty(0, np.int32)
    for i in prange(n):
        ntiles[i] = 0
        rect[i, 0] = 0
        rect[i, 1] = 0
        rect[i, 2] = -1
        rect[i, 3] = -1
        zdepth[i] = np.inf
        mxw = np.float64(means[i, 0])
        myw = np.float64(means[i, 1])
        mzw = np.float64(means[i, 2])
        px = R[0, 0] * mxw + R[0, 1] * myw + R[0, 2] * mzw + t[0]
        py = R[1, 0] * mxw + R[1, 1] * myw + R[1, 2] * mzw + t[1]
        pz = R[2, 0] * mxw + R[2, 1] * myw + R[2, 2] * mzw + t[2]
        if not (pz >= near and pz <= far):
            continue
        o = np.float64(opacity[i])
        if not (o > 0.0):
            continue
        qmax = 2.0 * (math.log(o) + _LN255)  # o·exp(-q/2) >= 1/255  <=>  q <= qmax
        if qmax <= 0.0:
            continue
        inv_z = 1.0 / pz
        txz = min(lim_xp, max(-lim_xn, px * inv_z))
        tyz = min(lim_yp, max(-lim_yn, py * inv_z))
        j00 = fx * inv_z
        j02 = -fx * txz * inv_z
        j11 = fy * inv_z
        j12 = -fy * tyz * inv_z
        # T = J R  (2x3)
        t00 = j00 * R[0, 0] + j02 * R[2, 0]
        t01 = j00 * R[0, 1] + j02 * R[2, 1]
        t02 = j00 * R[0, 2] + j02 * R[2, 2]
        t10 = j11 * R[1, 0] + j12 * R[2, 0]
        t11 = j11 * R[1, 1] + j12 * R[2, 1]
        t12 = j11 * R[1, 2] + j12 * R[2, 2]
        sxx = np.float64(cov3d[i, 0])
        sxy = np.float64(cov3d[i, 1])
        sxz = np.float64(cov3d[i, 2])
        syy = np.float64(cov3d[i, 3])
        syz = np.float64(cov3d[i, 4])
        szz = np.float64(cov3d[i, 5])
        # M = T Σ (2x3)
        m00 = t00 * sxx + t01 * sxy + t02 * sxz
        m01 = t00 * sxy + t01 * syy + t02 * syz
        m02 = t00 * sxz + t01 * syz + t02 * szz
        m10 = t10 * sxx + t11 * sxy + t12 * sxz
        m11 = t10 * sxy + t11 * syy + t12 * syz
        m12 = t10 * sxz + t11 * syz + t12 * szz
        c00 = m00 * t00 + m01 * t01 + m02 * t02 + eps2d
        c01 = m00 * t10 + m01 * t11 + m02 * t12
        c11 = m10 * t10 + m11 * t11 + m12 * t12 + eps2d
        det = c00 * c11 - c01 * c01
        if not (det > 0.0):
            continue
        inv_det = 1.0 / det
        ca = c11 * inv_det
        cb = -c01 * inv_det
        cc = c00 * inv_det
        mx = fx * px * inv_z + cx
        my = fy * py * inv_z + cy
        ex = math.sqrt(qmax * c00)  # support-ellipse half extents (px)
        ey = math.sqrt(qmax * c11)
        x0 = math.ceil(mx - ex)
        x1 = math.floor(mx + ex)
        y0 = math.ceil(my - ey)
        y1 = math.floor(my + ey)
        if x1 < 0 or y1 < 0 or x0 > width - 1 or y0 > height - 1 or x1 < x0 or y1 < y0:
            continue
        x0 = max(x0, 0)
        y0 = max(y0, 0)
        x1 = min(x1, width - 1)
        y1 = min(y1, height - 1)
        # colour (SH, INRIA constants), view direction from the camera centre to the mean
        dxw = mxw - campos[0]
        dyw = myw - campos[1]
        dzw = mzw - campos[2]
        nrm = math.sqrt(dxw * dxw + dyw * dyw + dzw * dzw)
        if nrm > 0.0:
            dxw /= nrm
            dyw /= nrm
            dzw /= nrm
        for ch in range(3):
            v = SH_C0 * sh[i, 0, ch]
            if degree > 0:
                v += -SH_C1 * dyw * sh[i, 1, ch] + SH_C1 * dzw * sh[i, 2, ch] - SH_C1 * dxw * sh[i, 3, ch]
                if degree > 1:
                    xx = dxw * dxw
                    yy = dyw * dyw
                    zz = dzw * dzw
                    v += (_C20 * dxw * dyw * sh[i, 4, ch] + _C21 * dyw * dzw * sh[i, 5, ch]
                          + _C22 * (2.0 * zz - xx - yy) * sh[i, 6, ch] + _C23 * dxw * dzw * sh[i, 7, ch]
                          + _C24 * (xx - yy) * sh[i, 8, ch])
                    if degree > 2:
                        v += (_C30 * dyw * (3.0 * xx - yy) * sh[i, 9, ch]
                              + _C31 * dxw * dyw * dzw * sh[i, 10, ch]
                              + _C32 * dyw * (4.0 * zz - xx - yy) * sh[i, 11, ch]
                              + _C33 * dzw * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[i, 12, ch]
                              + _C34 * dxw * (4.0 * zz - xx - yy) * sh[i, 13, ch]
                              + _C35 * dzw * (xx - yy) * sh[i, 14, ch]
                              + _C36 * dxw * (xx - 3.0 * yy) * sh[i, 15, ch])
            params[i, P_R + ch] = max(v + 0.5, 0.0)
        params[i, P_MX] = mx
        params[i, P_MY] = my
        params[i, P_A] = ca
        params[i, P_B] = cb
        params[i, P_C] = cc
        params[i, P_O] = o
        params[i, P_QMAX] = qmax
        params[i, P_EY] = ey
        params[i, P_DET] = ca * cc - cb * cb
        params[i, P_Z] = pz
        zdepth[i] = pz
        rect[i, 0] = x0 // tile
        rect[i, 1] = y0 // tile
        rect[i, 2] = x1 // tile
        rect[i, 3] = y1 // tile
        ntiles[i] = _tile_hits(params, rect, i, tile, ntx, nothing, 0)


@njit(inline="always", fastmath=True)
def _ellipse_hits_box(mx, my, a, b, c, det, qmax, ey, bx0, by0, bx1, by1):
    """Does the support ellipse {d : a dx² + 2b dx dy + c dy² <= qmax} meet the box
    [bx0, bx1] × [by0, by1] (pixel-centre coordinates)? Exact for the continuous band test:
    the ellipse's x-range over the band y ∈ [by0, by1] ∩ support is compared with [bx0, bx1]."""
    ylo = max(by0, my - ey)
    yhi = min(by1, my + ey)
    if ylo > yhi:
        return False
    # leftmost / rightmost points of the ellipse: dy = ±b·ex/c, ex = sqrt(qmax·a⁻¹...) -> sqrt(qmax c / det)
    ex = math.sqrt(qmax * c / det)
    dy_left = b * ex / c
    dy_right = -dy_left
    # min x over the band
    dyl = min(max(dy_left, ylo - my), yhi - my)
    disc = a * qmax - det * dyl * dyl
    xmin = mx + (-b * dyl - math.sqrt(max(disc, 0.0))) / a
    dyr = min(max(dy_right, ylo - my), yhi - my)
    disc = a * qmax - det * dyr * dyr
    xmax = mx + (-b * dyr + math.sqrt(max(disc, 0.0))) / a
    return xmax >= bx0 and xmin <= bx1


@njit(inline="always", fastmath=True)
def _tile_hits(params, rect, g, tile, ntx, out, k0):
    """Exact list of the tiles in ``rect[g]`` that Gaussian ``g``'s support ellipse meets.
    Writes tile ids to ``out[k0:]`` when ``out`` is non-empty; returns how many."""
    pad = np.float32(1e-3)
    write = out.size > 0
    tx0 = rect[g, 0]
    ty0 = rect[g, 1]
    tx1 = rect[g, 2]
    ty1 = rect[g, 3]
    if tx1 < tx0:
        return 0
    k = k0
    if ty0 == ty1 or tx0 == tx1:
        # one row or column of tiles: the (connected) ellipse spans its tight bbox, so it
        # meets every tile of it
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                if write:
                    out[k] = ty * ntx + tx
                k += 1
        return k - k0
    mx = params[g, P_MX]
    my = params[g, P_MY]
    a = params[g, P_A]
    b = params[g, P_B]
    c = params[g, P_C]
    det = params[g, P_DET]
    qmax = params[g, P_QMAX] * np.float32(1.0001)
    ey = params[g, P_EY] * np.float32(1.0001)
    for ty in range(ty0, ty1 + 1):
        for tx in range(tx0, tx1 + 1):
            if _ellipse_hits_box(mx, my, a, b, c, det, qmax, ey, tx * tile - pad, ty * tile - pad,
                                 tx * tile + tile - 1 + pad, ty * tile + tile - 1 + pad):
                if write:
                    out[k] = ty * ntx + tx
                k += 1
    return k - k0


@njit(parallel=True, fastmath=True, cache=True)
def fill_tiles_kernel(params, rect, tile, ntx, offsets, isect_tile):
    """Stage 3b: tile ids of every (Gaussian, tile) intersection, ``offsets`` by Gaussian."""
    for g in prange(rect.shape[0]):
        _tile_hits(params, rect, g, tile, ntx, isect_tile, offsets[g])


@njit(cache=True)
def fix_ties_kernel(order, z):
    """Make an (unstable) argsort of ``z`` stable: sort each run of equal keys by index."""
    n = order.size
    i = 0
    while i < n:
        j = i + 1
        while j < n and z[order[j]] == z[order[i]]:
            j += 1
        if j - i > 1:
            order[i:j] = np.sort(order[i:j])
        i = j


@njit(cache=True)
def bin_kernel(order, offsets, isect_tile, ntiles, tile_start, tile_gauss):
    """Stage 3c: counting sort of the intersections by tile, visiting Gaussians in depth order
    (``order``), so each tile's list comes out depth sorted (no per-tile sort needed).
    ``offsets[g]:offsets[g+1]`` index Gaussian g's tiles in ``isect_tile``."""
    tile_start[:] = 0
    m = isect_tile.size
    for k in range(m):
        tile_start[isect_tile[k] + 1] += 1
    for t in range(ntiles):
        tile_start[t + 1] += tile_start[t]
    cursor = tile_start[:-1].copy()
    for j in range(order.size):
        g = order[j]
        for k in range(offsets[g], offsets[g + 1]):
            t = isect_tile[k]
            tile_gauss[cursor[t]] = g
            cursor[t] += 1


@njit(parallel=True, cache=True)
def gather_kernel(params, tile_gauss, packed):
    """Stage 3d: copy the blend-stage columns of every intersection's Gaussian into tile order,
    so that the blend kernel streams through memory instead of gathering random 64-byte rows."""
    for k in prange(tile_gauss.size):
        g = tile_gauss[k]
        for f in range(P_EY + 1):
            packed[k, f] = params[g, f]


@njit(fastmath=True)
def _exp_neg(x):
    """exp(x) for x in [-8, 0] in float32 without a libm call (vectorisable):
    (Taylor-6 of exp(x/16))^16; relative error < 3e-6 on [-6, 0], < 3e-5 on [-8, 0].
    Garbage outside that range: callers clamp."""
    y = x * np.float32(0.0625)
    p = np.float32(1.0) + y * (np.float32(1.0) + y * (np.float32(0.5) + y * (
        np.float32(1.0 / 6.0) + y * (np.float32(1.0 / 24.0) + y * (np.float32(1.0 / 120.0)
                                                                  + y * np.float32(1.0 / 720.0))))))
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return p


@njit(parallel=True, fastmath=True, cache=True)
def blend_kernel(tile_order, tile_start, tile_gauss, packed, params, fids, width, height, tile, ntx, bg,
                 out_rgb, out_alpha, out_depth, out_id, tile_blends):
    """Stage 4: front-to-back compositing, parallel over tiles (``tile_order``: heaviest first).

    For each Gaussian of a tile (depth order), only the tile rows that its support ellipse
    covers are visited; each row is one branch-free pass over the tile's ``tile`` lanes that
    LLVM compiles to 8-wide SIMD (a polynomial exp, selects instead of branches). Lanes
    outside the ellipse get alpha < 1/255 and are masked by the threshold test itself.

    A *blend* is one (Gaussian, pixel) pair with alpha >= 1/255 evaluated here (a pixel inside
    the Gaussian's support ellipse, in a tile that had not saturated; pixels of the tile that
    already terminated still count). Counted per lane, summed per tile (``tile_blends``).

    Pixel state: T < 0 marks a terminated pixel (|T| is its final transmittance); MED holds
    the intersection index k (tile_gauss[k] = Gaussian) at which 1 - T first reached 0.5. A tile stops as soon as all its
    pixels have terminated."""
    amin = np.float32(ALPHA_MIN)
    amax = np.float32(ALPHA_MAX)
    tmin = np.float32(T_MIN)
    half = np.float32(0.5)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    two = np.float32(2.0)
    lo_exp = np.float32(-8.0)  # exp(-8) < 1/255; _exp_neg is accurate above it
    pad = np.float32(1.0001)
    lanes = np.arange(tile).astype(np.float32)
    for it in prange(tile_order.size):
        t = tile_order[it]
        ty = t // ntx
        tx = t - ty * ntx
        x0 = tx * tile
        y0 = ty * tile
        nrows = min(tile, height - y0)
        ncols = min(tile, width - x0)
        ylast = y0 + nrows - 1
        x0f = np.float32(x0)
        T = np.ones((tile, tile), np.float32)
        Cr = np.zeros((tile, tile), np.float32)
        Cg = np.zeros((tile, tile), np.float32)
        Cb = np.zeros((tile, tile), np.float32)
        MED = np.full((tile, tile), -1, np.int64)  # intersection index of the median Gaussian
        NDL = np.zeros(tile, np.float32)  # per lane: pixels terminated
        NBL = np.zeros(tile, np.float32)  # per lane: blends
        nvalid = np.float32(nrows * ncols)
        for k in range(tile_start[t], tile_start[t + 1]):
            mx = packed[k, P_MX]
            my = packed[k, P_MY]
            a = packed[k, P_A]
            b = packed[k, P_B]
            c = packed[k, P_C]
            o = packed[k, P_O]
            cr = packed[k, P_R]
            cg = packed[k, P_G]
            cbl = packed[k, P_BL]
            ey = packed[k, P_EY] * pad
            dx0 = x0f - mx
            r0 = max(y0, np.int64(math.ceil(my - ey)))
            r1 = min(ylast, np.int64(math.floor(my + ey)))
            for py in range(r0, r1 + 1):
                dy = np.float32(py) - my
                b2dy = two * b * dy
                cdy2 = c * dy * dy
                r = py - y0
                if tile == 16:  # constant trip count: LLVM vectorises it (2 x 8 lanes)
                    for lane in range(16):
                        dx = dx0 + lanes[lane]
                        q = (a * dx + b2dy) * dx + cdy2
                        al = min(amax, o * _exp_neg(max(-half * q, lo_exp)))
                        Ti = T[r, lane]
                        tT = Ti * (one - al)
                        ok = al >= amin
                        NBL[lane] += np.float32(ok)
                        contrib = ok & (tT >= tmin)
                        w = al * Ti if contrib else zero
                        Cr[r, lane] += w * cr
                        Cg[r, lane] += w * cg
                        Cb[r, lane] += w * cbl
                        med = contrib & (Ti > half) & (tT <= half)
                        MED[r, lane] = k if med else MED[r, lane]
                        newdone = ok & (contrib ^ True) & (Ti > zero)
                        NDL[lane] += np.float32(newdone)
                        T[r, lane] = tT if contrib else (-Ti if newdone else Ti)
                else:  # generic tile width (slower: runtime trip count)
                    for lane in range(tile):
                        dx = dx0 + lanes[lane]
                        q = (a * dx + b2dy) * dx + cdy2
                        al = min(amax, o * _exp_neg(max(-half * q, lo_exp)))
                        Ti = T[r, lane]
                        tT = Ti * (one - al)
                        ok = al >= amin
                        NBL[lane] += np.float32(ok)
                        contrib = ok & (tT >= tmin)
                        w = al * Ti if contrib else zero
                        Cr[r, lane] += w * cr
                        Cg[r, lane] += w * cg
                        Cb[r, lane] += w * cbl
                        med = contrib & (Ti > half) & (tT <= half)
                        MED[r, lane] = k if med else MED[r, lane]
                        newdone = ok & (contrib ^ True) & (Ti > zero)
                        NDL[lane] += np.float32(newdone)
                        T[r, lane] = tT if contrib else (-Ti if newdone else Ti)
            ndone = zero
            for lane in range(ncols):  # lanes >= ncols lie outside the image: ignored
                ndone += NDL[lane]
            if ndone >= nvalid:
                break
        nb = 0
        for lane in range(ncols):
            nb += np.int64(NBL[lane])
        tile_blends[t] = nb
        for r in range(nrows):
            for cc in range(ncols):
                Ti = abs(T[r, cc])
                out_rgb[y0 + r, x0 + cc, 0] = min(one, max(zero, Cr[r, cc] + Ti * bg[0]))
                out_rgb[y0 + r, x0 + cc, 1] = min(one, max(zero, Cg[r, cc] + Ti * bg[1]))
                out_rgb[y0 + r, x0 + cc, 2] = min(one, max(zero, Cb[r, cc] + Ti * bg[2]))
                out_alpha[y0 + r, x0 + cc] = one - Ti
                km = MED[r, cc]
                gm = tile_gauss[km] if km >= 0 else 0
                out_depth[y0 + r, x0 + cc] = params[gm, P_Z] if km >= 0 else zero
                out_id[y0 + r, x0 + cc] = fids[gm] if km >= 0 else -1


@njit(parallel=True, fastmath=True, cache=True)
def alone_count_kernel(ftiles, ftile_start, fk, ffid, packed, width, height, tile, ntx, counts):
    """``fk``: the flower intersections of every tile in the tile's depth order (indices into
    ``packed``), ``ffid`` their flower ids, ``ftile_start`` per-tile offsets into both.
    Per tile of ``ftiles`` and per flower with Gaussians in it: the number of the tile's
    pixels whose median Gaussian is that flower's when the flower's Gaussians are rendered
    ALONE (nothing else in the scene), i.e. where its own accumulated opacity first reaches
    0.5 -- exactly the pixels of that flower in ``blend_kernel``'s id map of a render of the
    flower alone (same support, alpha, threshold and termination arithmetic).
    ``counts[j]`` gets the count at the first flower intersection j of each (tile, flower)
    group, 0 at the others; summing ``counts`` by ``ffid`` gives each flower's pixel count."""
    amin = np.float32(ALPHA_MIN)
    amax = np.float32(ALPHA_MAX)
    tmin = np.float32(T_MIN)
    half = np.float32(0.5)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    two = np.float32(2.0)
    lo_exp = np.float32(-8.0)
    pad = np.float32(1.0001)
    lanes = np.arange(tile).astype(np.float32)
    for it in prange(ftiles.size):
        t = ftiles[it]
        ty = t // ntx
        tx = t - ty * ntx
        x0 = tx * tile
        y0 = ty * tile
        nrows = min(tile, height - y0)
        ncols = min(tile, width - x0)
        ylast = y0 + nrows - 1
        x0f = np.float32(x0)
        s = ftile_start[t]
        e = ftile_start[t + 1]
        handled = np.zeros(e - s, np.bool_)
        T = np.empty((tile, tile), np.float32)
        MED = np.empty((tile, tile), np.bool_)
        NDL = np.empty(tile, np.float32)  # per lane: pixels terminated
        nvalid = np.float32(nrows * ncols)
        for j0 in range(s, e):
            counts[j0] = 0
            if handled[j0 - s]:
                continue
            f = ffid[j0]
            T[:, :] = one
            MED[:, :] = False
            NDL[:] = zero
            saturated = False
            for j in range(j0, e):
                if ffid[j] != f:
                    continue
                handled[j - s] = True
                if saturated:  # every pixel of the tile terminated: the rest change nothing
                    continue
                k = fk[j]
                mx = packed[k, P_MX]
                my = packed[k, P_MY]
                a = packed[k, P_A]
                b = packed[k, P_B]
                c = packed[k, P_C]
                o = packed[k, P_O]
                ey = packed[k, P_EY] * pad
                dx0 = x0f - mx
                r0 = max(y0, np.int64(math.ceil(my - ey)))
                r1 = min(ylast, np.int64(math.floor(my + ey)))
                for py in range(r0, r1 + 1):
                    dy = np.float32(py) - my
                    b2dy = two * b * dy
                    cdy2 = c * dy * dy
                    r = py - y0
                    if tile == 16:
                        for lane in range(16):
                            dx = dx0 + lanes[lane]
                            q = (a * dx + b2dy) * dx + cdy2
                            al = min(amax, o * _exp_neg(max(-half * q, lo_exp)))
                            Ti = T[r, lane]
                            tT = Ti * (one - al)
                            ok = al >= amin
                            contrib = ok & (tT >= tmin)
                            med = contrib & (Ti > half) & (tT <= half)
                            MED[r, lane] = True if med else MED[r, lane]
                            newdone = ok & (contrib ^ True) & (Ti > zero)
                            NDL[lane] += np.float32(newdone)
                            T[r, lane] = tT if contrib else (-Ti if newdone else Ti)
                    else:
                        for lane in range(tile):
                            dx = dx0 + lanes[lane]
                            q = (a * dx + b2dy) * dx + cdy2
                            al = min(amax, o * _exp_neg(max(-half * q, lo_exp)))
                            Ti = T[r, lane]
                            tT = Ti * (one - al)
                            ok = al >= amin
                            contrib = ok & (tT >= tmin)
                            med = contrib & (Ti > half) & (tT <= half)
                            MED[r, lane] = True if med else MED[r, lane]
                            newdone = ok & (contrib ^ True) & (Ti > zero)
                            NDL[lane] += np.float32(newdone)
                            T[r, lane] = tT if contrib else (-Ti if newdone else Ti)
                ndone = zero
                for lane in range(ncols):  # lanes >= ncols lie outside the image
                    ndone += NDL[lane]
                if ndone >= nvalid:
                    saturated = True
            n = 0
            for r in range(nrows):
                for cc in range(ncols):
                    if MED[r, cc]:
                        n += 1
            counts[j0] = n
