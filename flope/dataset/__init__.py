"""Stage 2b: labelled RGB-D datasets (BOP format) rendered from a plant scene."""

from .bop import BopDataset, GtFlower, View
from .contact_sheet import draw_flower_axes, make_contact_sheet
from .render_job import RenderConfig, render_dataset

__all__ = ["BopDataset", "GtFlower", "View", "RenderConfig", "render_dataset", "make_contact_sheet", "draw_flower_axes"]
