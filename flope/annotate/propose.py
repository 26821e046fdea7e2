"""Flower proposals and petal-normal snapping, from the Gaussians' colours and positions only.

Nothing here reads ``flower_id`` or any annotation: the proposer must work on a plant whose
``flowers.json`` it has never seen (the held-out test of ``benchmarks/bench_annotate.py``).

Method (world metres, conventions of docs/conventions.md):

1. Colour classes from the degree-0 colour (lighting is baked into real captures, so
   shaded petals are grey, not white): *petal* = unsaturated ((max−min)/max ≤ 0.2) and not
   dark (max ≥ 0.25); *centre* = yellowish (blue well below red and green, red/green in
   0.7–1.35: pistil, anthers; excludes leaves, soil and terracotta). Faint (opacity < 0.2)
   and huge (σ > 3 cm) Gaussians, the floaters of a real capture, are ignored. An optional
   axis-aligned ``roi`` (e.g. the scene's ``plant_bounds``) crops the greenhouse away.
2. Petal Gaussians are grouped by single-linkage clustering (cKDTree pairs within ``eps``,
   connected components; ``eps`` = 1.2 × the median distance to the 8th neighbour). A group
   too big for one flower is split among the yellowish blobs inside it (touching flowers).
3. Each group must look like an open flower: planar (plane-fit eigenvalue ratio λ₃/λ₂ ≤
   ``max_thickness``), roundish (λ₂/λ₁ ≥ ``min_roundness``), radius 4–40 mm. Buds (ovoid),
   labels and stakes (long) are dropped.
4. Facing = normal of a robust, opacity-weighted plane fit (PCA smallest eigenvector). Its
   sign is voted by three cues, each a height along the normal in metres: the centre dome
   rises above the inner petals; the petals cup toward the facing (rim higher than base);
   the sepals and stalk (other Gaussians near the axis) lie behind. Without any cue: away
   from the plant's vertical axis and up.
5. Centre = on the axis, at the top of the yellowish dome (95th percentile of its heights),
   else the petal centroid. Radius = 99th percentile of the petals' distance from the axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..geometry.rotations import frame_from_z
from ..scene import GaussianCloud

MIN_OPACITY = 0.2
MAX_SIGMA_M = 0.03


@dataclass
class ColourClasses:
    petal: np.ndarray   # bool (N,)
    centre: np.ndarray  # bool (N,)
    weight: np.ndarray  # float (N,) activated opacity
    valid: np.ndarray   # bool (N,) opaque enough, not a huge floater (and inside the roi)


def colour_classes(g: GaussianCloud, min_opacity: float = MIN_OPACITY, roi=None) -> ColourClasses:
    """Petal (white-ish, shading allowed) and centre (yellowish) masks from the DC colour."""
    rgb = g.rgb_dc.astype(np.float64)
    op = g.opacities.astype(np.float64)
    ok = (op >= min_opacity) & (g.scales.max(axis=1) <= MAX_SIGMA_M)
    if roi is not None:
        lo, hi = np.asarray(roi[0], np.float64), np.asarray(roi[1], np.float64)
        ok &= np.all((g.means >= lo) & (g.means <= hi), axis=1)
    mx = rgb.max(axis=1)
    mn = rgb.min(axis=1)
    sat = (mx - mn) / np.maximum(mx, 1e-6)
    petal = ok & (sat <= 0.2) & (mx >= 0.25)
    r, gg, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    rg = r / np.maximum(gg, 1e-6)
    centre = ok & ~petal & (mx >= 0.2) & (b <= 0.75 * np.minimum(r, gg)) & (rg >= 0.7) & (rg <= 1.35)
    return ColourClasses(petal, centre, op, ok)


def _components(points: np.ndarray, eps: float) -> tuple[int, np.ndarray]:
    n = len(points)
    if n == 0:
        return 0, np.zeros(0, np.int64)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    adj = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(adj, directed=False)


def _groups(labels: np.ndarray) -> list[np.ndarray]:
    """Indices of each label's members (one sort, not one scan per label)."""
    if len(labels) == 0:
        return []
    order = np.argsort(labels, kind="stable")
    cuts = np.flatnonzero(np.diff(labels[order])) + 1
    return np.split(order, cuts)


def _spacing(points: np.ndarray, k: int = 8) -> float:
    """Linkage scale of a point set: the median distance to the ``k``-th nearest neighbour
    (metres; subsampled for big sets and corrected for the subsampling)."""
    n = len(points)
    if n < k + 1:
        return 0.002
    sub, f = points, 1.0
    if n > 20000:
        sub = points[np.random.default_rng(0).choice(n, 20000, False)]
        f = (20000 / n) ** 0.5  # 2-D surfaces: spacing scales with density^-1/2
    d, _ = cKDTree(sub).query(sub, k=k + 1)
    return float(np.median(d[:, k])) * f


