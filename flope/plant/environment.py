"""The pot, soil, stake and label, the greenhouse floor and a greenhouse bay around the plant."""

from __future__ import annotations

import numpy as np

from ._geom import LIT, UNLIT, GaussianBuffer, frame_from_normal, normalize, sunflower_disc, tube, value_noise_3d
from .organs import _mix
from .params import BrambleParams

# The greenhouse bay (world metres): floor rectangle, wall and ridge heights.
ROOM_X = (-3.0, 3.4)
ROOM_Y = (-2.7, 2.5)
WALL_H = 2.5
RIDGE_H = 3.5
KNEE_H = 0.55
BENCH_H = 0.78


def soil_height(p: BrambleParams) -> float:
    return p.pot_height - 0.03


def pot_radius_at(p: BrambleParams, z: float | np.ndarray) -> np.ndarray:
    return p.pot_bottom_radius + (p.pot_top_radius - p.pot_bottom_radius) * np.asarray(z) / p.pot_height


def _cylinder_grid(rng, r_of_z, z0, z1, sp):
    zs = np.arange(z0 + 0.5 * sp, z1, sp)
    pts, ph = [], []
    for i, z in enumerate(zs):
        r = float(r_of_z(z))
        n = max(8, int(2 * np.pi * r / sp))
        phi = (np.arange(n) + 0.5 * (i % 2)) * 2 * np.pi / n + rng.normal(0, 0.1 / n * 6, n)
        pts.append(np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(n, z) + rng.normal(0, 0.15 * sp, n)]))
        ph.append(phi)
    return np.concatenate(pts), np.concatenate(ph)


def add_pot(buf: GaussianBuffer, rng: np.random.Generator, p: BrambleParams, density: float = 1.0) -> None:
    d = max(density, 0.05)
    H, rt, rb = p.pot_height, p.pot_top_radius, p.pot_bottom_radius
    plastic = float(np.mean(p.pot_color)) < 0.25
    sheen = 0.06 if plastic else 0.01
    col_noise = 0.04 if plastic else 0.08
    slope = (rt - rb) / H
    # outer wall
    sp = 0.0055 / np.sqrt(d)
    pts, phi = _cylinder_grid(rng, lambda z: pot_radius_at(p, z), 0.0, H - 0.014, sp)
    nrm = normalize(np.column_stack([np.cos(phi), np.sin(phi), np.full(len(phi), -slope)]))
    fr = frame_from_normal(nrm, np.array([0, 0, 1.0]))
    n = len(pts)
    sc = np.tile([0.68 * sp, 0.68 * sp, 0.1 * sp], (n, 1))
    col = np.tile(p.pot_color, (n, 1)) * (1 + rng.normal(0, col_noise, (n, 1)))
    if not plastic:  # terracotta mottling and a paler, mineral-stained foot
        col *= (1 + 0.08 * value_noise_3d(pts, int(rng.integers(1 << 30)), 0.05))[:, None]
        col = _mix(col, [0.75, 0.66, 0.58], 0.5 * np.exp(-pts[:, 2] / 0.03))
    else:  # moulded rings under the rim
        ring = np.abs(((H - pts[:, 2]) / 0.012) % 1.0 - 0.5) < 0.12
        col *= np.where(ring & (pts[:, 2] > H - 0.07), 1.35, 1.0)[:, None]
        col = _mix(col, [0.30, 0.27, 0.22], 0.25 * np.exp(-pts[:, 2] / 0.02))  # dust at the foot
    buf.add(pts, fr, sc, col, opacity_logit=4.5, sheen=sheen, group="pot", caster=True)
    # rim: a rolled lip
    ang = np.linspace(0, 2 * np.pi, 200)
    circle = np.column_stack([(rt + 0.004) * np.cos(ang), (rt + 0.004) * np.sin(ang), np.full(200, H - 0.007)])
    tb = tube(circle, 0.0075, rng, spacing=0.004 / np.sqrt(d), n_around=10)
    m = len(tb["means"])
    colr = np.tile(p.pot_color, (m, 1)) * (1 + rng.normal(0, col_noise, (m, 1))) * (1.15 if plastic else 1.0)
    buf.add(tb["means"], tb["frames"], tb["scales"], colr, opacity_logit=4.5, sheen=sheen, group="pot", caster=True)
    # inner wall above the soil
    zs = soil_height(p)
    pts, phi = _cylinder_grid(rng, lambda z: pot_radius_at(p, z) - 0.004, zs - 0.005, H - 0.004, sp)
    nrm = -normalize(np.column_stack([np.cos(phi), np.sin(phi), np.full(len(phi), -slope)]))
    fr = frame_from_normal(nrm, np.array([0, 0, 1.0]))
    n = len(pts)
    col = np.tile(p.pot_color, (n, 1)) * 0.8 * (1 + rng.normal(0, col_noise, (n, 1)))
    buf.add(pts, fr, np.tile([0.68 * sp, 0.68 * sp, 0.1 * sp], (n, 1)), col, opacity_logit=4.5, group="pot",
            caster=True)
    # soil: compost with perlite specks and a little moss
    rs = float(pot_radius_at(p, zs)) - 0.004
    sps = 0.0042 / np.sqrt(d)
    ns = int(np.pi * rs ** 2 / sps ** 2)
    xy = sunflower_disc(ns, rng) * rs
    z = zs + rng.normal(0, 0.0015, ns) - 0.004 * (np.hypot(xy[:, 0], xy[:, 1]) / rs) ** 4 * -1
    pts = np.column_stack([xy, z])
    nrm = normalize(np.column_stack([rng.normal(0, 0.35, (ns, 2)), np.ones(ns)]))
    fr = frame_from_normal(nrm, np.array([1.0, 0, 0]))
    col = np.tile(p.soil_color, (ns, 1)) * np.exp(rng.normal(0, 0.2, (ns, 1)))
    u = rng.random(ns)
    col[u < 0.05] = np.array([0.85, 0.84, 0.80]) * rng.uniform(0.8, 1.05, (int((u < 0.05).sum()), 1))
    moss = (u > 0.97)
    col[moss] = np.array([0.25, 0.38, 0.12]) * rng.uniform(0.8, 1.2, (int(moss.sum()), 1))
    sc = np.column_stack([np.full(ns, 0.65 * sps), np.full(ns, 0.6 * sps), np.full(ns, 0.25 * sps)])
    sc[u < 0.05] *= 0.6
    buf.add(pts, fr, sc, col, opacity_logit=4.5, group="pot", caster=True)


