"""Parameters of the procedural bramble plant (:func:`flope.plant.make_bramble_plant`).

All lengths in metres, colours as display RGB in [0, 1] (before the baked lighting),
directions in the world frame (z up). ``BrambleParams.training()`` is the default plant the
datasets are rendered from; ``BrambleParams.held_out()`` is the test plant: another flower
count, height distribution, clustering and facing spread, a flowering side, pinker petals,
yellower leaves and a terracotta pot (the FloPE paper tests on a second plant "with a
different flower distribution than the training data").
"""

from __future__ import annotations

from dataclasses import dataclass, replace

Vec3 = tuple[float, float, float]
Range = tuple[float, float]


@dataclass
class BrambleParams:
    # ------------------------------------------------------------------ flowers
    n_flowers: int = 22
    """Open flowers (each annotated, with its own ``flower_id``)."""
    flower_radius_range: Range = (0.011, 0.018)
    """Centre-to-petal-tip radius, metres (2.2-3.6 cm across)."""
    cluster_fraction: float = 0.6
    """Fraction of the flowers that grow in clusters (cymes) of ``cluster_size_range``."""
    cluster_size_range: tuple[int, int] = (2, 4)
    cluster_spacing_range: Range = (0.03, 0.06)
    """Centre-to-centre distance of flowers within a cluster."""
    flower_height_range: Range = (0.45, 1.0)
    """Where along a cane (fraction of its arc length) flowering laterals start."""
    flower_side_deg: float | None = None
    """Azimuth (degrees, world) of a flowering side; None = all around the plant."""
    flower_side_strength: float = 0.0
    """0 = no preferred side; 1 = flowers strongly concentrated toward ``flower_side_deg``."""
    facing_up_bias: float = 0.35
    """How much facing directions tilt up from the outward direction (0 = pure outward)."""
    facing_spread_deg: float = 32.0
    """Random spread of the facing directions around outward/up."""
    downward_fraction: float = 0.12
    """Fraction of flowers that face downward (nodding)."""
    n_buds: int = 10
    occluded_fraction: float = 0.25
    """Fraction of flowers that get a leaf partly in front of them."""
    petal_color: Vec3 = (0.95, 0.94, 0.90)
    petal_pink: float = 0.15
    """0 = pure off-white petals; 1 = clearly pink-tinged tips."""
    pistil_color: Vec3 = (0.58, 0.68, 0.30)
    stamen_color: Vec3 = (0.93, 0.91, 0.80)
    anther_color: Vec3 = (0.94, 0.85, 0.48)
    bud_color: Vec3 = (0.86, 0.88, 0.74)
    sepal_color: Vec3 = (0.40, 0.49, 0.31)

    # ------------------------------------------------------------------ plant body
    n_canes: int = 7
    plant_height_range: Range = (0.62, 0.88)
    """Height above the ground of the cane apices."""
    plant_radius: float = 0.34
    """Horizontal reach of the arching canes."""
    n_leaves: int = 48
    leaf_size: float = 0.064
    """Terminal leaflet length (lateral leaflets are smaller)."""
    five_leaflet_fraction: float = 0.4
    """Fraction of compound leaves with 5 leaflets (the rest have 3)."""
    leaf_top_color: Vec3 = (0.19, 0.34, 0.12)
    leaf_bottom_color: Vec3 = (0.42, 0.52, 0.34)
    young_leaf_color: Vec3 = (0.36, 0.50, 0.16)
    cane_color: Vec3 = (0.36, 0.42, 0.20)
    cane_red_color: Vec3 = (0.45, 0.18, 0.16)
    stem_color: Vec3 = (0.42, 0.52, 0.27)
    thorns: bool = True
    stake: bool = True
    plant_label: bool = True

    # ------------------------------------------------------------------ pot
    pot_height: float = 0.25
    pot_top_radius: float = 0.125
    pot_bottom_radius: float = 0.10
    pot_color: Vec3 = (0.075, 0.075, 0.08)
    soil_color: Vec3 = (0.22, 0.16, 0.11)

    # ------------------------------------------------------------------ lighting (baked)
    sun_direction: Vec3 = (0.45, -0.35, 0.82)
    """Direction toward the sun (normalised internally)."""
    sun_strength: float = 0.48
    ambient: float = 0.68
    sky_occlusion: float = 0.45
    """How much the canopy darkens ambient light inside the plant (0 = none)."""
    shadows: bool = True
    colour_noise: float = 0.05
    sh_degree: int = 1
    """0 = view-independent colours (K = 1); 1 = a small specular sheen in degree-1 SH (K = 4)."""
    sheen: float = 0.05

    # ------------------------------------------------------------------ environment / capture
    ground: bool = True
    background: bool = True
    """A greenhouse bay around the plant: glass walls, metal frame, benches with plants."""
    n_floaters: int = 350
    """Low-opacity stray Gaussians, like a real 3DGS capture."""
    density: float = 1.0
    """Multiplies the number of Gaussians per unit area (about ``density`` x)."""

    # ------------------------------------------------------------------ presets
    @classmethod
    def training(cls) -> "BrambleParams":
        """The default (training) plant."""
        return cls()

    @classmethod
    def randomized(cls, seed: int) -> "BrambleParams":
        """A domain-randomised training plant: the default's parameters drawn from broad ranges
        around it (flower count, size, clustering, facing spread, occlusion, petal tint and
        leaf colours, pot colour, lighting), deterministic for ``seed``. For detector training
        data that covers plants other than the default (sim-to-real practice); the held-out test
        plant is never used to train. Ranges: see the code below."""
        import numpy as np

        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6A7D]))
        u = rng.uniform
        d = cls()

        def jitter(c: Vec3, a: float) -> Vec3:
            return tuple(float(np.clip(x + u(-a, a), 0.0, 1.0)) for x in c)

        s = u(0.85, 1.2)
        side = u(0, 360) if rng.random() < 0.5 else None
        return replace(
            d,
            n_flowers=int(rng.integers(18, 29)),
            flower_radius_range=(d.flower_radius_range[0] * s, d.flower_radius_range[1] * s),
            cluster_fraction=u(0.2, 0.7),
            flower_height_range=(u(0.25, 0.5), u(0.85, 1.0)),
            flower_side_deg=side,
            flower_side_strength=u(0.2, 0.8) if side is not None else 0.0,
            facing_up_bias=u(0.1, 0.45),
            facing_spread_deg=u(25.0, 50.0),
            downward_fraction=u(0.05, 0.25),
            occluded_fraction=u(0.15, 0.4),
            petal_color=jitter(d.petal_color, 0.03),
            petal_pink=u(0.0, 0.6),
            pistil_color=jitter(d.pistil_color, 0.06),
            n_leaves=int(rng.integers(40, 53)),
            leaf_size=d.leaf_size * u(0.9, 1.15),
            five_leaflet_fraction=u(0.2, 0.7),
            leaf_top_color=jitter(d.leaf_top_color, 0.05),
            leaf_bottom_color=jitter(d.leaf_bottom_color, 0.05),
            pot_color=tuple(float(x) for x in u(0.05, 0.7, 3)),
            sun_strength=u(0.35, 0.6),
            ambient=u(0.55, 0.8),
        )

    @classmethod
    def held_out(cls) -> "BrambleParams":
        """The test plant: different flower count, distribution and clustering, and slightly
        different colours (a second reconstructed plant in the same greenhouse)."""
        return replace(
            cls(),
            n_flowers=24,
            flower_radius_range=(0.012, 0.020),
            cluster_fraction=0.3,
            cluster_size_range=(2, 3),
            cluster_spacing_range=(0.035, 0.06),
            flower_height_range=(0.25, 0.9),
            flower_side_deg=200.0,
            flower_side_strength=0.7,
            facing_up_bias=0.15,
            facing_spread_deg=45.0,
            downward_fraction=0.22,
            n_buds=7,
            occluded_fraction=0.35,
            petal_color=(0.96, 0.93, 0.91),
            petal_pink=0.45,
            pistil_color=(0.62, 0.70, 0.34),
            n_canes=6,
            plant_height_range=(0.58, 0.8),
            plant_radius=0.36,
            n_leaves=44,
            leaf_size=0.07,
            five_leaflet_fraction=0.6,
            leaf_top_color=(0.23, 0.37, 0.13),
            leaf_bottom_color=(0.45, 0.54, 0.33),
            cane_red_color=(0.50, 0.22, 0.18),
            pot_color=(0.66, 0.38, 0.25),
            sun_direction=(-0.35, 0.5, 0.79),
        )