def fit_plane(points: np.ndarray, weights: np.ndarray | None = None, iters: int = 2
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust weighted PCA plane: (centroid, unit normal, rms residual). Points further
    than 2.5× the median residual (and at least 1 mm) are dropped between iterations."""
    c, n, res, _ = _fit_plane_ev(points, weights, iters)
    return c, n, res


def _fit_plane_ev(points, weights=None, iters: int = 2):
    p = np.asarray(points, np.float64)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, np.float64)
    keep = np.ones(len(p), bool)
    c, nrm, res, evals = p.mean(axis=0), np.array([0.0, 0.0, 1.0]), 0.0, np.ones(3)
    for it in range(iters + 1):
        ww = w[keep]
        c = (p[keep] * ww[:, None]).sum(0) / ww.sum()
        d = p[keep] - c
        cov = (d * ww[:, None]).T @ d / ww.sum()
        evals, evecs = np.linalg.eigh(cov)
        nrm = evecs[:, 0]
        dist = np.abs((p - c) @ nrm)
        res = float(np.sqrt(np.average(dist[keep] ** 2, weights=ww)))
        if it < iters:
            thr = max(2.5 * np.median(dist[keep]), 0.001)
            new_keep = dist <= thr
            if new_keep.sum() < 6:
                break
            keep = new_keep
    return c, nrm / np.linalg.norm(nrm), res, np.maximum(evals, 0.0)


@dataclass
class Proposal:
    """A proposed flower (all world metres)."""

    position: np.ndarray
    facing: np.ndarray
    radius: float
    score: float
    n_petal: int
    n_centre: int
    sign_from: str = "cues"  # "cues" (dome/cup/back votes) | "hint" | "axis" (away from the plant axis)
    extra: dict = field(default_factory=dict)

    @property
    def R_world_flower(self) -> np.ndarray:
        return frame_from_z(self.facing)


def _plant_axis_xy(g: GaussianCloud, valid: np.ndarray | None = None) -> np.ndarray:
    m = g.means if valid is None or not valid.any() else g.means[valid]
    return np.median(m[:, :2].astype(np.float64), axis=0)


def _sign_votes(nrm, axis_pt, petal_pts, centre_pts, back_pts) -> tuple[float, dict]:
    """Signed evidence (metres along ``nrm``) that the flower faces +nrm."""
    votes = {}
    d = petal_pts - axis_pt
    h = d @ nrm
    rho = np.linalg.norm(d - np.outer(h, nrm), axis=1)
    if len(petal_pts) >= 10 and rho.max() > 0:
        inner = rho <= np.percentile(rho, 33)
        outer = rho >= np.percentile(rho, 67)
        votes["cup"] = float(np.median(h[outer]) - np.median(h[inner]))
        if centre_pts is not None and len(centre_pts) >= 3:
            votes["dome"] = float(np.median((centre_pts - axis_pt) @ nrm) - np.median(h[inner]))
    if back_pts is not None and len(back_pts) >= 5:
        votes["back"] = -float(np.median((back_pts - axis_pt) @ nrm))
    return float(sum(votes.values())), votes


def fit_flower(petal_pts, petal_w, centre_pts, back_pts, axis_xy, hint=None, core_pts=None):
    """Fit one flower to its petal Gaussians (+ its yellowish centre blob, the other
    Gaussians around it for the sepal cue, and ``core_pts``: Gaussians of any colour near its
    middle, whose top along the axis is the centre). Returns (position, facing, radius, info)."""
    c, nrm, res, ev = _fit_plane_ev(petal_pts, petal_w)
    if centre_pts is not None and len(centre_pts) >= 3:
        cc = np.median(centre_pts, axis=0)
        # the centre blob must sit inside the petal disc, not on a neighbouring stem
        d = cc - c
        if np.linalg.norm(d - (d @ nrm) * nrm) > 0.5 * np.percentile(np.linalg.norm(petal_pts - c, axis=1), 90):
            centre_pts = None
    axis_pt = c  # a point on the flower's axis, in the petal plane
    if centre_pts is not None:
        d = np.median(centre_pts, axis=0) - c
        axis_pt = c + d - (d @ nrm) * nrm
    total, votes = _sign_votes(nrm, axis_pt, petal_pts, centre_pts, back_pts)
    how = "cues"
    if abs(total) < 2e-4:
        if hint is not None:
            total, how = float(nrm @ hint), "hint"
        else:
            out = np.array([c[0] - axis_xy[0], c[1] - axis_xy[1], 0.0])
            nn = np.linalg.norm(out)
            out = out / nn if nn > 1e-6 else out
            total, how = float(nrm @ (out + np.array([0.0, 0.0, 0.5]))), "axis"
    if total < 0:
        nrm = -nrm
    pos = axis_pt.copy()
    r_est = float(np.percentile(np.linalg.norm(petal_pts - axis_pt, axis=1), 95))
    core = centre_pts
    if core_pts is not None and len(core_pts):
        # whatever sits on the axis (dome, stigmas, anthers; any colour) within 0.25 r of it
        d = core_pts - axis_pt
        h = d @ nrm
        rho = np.linalg.norm(d - np.outer(h, nrm), axis=1)
        sel = (rho <= 0.25 * r_est) & (np.abs(h) <= 0.5 * r_est)
        if sel.sum() >= 5:
            core = core_pts[sel]
    if core is not None and len(core) >= 3:
        pos = axis_pt + nrm * float(np.percentile((core - axis_pt) @ nrm, 95))
    d = petal_pts - pos
    rho = np.linalg.norm(d - np.outer(d @ nrm, nrm), axis=1)
    radius = float(np.percentile(rho, 99)) if len(rho) else 0.015  # centre to petal tip
    info = {"plane_rms": res, "thickness": float(ev[0] / max(ev[1], 1e-12)),
            "roundness": float(ev[1] / max(ev[2], 1e-12)), "votes": votes, "sign_from": how}
    return pos, nrm, radius, info


def propose_flowers(g: GaussianCloud, roi=None, r_min: float = 0.004, r_max: float = 0.04, min_petals: int = 20,
                    max_thickness: float = 0.12, min_roundness: float = 0.15, eps: float | None = None,
                    merge_dist: float = 0.006) -> list[Proposal]:
    """Propose flowers (see the module docstring), best first. ``roi`` = (lo, hi) corners of
    an axis-aligned box in world metres, or None for the whole cloud. Reads only means,
    colours, opacities and scales (never ``flower_id``)."""
    cls = colour_classes(g, roi=roi)
    axis_xy = _plant_axis_xy(g, cls.valid)
    M = g.means.astype(np.float64)
    P, Pw = M[cls.petal], cls.weight[cls.petal]
    C = M[cls.centre]
    if len(P) < min_petals:
        return []
    e = eps if eps is not None else float(np.clip(1.2 * _spacing(P), 0.0015, 0.008))
    ncomp, lab = _components(P, e)
    # yellowish blobs (possible centres), fragments merged
    blobs: list[np.ndarray] = []
    if len(C):
        ey = float(np.clip(1.2 * _spacing(C), 0.001, 0.006))
        ny, laby = _components(C, ey)
        cnt = np.bincount(laby, minlength=ny).astype(np.float64)
        cents = np.stack([np.bincount(laby, C[:, i], ny) for i in range(3)], axis=1) / cnt[:, None]
        _, blob_of = _components(cents, merge_dist)
        for idx in _groups(blob_of[laby]):
            pts = C[idx]
            if len(pts) >= 3 and np.linalg.norm(pts.max(0) - pts.min(0)) <= r_max:
                blobs.append(pts)
    blob_c = np.array([b.mean(0) for b in blobs]) if blobs else np.zeros((0, 3))
    other = cls.valid & ~cls.petal & ~cls.centre
    other_tree = cKDTree(M[other]) if other.any() else None
    other_pts = M[other]
    blob_tree = cKDTree(blob_c) if len(blob_c) else None
    valid_pts = M[cls.valid]
    valid_tree = cKDTree(valid_pts)

    def core_near(pt, rad):
        idx = valid_tree.query_ball_point(pt, 0.6 * rad)
        return valid_pts[idx] if len(idx) else None

    def back_near(pt, rad):
        if other_tree is None:
            return None
        idx = other_tree.query_ball_point(pt, 1.2 * rad)
        return other_pts[idx] if len(idx) else None

    def centre_near(pt, rad):
        if blob_tree is None:
            return None
        d, k = blob_tree.query(pt, k=1)
        return blobs[k] if d <= 0.6 * rad else None

    out: list[Proposal] = []
    for idx in _groups(lab):
        if len(idx) < min_petals:
            continue
        pts, w = P[idx], Pw[idx]
        ext = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        parts = [np.ones(len(pts), bool)]
        if ext > 2 * r_max and blob_tree is not None:  # a cluster of touching flowers: split by centres
            inside = [j for j in range(len(blobs)) if np.min(np.linalg.norm(pts - blob_c[j], axis=1)) <= 0.5 * r_max]
            if len(inside) >= 2:
                dd = np.linalg.norm(pts[:, None, :] - blob_c[inside][None], axis=2)
                owner = dd.argmin(axis=1)
                parts = [(owner == j) & (dd[:, j] <= r_max) for j in range(len(inside))]
        for part in parts:
            if part.sum() < min_petals:
                continue
            pp, ww = pts[part], w[part]
            c0 = np.average(pp, axis=0, weights=ww)
            r0 = float(np.percentile(np.linalg.norm(pp - c0, axis=1), 95))
            cen = centre_near(c0, max(r0, r_min))
            rr = max(r0, r_min)
            pos, nrm, radius, info = fit_flower(pp, ww, cen, back_near(c0, rr), axis_xy, core_pts=core_near(c0, rr))
            info["extent"] = ext
            if not (r_min <= radius <= r_max):
                continue
            if info["thickness"] > max_thickness or info["roundness"] < min_roundness:
                continue
            n_c = 0 if cen is None else len(cen)
            score = min(1.0, part.sum() / 150) * (1.0 if n_c else 0.7) * (1.0 - info["thickness"] / max_thickness / 2)
            out.append(Proposal(pos, nrm, radius, score=float(score), n_petal=int(part.sum()), n_centre=n_c,
                                sign_from=info["sign_from"], extra=info))
    out.sort(key=lambda p: -p.score)
    return out


def local_fit(g: GaussianCloud, point: np.ndarray, radius: float | None = None, hint: np.ndarray | None = None,
              search: float = 0.03, cls: ColourClasses | None = None, recentre: bool = True) -> Proposal | None:
    """Fit one flower near ``point`` (e.g. where the person clicked, or a flower's centre).

    Takes the petal Gaussians within ``search`` (or 1.4 × ``radius``) of ``point``, keeps the
    connected group nearest to it, fits the petal plane (sign by the cues of
    :func:`fit_flower`; ``hint``, e.g. toward the camera, when they are silent) and, when
    ``recentre``, moves the centre to the top of the yellowish dome. None when too few
    petals are nearby.
    """
    cls = cls or colour_classes(g)
    point = np.asarray(point, np.float64)
    reach = 1.4 * radius if radius is not None else search
    M = g.means.astype(np.float64)
    near = np.linalg.norm(M - point, axis=1) <= reach
    pm = near & cls.petal
    if pm.sum() < 8:
        pm = near & ~cls.centre & cls.valid  # no white nearby: any surface
        if pm.sum() < 8:
            return None
    P, Pw = M[pm], cls.weight[pm]
    e = float(np.clip(1.2 * _spacing(P), 0.0015, 0.008))
    n, lab = _components(P, e)
    if n > 1:
        nearest = int(np.argmin(np.linalg.norm(P - point, axis=1)))
        keep = lab == lab[nearest]
        if keep.sum() >= 8:
            P, Pw = P[keep], Pw[keep]
    c0 = np.average(P, axis=0, weights=Pw)
    r0 = radius if radius is not None else float(np.percentile(np.linalg.norm(P - c0, axis=1), 95))
    cm = near & cls.centre & (np.linalg.norm(M - c0, axis=1) <= 0.6 * max(r0, 0.004))
    C = M[cm] if cm.sum() >= 3 else None
    bm = near & cls.valid & ~cls.petal & ~cls.centre & (np.linalg.norm(M - c0, axis=1) <= 1.2 * max(r0, 0.004))
    B = M[bm] if bm.sum() >= 5 else None
    km = near & cls.valid & (np.linalg.norm(M - c0, axis=1) <= 0.6 * max(r0, 0.004))
    pos, nrm, rad, info = fit_flower(P, Pw, C, B, _plant_axis_xy(g, cls.valid), hint, core_pts=M[km])
    if not recentre:
        pos = point.copy()
    return Proposal(pos, nrm, rad, score=1.0, n_petal=len(P), n_centre=0 if C is None else len(C),
                    sign_from=info["sign_from"], extra=info)


def snap_facing(g: GaussianCloud, position: np.ndarray, radius: float = 0.015,
                current_facing: np.ndarray | None = None, cls: ColourClasses | None = None) -> np.ndarray | None:
    """The petal normal at a flower: the plane of the petal Gaussians within 1.4 × ``radius``
    of ``position``; its sign follows the flower's cues (dome, cup, sepals behind), else
    ``current_facing``. None when too few petals are near."""
    p = local_fit(g, position, radius=radius, hint=current_facing, cls=cls, recentre=False)
    return None if p is None else p.facing