def add_stake(buf: GaussianBuffer, rng: np.random.Generator, p: BrambleParams, xy: np.ndarray, top: float,
              density: float = 1.0) -> None:
    """A bamboo support cane stuck in the pot."""
    zs = soil_height(p)
    pts = np.column_stack([np.full(50, xy[0]), np.full(50, xy[1]), np.linspace(zs - 0.01, top, 50)])
    pts[:, :2] += np.linspace(0, 1, 50)[:, None] * rng.normal(0, 0.01, 2)
    tb = tube(pts, 0.0045, rng, spacing=0.003 / np.sqrt(density), n_around=8)
    n = len(tb["means"])
    zz = tb["means"][:, 2]
    col = np.tile([0.72, 0.62, 0.42], (n, 1)) * (1 + rng.normal(0, 0.04, (n, 1)))
    col *= (1 + 0.06 * np.sin(tb["u"] * 40))[:, None]
    node = np.abs(((zz - zs) / 0.17) % 1.0 - 0.5) > 0.47
    col[node] *= np.array([0.75, 0.70, 0.62])
    buf.add(tb["means"], tb["frames"], tb["scales"], col, opacity_logit=4.5, sheen=0.04, group="plant", caster=True)


def add_label(buf: GaussianBuffer, rng: np.random.Generator, p: BrambleParams, density: float = 1.0) -> None:
    """A white plastic plant label stuck in the soil near the rim."""
    zs = soil_height(p)
    az = rng.uniform(0, 2 * np.pi)
    out = np.array([np.cos(az), np.sin(az), 0.0])
    side = np.array([-np.sin(az), np.cos(az), 0.0])
    r = p.pot_top_radius - 0.03
    up = normalize(np.array([0, 0, 1.0]) + 0.25 * out)
    nrm = normalize(np.cross(side, up))
    sp = 0.0025 / np.sqrt(density)
    u, v = np.meshgrid(np.arange(-0.0075, 0.0075, sp), np.arange(-0.02, 0.075, sp), indexing="ij")
    u, v = u.ravel(), v.ravel()
    tip = v < -0.01
    keep = ~tip | (np.abs(u) < 0.0075 * (v + 0.02) / 0.01)
    u, v = u[keep], v[keep]
    base = np.array([r * np.cos(az), r * np.sin(az), zs])
    col = np.tile([0.90, 0.90, 0.86], (len(u), 1))
    text = (v > 0.03) & (v < 0.065) & (np.abs(((v - 0.03) / 0.007) % 1.0 - 0.5) < 0.2) & (np.abs(u) < 0.0055)
    col[text] = [0.25, 0.25, 0.25]
    col *= 1 + rng.normal(0, 0.03, (len(u), 1))
    for sgn in (1.0, -1.0):
        pts = base + u[:, None] * side + v[:, None] * up + sgn * 0.0004 * nrm
        fr = frame_from_normal(np.tile(sgn * nrm, (len(u), 1)), up)
        cc = col if sgn > 0 else np.tile([0.88, 0.88, 0.84], (len(u), 1))
        buf.add(pts, fr, np.tile([0.7 * sp, 0.7 * sp, 0.1 * sp], (len(u), 1)), cc, opacity_logit=4.5, sheen=0.03,
                group="pot", caster=True)


