"""The embedded default plant: a procedural potted bramble (blackberry/raspberry) made of 3D
Gaussians, standing in a greenhouse, with annotated flowers.

    from flope.plant import BrambleParams, make_bramble_plant, make_default_plant, make_held_out_plant
    scene = make_default_plant(seed=0)          # training plant, ~20-25 flowers
    test = make_held_out_plant(seed=1)          # held-out plant: another flower distribution
    scene = make_bramble_plant(BrambleParams(n_flowers=12, background=False), seed=3)

World z up, metres, pot on the ground at the origin (docs/conventions.md). Each flower's
petals, centre and stamens carry its ``flower_id``; the flower frame's origin is the top of
the pistil dome, z = facing direction, x = toward the first petal.
"""

from .bramble import make_bramble_plant, make_default_plant, make_held_out_plant
from .params import BrambleParams

__all__ = ["BrambleParams", "make_bramble_plant", "make_default_plant", "make_held_out_plant"]
