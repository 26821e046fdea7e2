"""``flope fit``: the per-plant pipeline that trains every model of a new plant into a model
folder (:func:`fit`, configured by :class:`FitConfig`; see :mod:`flope.fit.run`); several plants
into one folder of model folders (:func:`fit_plants`, :mod:`flope.fit.plants`)."""

from .config import FitConfig
from .plants import fit_plants
from .run import fit

__all__ = ["FitConfig", "fit", "fit_plants"]
