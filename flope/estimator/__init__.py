"""Stage 5: the flower pose estimator P(I, D) and FloPE's Table I evaluation.

- :class:`Estimator` (:mod:`.estimator`): detect -> rectified crops -> PoseNet -> depth uplift ->
  world frame; one :class:`FlowerMeasurement` per flower, with uncertainty.
- :func:`evaluate_table1` (:mod:`.evaluate`): teacher and student paths on a held-out plant.
"""

from .estimator import Estimator, EstimatorConfig, EstimatorResult, FlowerMeasurement, detection_arrays

__all__ = ["Estimator", "EstimatorConfig", "EstimatorResult", "FlowerMeasurement", "detection_arrays",
           "evaluate_table1", "EvalConfig"]


def __getattr__(name):
    if name in ("evaluate_table1", "EvalConfig"):
        from . import evaluate

        return getattr(evaluate, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
