"""What the single-shot estimator P(I, D) hands the refinement stage, as a small Protocol.

Conventions (docs/conventions.md): metres, world z up, OpenCV camera axes, flower z = facing
direction = third column of ``R_world_flower``; pixel (u, v) = (column, row).

The closed loop only needs these fields, so any estimator that returns objects with them
plugs in (the real one is ``flope.estimator``, issue 4). Until then
:class:`flope.refine.simulated.OracleNoisyEstimator` is a *simulation* source built from the
renderer's ground truth plus modelled noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

import numpy as np


@runtime_checkable
class MeasurementLike(Protocol):
    """One detected flower in one RGB-D frame, in the world frame."""

    position_world: np.ndarray       # (3,) metres: the flower centre (pistil top)
    R_world_flower: np.ndarray       # (3, 3): third column = facing direction; twist arbitrary
    cov_position_world: np.ndarray   # (3, 3) m^2
    rot_sigma_rad: float             # 1-sigma facing-direction error per tangent axis (radians)
    depth_valid: bool                # False: position_world is not a 3D fix (no depth at the centre)
    score: float                     # detection confidence in [0, 1]
    center_px: np.ndarray            # (2,) pixel (u, v) of the flower centre


class Estimator(Protocol):
    """``P(I, D)``: RGB (H, W, 3 uint8), z-depth (H, W float32 m, 0 = invalid), K (3, 3),
    ``world_from_camera`` (4, 4) -> measurements in the world frame."""

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray,
                 world_from_camera: np.ndarray) -> Sequence[MeasurementLike]: ...


@dataclass
class Measurement:
    """The concrete measurement type used by the simulation source and the tests.

    ``sim_truth_id`` is the ground-truth flower id the simulation drew this measurement from
    (-1 for a false positive); it exists only for scoring and is never read by the filters,
    the map or the Commander.
    """

    position_world: np.ndarray
    R_world_flower: np.ndarray
    cov_position_world: np.ndarray
    rot_sigma_rad: float
    depth_valid: bool = True
    score: float = 1.0
    center_px: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    camera_position_world: np.ndarray | None = None
    area_px: float = float("nan")    # visible pixels of the flower's mask (NaN: unknown)
    # the facing's sign and axis came from the depth image (the petal plane), not from the
    # appearance network alone; None: unknown (trusted like a depth-derived one)
    facing_from_depth: bool | None = None
    sim_truth_id: int = -1

    @property
    def facing_world(self) -> np.ndarray:
        return np.asarray(self.R_world_flower)[:, 2]


def truth_id(m: MeasurementLike) -> int:
    """The simulation's ground-truth label of a measurement (-1 when unknown)."""
    return int(getattr(m, "sim_truth_id", -1))
