"""Pose refinement over many views and the global flower map (FloPE paper, "Pose Refinement").

    from flope.refine import FlowerMap, MapConfig, Measurement, OracleNoisyEstimator
    fmap = FlowerMap(MapConfig(rotation_filter="sphere"), autosave_path="map.json")
    fmap.update(measurements, t, camera, world_from_camera, depth)

Filters (:mod:`.filters`): ``"r9"`` — the paper's R⁹ + SVD rotation filter (with the twist
of each measurement aligned to the state; ``"r9-raw"`` without), ``"sphere"`` — the facing
direction on S² with a tangent-space update. ``benchmarks/bench_refine.py`` compares them on
the same measurement streams; the default (:data:`DEFAULT_ROTATION_FILTER`) is its winner.
"r9" and "sphere" fold a reversed facing onto the track's side and let the views vote on the
side (``MapConfig.rotation_sign_vote``); "r9-raw" is the paper's literal filter.
"""

from .filters import (DEFAULT_ROTATION_FILTER, ROTATION_FILTERS, PositionKF, R9RotationFilter,
                      SphereFacingFilter, align_twist, make_rotation_filter)
from .map import CONFIRMED, DROPPED, TENTATIVE, FlowerMap, FlowerTrack, MapConfig
from .measurement import Estimator, Measurement, MeasurementLike, RangeBiasModel
from .simulated import OracleNoiseConfig, OracleNoisyEstimator

__all__ = ["DEFAULT_ROTATION_FILTER", "ROTATION_FILTERS", "PositionKF", "R9RotationFilter", "SphereFacingFilter",
           "align_twist", "make_rotation_filter", "FlowerMap", "FlowerTrack", "MapConfig", "TENTATIVE",
           "CONFIRMED", "DROPPED", "Estimator", "Measurement", "MeasurementLike", "OracleNoiseConfig",
           "OracleNoisyEstimator", "RangeBiasModel"]