def add_ground(buf: GaussianBuffer, rng: np.random.Generator, p: BrambleParams, density: float = 1.0) -> None:
    """Greenhouse floor: grey-beige gravel with stains, finer near the pot."""
    d = max(density, 0.05)
    r = p.pot_bottom_radius + 0.002
    r_max = 4.6 if p.background else 1.6
    pts_l, nrm_l, sz_l = [], [], []
    i = 0
    while r < r_max:
        s = min(0.06, (0.011 + 0.014 * r)) / np.sqrt(d)
        n = max(12, int(2 * np.pi * r / s))
        phi = (np.arange(n) + rng.uniform(0, 1)) * 2 * np.pi / n + rng.normal(0, 0.3 / n * 2 * np.pi, n)
        rr = r + rng.uniform(-0.4, 0.4, n) * s
        pts_l.append(np.column_stack([rr * np.cos(phi), rr * np.sin(phi), np.zeros(n)]))
        sz_l.append(np.full(n, s))
        r += s
        i += 1
    pts = np.concatenate(pts_l)
    s = np.concatenate(sz_l)
    if p.background:
        k = (pts[:, 0] > ROOM_X[0]) & (pts[:, 0] < ROOM_X[1]) & (pts[:, 1] > ROOM_Y[0]) & (pts[:, 1] < ROOM_Y[1])
        pts, s = pts[k], s[k]
    n = len(pts)
    pebble = np.exp(rng.normal(0, 0.16, n))
    pts[:, 2] = rng.uniform(0, 0.35, n) * s * 0.5 * pebble
    nrm = normalize(np.column_stack([rng.normal(0, 0.3, (n, 2)), np.ones(n)]))
    fr = frame_from_normal(nrm, np.column_stack([rng.normal(size=(n, 2)), np.zeros(n)]))
    base = np.array([0.47, 0.45, 0.42])
    warm = rng.normal(0, 1, n)
    col = base * pebble[:, None] * (1 + 0.05 * warm[:, None] * np.array([1.0, 0.2, -0.8]))
    stain = value_noise_3d(pts, int(rng.integers(1 << 30)), 0.9)
    col *= (0.92 + 0.1 * stain)[:, None]
    rad = np.hypot(pts[:, 0], pts[:, 1])
    col *= (1 - 0.45 * np.exp(-(rad - p.pot_bottom_radius) / 0.03))[:, None]  # contact shadow
    wet = np.exp(-((rad - p.pot_bottom_radius) / 0.25) ** 2)  # damp gravel around the pot (watering)
    col *= (1 - 0.2 * wet)[:, None]
    u = rng.random(n)
    deb = (u < 0.004) & (rad < 1.2)
    col[deb] = np.array([0.45, 0.36, 0.20]) * rng.uniform(0.7, 1.2, (int(deb.sum()), 1))
    sc = np.column_stack([0.68 * s * pebble, 0.6 * s * pebble, 0.15 * s])
    buf.add(pts, fr, sc, col, opacity_logit=4.5, group="ground", caster=False)


def _wall_points(rng, p0, du, dv, lu, lv, sp, *, mask=None):
    """Jittered grid on the rectangle p0 + u du + v dv, u in [0, lu], v in [0, lv]."""
    u, v = np.meshgrid(np.arange(0.5 * sp, lu, sp), np.arange(0.5 * sp, lv, sp), indexing="ij")
    u = u.ravel() + rng.uniform(-0.3, 0.3, u.size) * sp
    v = v.ravel() + rng.uniform(-0.3, 0.3, v.size) * sp
    if mask is not None:
        k = mask(u, v)
        u, v = u[k], v[k]
    return p0 + u[:, None] * du + v[:, None] * dv, u, v


