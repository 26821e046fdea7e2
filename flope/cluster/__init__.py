"""Renders on a Ray cluster: a thin layer over :func:`flope.dataset.render_dataset` (the same
plan, per-view renderer, part files, resume and merge), with the views run as Ray tasks and the
dataset written to a local folder or an fsspec URI; and fits of several plants, one Ray task
each. Needs the ``[ray]`` extra.

- :func:`render_dataset_ray`: ``flope render SCENE OUT --ray [--ray-address ADDR]``
- :class:`RayRunner`: the view runner :func:`flope.dataset.render_dataset` takes (also used by
  each fit's render stage)
- :func:`fit_plant_ray`: ``flope fit SCENE --out OUT --ray``, the whole fit as one Ray task (on a
  GPU node when the cluster has one), its views as Ray tasks
- :func:`fit_plants_ray`: ``flope fit A B C --out OUT --ray``, one fit per plant as a Ray task
- :func:`parse_output`: a local path or a validated fsspec URI
"""

from .ray_fit import fit_plant_ray, fit_plants_ray
from .ray_render import RayOptions, RayRunner, connect, render_dataset_ray, render_shard
from .storage import RemoteOutput, is_uri, parse_output

__all__ = ["RayOptions", "RayRunner", "connect", "fit_plant_ray", "fit_plants_ray", "render_dataset_ray",
           "render_shard", "RemoteOutput", "is_uri", "parse_output"]
