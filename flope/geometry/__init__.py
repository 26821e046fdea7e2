"""Rotations, rigid transforms and pinhole cameras. Conventions: docs/conventions.md."""

from .rotations import (
    align_twist,
    angle_between_vectors_deg,
    angle_between_vectors_rad,
    axis_angle_to_rotmat,
    facing_angle_deg,
    frame_from_z,
    invert_rigid,
    look_at_world_from_camera,
    project_to_so3,
    random_rotmat,
    rotmat_about_z,
    rotmat_between_vectors,
    rotmat_to_unitquat_wxyz,
    similarity_matrix,
    split_similarity,
    slerp_unitquat_wxyz,
    swing_twist,
    unitquat_wxyz_to_rotmat,
)
from .alignment import pose_errors_after_alignment, transform_poses, umeyama_similarity
from .camera import REF_HEIGHT_PX, REF_WIDTH_PX, PinholeCamera, d405_color_camera
from .sh_rotation import rotate_sh, sh_band_rotation, sh_rotation_matrices
from .triangulation import reprojection_errors_px, triangulate_points

__all__ = [
    "align_twist",
    "angle_between_vectors_deg",
    "angle_between_vectors_rad",
    "axis_angle_to_rotmat",
    "facing_angle_deg",
    "frame_from_z",
    "invert_rigid",
    "look_at_world_from_camera",
    "project_to_so3",
    "random_rotmat",
    "rotmat_about_z",
    "rotmat_between_vectors",
    "rotmat_to_unitquat_wxyz",
    "similarity_matrix",
    "split_similarity",
    "slerp_unitquat_wxyz",
    "swing_twist",
    "unitquat_wxyz_to_rotmat",
    "REF_WIDTH_PX",
    "REF_HEIGHT_PX",
    "PinholeCamera",
    "d405_color_camera",
    "rotate_sh",
    "sh_band_rotation",
    "sh_rotation_matrices",
    "reprojection_errors_px",
    "triangulate_points",
    "umeyama_similarity",
    "transform_poses",
    "pose_errors_after_alignment",
]