def add_greenhouse(buf: GaussianBuffer, rng: np.random.Generator, p: BrambleParams, density: float = 1.0) -> None:
    """Walls of glass with an aluminium frame, a gable roof, benches with plants, lamps."""
    d = max(density, 0.05)
    x0, x1 = ROOM_X
    y0, y1 = ROOM_Y
    yc = 0.5 * (y0 + y1)
    sp = 0.1 / np.sqrt(d)
    seed = int(rng.integers(1 << 30))
    ex = np.array([1.0, 0, 0])
    ey = np.array([0, 1.0, 0])
    ez = np.array([0, 0, 1.0])

    def outside_view(pts, h):
        """What one sees through the glass: sky, a treeline/neighbouring houses, haze."""
        n = len(pts)
        hor = 1.25 + 0.35 * value_noise_3d(pts * np.array([1, 1, 0]), seed + 1, 2.5) + 0.3 * value_noise_3d(
            pts * np.array([1, 1, 0]), seed + 2, 0.8)
        sky = _mix(np.tile([0.78, 0.84, 0.92], (n, 1)), [0.95, 0.97, 0.99], np.clip((h - hor) / 2.0, 0, 1))
        veg = np.array([0.30, 0.37, 0.28]) * (1 + 0.25 * value_noise_3d(pts, seed + 3, 0.4))[:, None]
        col = np.where((h < hor)[:, None], veg, sky)
        col = _mix(col, [0.86, 0.88, 0.88], 0.35)  # glass haze / dirt / reflections
        col *= (1 + 0.03 * rng.normal(size=(n, 1)))
        return col

    walls = [  # (origin, along, inward normal, length)
        (np.array([x0, y0, 0]), ex, ey, x1 - x0),
        (np.array([x1, y1, 0]), -ex, -ey, x1 - x0),
        (np.array([x0, y1, 0]), -ey, ex, y1 - y0),
        (np.array([x1, y0, 0]), ey, -ex, y1 - y0),
    ]
    for o, du, nin, lu in walls:
        gable = abs(du[1]) > 0.5
        top = RIDGE_H if gable else WALL_H

        def mask(u, v, gable=gable, du=du, o=o):
            if not gable:
                return np.ones(u.shape, bool)
            yy = o[1] + u * du[1]
            roof = WALL_H + (RIDGE_H - WALL_H) * (1 - np.abs(yy - yc) / (0.5 * (y1 - y0)))
            return v < roof

        pts, u, v = _wall_points(rng, o, du, ez, lu, top, sp, mask=mask)
        pts = pts + nin * 0.0
        n = len(pts)
        knee = v < KNEE_H
        col = outside_view(pts, v)
        col[knee] = np.array([0.60, 0.60, 0.58]) * (1 + 0.05 * rng.normal(size=(int(knee.sum()), 1)))
        fr = frame_from_normal(np.tile(nin, (n, 1)), ez)
        sc = np.tile([0.7 * sp, 0.7 * sp, 0.004], (n, 1))
        mat = np.where(knee, LIT, UNLIT)
        buf.add(pts, fr, sc, col, opacity_logit=5.0, material=mat, group="background", caster=False)
        # frame: mullions every ~1 m, transoms
        nm = max(2, int(round(lu / 1.05)))
        frame_pts = []
        for uu in np.linspace(0, lu, nm + 1):
            yy = o[1] + uu * du[1]
            hmax = (WALL_H + (RIDGE_H - WALL_H) * (1 - abs(yy - yc) / (0.5 * (y1 - y0)))) if gable else WALL_H
            zz = np.arange(KNEE_H, hmax, 0.035)
            frame_pts.append((o + uu * du + nin * 0.03 + zz[:, None] * ez, ez))
        for hh in (KNEE_H, 1.5, WALL_H):
            uu = np.arange(0, lu, 0.035)
            frame_pts.append((o + uu[:, None] * du + nin * 0.03 + hh * ez, du))
        for fp, axis in frame_pts:
            m = len(fp)
            fr = frame_from_normal(np.tile(nin, (m, 1)), axis)
            col = np.tile([0.55, 0.57, 0.60], (m, 1)) * (1 + 0.05 * rng.normal(size=(m, 1)))
            buf.add(fp, fr, np.tile([0.028, 0.016, 0.005], (m, 1)), col, opacity_logit=5.0, material=LIT,
                    group="background", caster=False)
    # roof: two glass slopes with rafters
    half = 0.5 * (y1 - y0)
    slope_len = float(np.hypot(half, RIDGE_H - WALL_H))
    for sgn, ye in ((-1, y0), (1, y1)):
        o = np.array([x0, ye, WALL_H])
        dv = normalize(np.array([0, yc - ye, RIDGE_H - WALL_H]))
        nin = normalize(np.cross(ex, dv)) * (1 if sgn < 0 else -1)
        if nin[2] > 0:
            nin = -nin
        pts, u, v = _wall_points(rng, o, ex, dv, x1 - x0, slope_len, sp * 1.15)
        n = len(pts)
        col = _mix(np.tile([0.86, 0.90, 0.95], (n, 1)), [0.95, 0.96, 0.97], v / slope_len)
        col *= 1 + 0.04 * value_noise_3d(pts, seed + 5, 1.5)[:, None]
        fr = frame_from_normal(np.tile(nin, (n, 1)), ex)
        buf.add(pts, fr, np.tile([0.7 * sp * 1.15, 0.7 * sp * 1.15, 0.004], (n, 1)), col, opacity_logit=5.0,
                material=UNLIT, group="background", caster=False)
        for xx in np.linspace(x0, x1, 8):
            vv = np.arange(0, slope_len, 0.035)
            fp = o + (xx - x0) * ex + vv[:, None] * dv + nin * 0.04
            m = len(fp)
            fr = frame_from_normal(np.tile(nin, (m, 1)), dv)
            col = np.tile([0.50, 0.52, 0.55], (m, 1)) * (1 + 0.05 * rng.normal(size=(m, 1)))
            buf.add(fp, fr, np.tile([0.028, 0.02, 0.005], (m, 1)), col, opacity_logit=5.0, material=UNLIT,
                    group="background", caster=False)
    # ridge beam
    xs = np.arange(x0, x1, 0.035)
    fp = np.column_stack([xs, np.full(len(xs), yc), np.full(len(xs), RIDGE_H - 0.05)])
    fr = frame_from_normal(np.tile(-ez, (len(xs), 1)), ex)
    buf.add(fp, fr, np.tile([0.03, 0.03, 0.01], (len(xs), 1)), [0.45, 0.47, 0.5], opacity_logit=5.0, material=UNLIT,
            group="background", caster=False)

    # benches along the long walls, with potted plants
    for yb0, yb1 in ((y0 + 0.12, y0 + 0.98), (y1 - 0.98, y1 - 0.12)):
        bx0, bx1 = x0 + 0.3, x1 - 0.3
        spb = 0.045 / np.sqrt(d)
        pts, u, v = _wall_points(rng, np.array([bx0, yb0, BENCH_H]), ex, ey, bx1 - bx0, yb1 - yb0, spb)
        n = len(pts)
        mesh = (np.abs(np.sin(u * 60) * np.sin(v * 60)) > 0.3)
        col = np.tile([0.42, 0.43, 0.44], (n, 1)) * np.where(mesh, 1.0, 0.75)[:, None] * (1 + 0.06 * rng.normal(size=(n, 1)))
        fr = frame_from_normal(np.tile(ez, (n, 1)), ex)
        buf.add(pts, fr, np.tile([0.7 * spb, 0.7 * spb, 0.003], (n, 1)), col, opacity_logit=4.5, group="background",
                caster=False)
        # front rail and legs
        yf = yb1 if yb0 < yc else yb0
        xs = np.arange(bx0, bx1, 0.03)
        for zz in (BENCH_H - 0.02, BENCH_H - 0.06):
            fp = np.column_stack([xs, np.full(len(xs), yf), np.full(len(xs), zz)])
            fr = frame_from_normal(np.tile([0, -np.sign(yf - yc), 0], (len(xs), 1)), ex)
            buf.add(fp, fr, np.tile([0.025, 0.02, 0.004], (len(xs), 1)), [0.52, 0.53, 0.55], opacity_logit=5.0,
                    group="background", caster=False)
        for xl in np.arange(bx0 + 0.05, bx1, 1.2):
            for yl in (yb0 + 0.03, yb1 - 0.03):
                zz = np.arange(0, BENCH_H, 0.03)
                fp = np.column_stack([np.full(len(zz), xl), np.full(len(zz), yl), zz])
                fr = frame_from_normal(np.tile([0, -np.sign(yl - yc), 0], (len(zz), 1)), ez)
                buf.add(fp, fr, np.tile([0.025, 0.012, 0.008], (len(zz), 1)), [0.45, 0.46, 0.48], opacity_logit=5.0,
                        group="background", caster=False)
        # plants on the bench
        xp = bx0 + 0.25
        while xp < bx1 - 0.2:
            _add_blob_plant(buf, rng, np.array([xp, rng.uniform(yb0 + 0.25, yb1 - 0.25), BENCH_H]), d)
            xp += rng.uniform(0.35, 0.7)
    # a few big plants on the floor along the gable ends
    for _ in range(6):
        xx = rng.choice([x0 + 0.45, x1 - 0.45]) + rng.normal(0, 0.08)
        yy = rng.uniform(y0 + 1.3, y1 - 1.3)
        _add_blob_plant(buf, rng, np.array([xx, yy, 0.0]), d, big=True)
    # hanging lamps (LED bars) over the aisle
    for xx in (-1.6, 0.4, 2.2):
        for yy in (yc - 1.0, yc + 1.0):
            u, v = np.meshgrid(np.linspace(-0.55, 0.55, 24), np.linspace(-0.06, 0.06, 4), indexing="ij")
            fp = np.column_stack([xx + u.ravel(), yy + v.ravel(), np.full(u.size, 2.35)])
            m = len(fp)
            fr = frame_from_normal(np.tile(-ez, (m, 1)), ex)
            buf.add(fp, fr, np.tile([0.03, 0.025, 0.01], (m, 1)), [0.98, 0.93, 0.86], opacity_logit=5.0,
                    material=UNLIT, group="background", caster=False)
            fp2 = fp + 0.03 * ez
            buf.add(fp2, frame_from_normal(np.tile(ez, (m, 1)), ex), np.tile([0.03, 0.03, 0.02], (m, 1)), [0.2, 0.2, 0.22], opacity_logit=5.0,
                    material=UNLIT, group="background", caster=False)


