"""Rotations, rigid transforms and pinhole cameras. Conventions: docs/conventions.md."""

from .rotations import (
    look_at_world_from_camera,
    rotmat_to_unitquat_wxyz,
    unitquat_wxyz_to_rotmat,
    facing_angle_deg,
    project_to_so3,
    random_rotmat,
)
from .camera import PinholeCamera, d405_color_camera

__all__ = [
    "look_at_world_from_camera",
    "rotmat_to_unitquat_wxyz",
    "unitquat_wxyz_to_rotmat",
    "facing_angle_deg",
    "project_to_so3",
    "random_rotmat",
    "PinholeCamera",
    "d405_color_camera",
]