def _add_blob_plant(buf: GaussianBuffer, rng: np.random.Generator, base: np.ndarray, d: float, big: bool = False) -> None:
    """A blurred potted plant: a pot and a cloud of leaf-like Gaussians."""
    pr = rng.uniform(0.07, 0.11) * (1.6 if big else 1.0)
    ph = rng.uniform(0.1, 0.16) * (1.8 if big else 1.0)
    # pot
    m = int(70 * d)
    phi = rng.uniform(0, 2 * np.pi, m)
    zz = rng.uniform(0, ph, m)
    pts = base + np.column_stack([pr * np.cos(phi), pr * np.sin(phi), zz])
    nrm = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(m)])
    fr = frame_from_normal(nrm, np.array([0, 0, 1.0]))
    pc = [0.08, 0.08, 0.09] if rng.random() < 0.7 else [0.6, 0.36, 0.24]
    buf.add(pts, fr, np.tile([0.025, 0.025, 0.004], (m, 1)), pc, opacity_logit=4.5, group="background", caster=False)
    # foliage
    rad = rng.uniform(0.12, 0.26) * (1.7 if big else 1.0)
    hgt = rng.uniform(0.15, 0.45) * (2.2 if big else 1.0)
    n = int(rng.integers(180, 320) * d * (2.0 if big else 1.0))
    u = normalize(rng.normal(size=(n, 3)))
    rr = rng.random(n) ** 0.4
    c = base + np.array([0, 0, ph + 0.45 * hgt])
    pts = c + u * rr[:, None] * np.array([rad, rad, 0.5 * hgt])
    nrm = normalize(u + rng.normal(0, 0.5, (n, 3)))
    fr = frame_from_normal(nrm, rng.normal(size=(n, 3)))
    green = np.array([rng.uniform(0.14, 0.30), rng.uniform(0.30, 0.45), rng.uniform(0.08, 0.18)])
    col = green * (0.6 + 0.5 * rr[:, None]) * (1 + 0.12 * rng.normal(size=(n, 1)))
    if rng.random() < 0.35:  # flowering / fruiting plants
        k = rng.random(n) < 0.06
        col[k] = rng.choice([[0.9, 0.9, 0.85], [0.85, 0.2, 0.15], [0.9, 0.75, 0.2]])
    s = rng.uniform(0.012, 0.03, n) * (1.5 if big else 1.0)
    buf.add(pts, fr, np.column_stack([s, 0.7 * s, 0.1 * s]), col, opacity_logit=rng.uniform(2.0, 4.5, n),
            transl=0.3, group="background", caster=False)
