"""From a sparse model's frame to flope's world: metres, z up, the plant at the origin on z = 0.

``world_from_model`` is a similarity ``p -> s R p + t`` (docs/conventions.md). Where its parts
come from, in order of preference:

- scale: the capture's metric poses (a flope dataset, an RGB-D source with poses, ``--poses
  known``); else the depth frames against the sparse points (:func:`scale_from_depth`, the
  median of depth / model z over every observation); else an ArUco marker of known side
  (:func:`flope.scene.transform.scale_from_aruco`); else ``scale`` given by the caller;
- up: the capture's metric poses; else the ground plane of the sparse points
  (:func:`flope.scene.transform.fit_ground_plane`) when its normal agrees with the cameras' mean
  up vector within 45°, else that up vector (:func:`~flope.scene.transform.up_from_camera_up_vectors`);
- origin: the point the cameras look at (least squares over their optical axes) at x = y = 0,
  the ground plane (or the lowest plant points) at z = 0.

The plant region (``plant_bounds``) is the box of the points within a cylinder around that
point. :func:`truth_report` measures the camera poses against known true poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import FlopeError
from ..geometry import (angle_between_vectors_deg, pose_errors_after_alignment, rotmat_between_vectors,
                        similarity_matrix, transform_poses)
from .inputs import Capture
from .sfm import SparseModel

E_Z = np.array([0.0, 0.0, 1.0])
MIN_DEPTH_SAMPLES = 20
PLANE_UP_AGREEMENT_DEG = 45.0
PLANT_RADIUS_OF_CAMERA_DISTANCE = 0.6   # the plant cylinder's radius / the cameras' median distance
GROUND_BAND_M = 0.01                    # points this close to z = 0 are ground, not plant


@dataclass
class Alignment:
    world_from_model: np.ndarray
    scale_from: str
    up_from: str
    plant_bounds: list
    centre_world: np.ndarray
    camera_distance_m: float
    notes: list[str] = field(default_factory=list)
    details: dict = field(default_factory=dict)

    def record(self) -> dict:
        return {"world_from_model": self.world_from_model.tolist(), "scale_from": self.scale_from,
                "up_from": self.up_from, "plant_bounds": self.plant_bounds,
                "centre_world": self.centre_world.tolist(), "camera_distance_m": self.camera_distance_m,
                "notes": self.notes, **self.details}


def scale_from_depth(model: SparseModel, depths: list[np.ndarray]) -> tuple[float, dict]:
    """Metres per model unit: the median over every observation (point ``p`` seen in frame
    ``i``) of the frame's z-depth at the point's pixel (nearest pixel, 0 = none) divided by the
    point's z in that camera (model units). Returns the scale and ``{"samples", "mad_rel"}``
    (median absolute deviation of the ratios / the scale). Too few samples: a FlopeError."""
    pose_of = {int(i): k for k, i in enumerate(model.image_index)}
    ratios = []
    for img in np.unique(model.obs_image):
        k = pose_of.get(int(img))
        d = depths[int(img)] if int(img) < len(depths) else None
        if k is None or d is None:
            continue
        pts = model.xyz[model.obs_point[model.obs_image == img]]
        cfw = np.linalg.inv(model.world_from_camera[k])
        pc = pts @ cfw[:3, :3].T + cfw[:3, 3]
        z = pc[:, 2]
        ok = z > 1e-9
        K = model.K[k]
        u = np.round(K[0, 0] * pc[ok, 0] / z[ok] + K[0, 2]).astype(np.int64)
        v = np.round(K[1, 1] * pc[ok, 1] / z[ok] + K[1, 2]).astype(np.int64)
        h, w = d.shape
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        dz = d[v[inside], u[inside]].astype(np.float64)
        zz = z[ok][inside]
        good = dz > 0
        ratios.append(dz[good] / zz[good])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    if len(r) < MIN_DEPTH_SAMPLES:
        raise FlopeError(f"scale from depth: only {len(r)} sparse points have a depth reading (needs "
                         f"{MIN_DEPTH_SAMPLES}); check that the depth frames are aligned to the RGB frames")
    s = float(np.median(r))
    return s, {"samples": int(len(r)), "mad_rel": float(np.median(np.abs(r - s)) / s)}


def look_at_point(world_from_camera: np.ndarray) -> np.ndarray:
    """The point closest (least squares) to every camera's optical axis (OpenCV +z)."""
    T = np.asarray(world_from_camera, np.float64)
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c, d in zip(T[:, :3, 3], T[:, :3, 2]):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    if np.linalg.cond(A) > 1e8:  # parallel axes (a straight pass): the points ahead of the cameras
        return T[:, :3, 3].mean(axis=0) + T[:, :3, 2].mean(axis=0)
    return np.linalg.solve(A, b)


def _as_cloud(xyz: np.ndarray, rgb: np.ndarray):
    from ..scene.gaussians import GaussianCloud, rgb_to_sh_dc

    n = len(xyz)
    return GaussianCloud(xyz, rgb_to_sh_dc(rgb)[:, None, :], np.full(n, 4.0), np.full((n, 3), -6.0),
                         np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))


def _up(model: SparseModel, notes: list[str], details: dict) -> tuple[np.ndarray, object]:
    """(R_world_model, the ground plane or None), before scaling."""
    from ..scene.transform import fit_ground_plane, up_from_camera_up_vectors

    R_cam = up_from_camera_up_vectors(model.world_from_camera)
    up_cams = R_cam.T @ E_Z
    if len(model.xyz) >= 50:
        try:
            plane = fit_ground_plane(_as_cloud(model.xyz, model.rgb), min_opacity=0.0)
        except FlopeError as e:
            notes.append(f"no ground plane ({e}); up from the cameras")
            plane = None
        if plane is not None:
            n = plane.normal if plane.normal @ up_cams >= 0 else -plane.normal
            ang = float(angle_between_vectors_deg(n, up_cams))
            details["ground_plane"] = {"inlier_fraction": plane.inlier_fraction, "angle_to_camera_up_deg": ang}
            if ang <= PLANE_UP_AGREEMENT_DEG:
                if plane.normal @ up_cams < 0:
                    from ..scene.transform import GroundPlane

                    plane = GroundPlane(-plane.normal, -plane.offset, plane.inlier_fraction, plane.threshold)
                return rotmat_between_vectors(plane.normal, E_Z), plane
            notes.append(f"the dominant plane is {ang:.0f}° off the cameras' up (a wall?); up from the cameras")
    return R_cam, None


def align_model(model: SparseModel, capture: Capture, *, poses_given: bool, scale: float | None = None,
                marker_length_m: float | None = None, marker_dictionary: str = "DICT_4X4_50") -> Alignment:
    """The similarity taking ``model`` into flope's world (see the module docstring).
    ``poses_given``: the model's frame is that of the capture's poses (``--poses known``)."""
    notes: list[str] = []
    details: dict = {}
    metric_frame = poses_given and capture.poses_metric
    if metric_frame:
        R, s, scale_from, up_from, plane = np.eye(3), 1.0, "known poses", "known poses", None
    else:
        R, plane = _up(model, notes, details)
        up_from = "ground plane" if plane is not None else "camera up vectors"
        if scale is not None:
            if not (math.isfinite(scale) and scale > 0):
                raise FlopeError(f"--scale: must be a finite number > 0, got {scale}")
            s, scale_from = float(scale), "given"
        elif capture.depths is not None:
            s, info = scale_from_depth(model, capture.depths)
            scale_from = "depth"
            details["depth_scale"] = info
            if info["mad_rel"] > 0.1:
                notes.append(f"depth and sparse points disagree: the ratios spread {100 * info['mad_rel']:.0f} % "
                             "(are the depth frames aligned to the RGB frames, in metres?)")
        elif marker_length_m is not None:
            from ..scene.transform import scale_from_aruco

            frames = [capture.images[int(i)] for i in model.image_index]
            s = scale_from_aruco(frames, model.K, model.world_from_camera, marker_length_m, marker_dictionary)
            scale_from = "marker"
        else:
            raise FlopeError(f"{capture.source}: no metric scale: the capture has no depth and no metric poses; pass "
                             "--marker-size M (a printed ArUco marker of side M metres seen in the images) or "
                             "--scale S (metres per model unit)")
    M = similarity_matrix(R, s)
    cams = transform_poses(M, model.world_from_camera)
    pts = model.xyz @ M[:3, :3].T
    c = look_at_point(cams)
    dist = float(np.median(np.linalg.norm(cams[:, :3, 3] - c, axis=1)))
    radius = PLANT_RADIUS_OF_CAMERA_DISTANCE * float(np.median(np.linalg.norm((cams[:, :3, 3] - c)[:, :2], axis=1)))
    radius = max(radius, 0.2 * dist)
    near = np.linalg.norm((pts - c)[:, :2], axis=1) < radius
    if plane is not None:
        z0 = float(np.median(pts[np.abs(plane.signed_distance(model.xyz)) < plane.threshold] @ E_Z))
    elif metric_frame:
        z0 = 0.0
    else:
        z0 = float(np.percentile(pts[near, 2], 1)) if near.sum() >= 10 else float(np.min(cams[:, 2, 3]) - dist)
        notes.append("no ground plane: the lowest plant points put at z = 0")
    t = np.array([-c[0], -c[1], -z0]) if not metric_frame else np.zeros(3)
    world_from_model = M.copy()
    world_from_model[:3, 3] = t
    pts_w = pts + t
    c_w = c + t
    plant = near & (pts_w[:, 2] > GROUND_BAND_M) & (pts_w[:, 2] < c_w[2] + radius)
    if plant.sum() >= 10:
        lo, hi = np.percentile(pts_w[plant], 1, axis=0), np.percentile(pts_w[plant], 99, axis=0)
        lo[2] = min(lo[2], 0.0)
    else:
        lo, hi = c_w - radius, c_w + radius
        notes.append("few points near the cameras' look-at point: the plant region is a cube around it")
    return Alignment(world_from_model, scale_from, up_from, [lo.tolist(), hi.tolist()], c_w, dist, notes, details)


def truth_report(world_from_camera: np.ndarray, true_world_from_camera: np.ndarray) -> dict:
    """Camera pose errors of the reconstruction against true poses (same frames, both metric
    and z up): after the best similarity (the SfM trajectory's shape), and after the best rigid
    transform (shape and metric scale together); ``scale_error`` = |s - 1| of that similarity,
    ``up_error_deg`` the angle between the two z axes (gravity); ``truth_from_world`` that
    similarity (4×4, the reconstruction's world -> the true poses' frame)."""
    sim = pose_errors_after_alignment(world_from_camera, true_world_from_camera, with_scale=True)
    rig = pose_errors_after_alignment(world_from_camera, true_world_from_camera, with_scale=False)

    def stats(e: dict) -> dict:
        r, t = e["rotation_deg"], 1000.0 * e["translation_m"]
        return {"rotation_deg": {"median": float(np.median(r)), "mean": float(np.mean(r)), "max": float(np.max(r))},
                "translation_mm": {"median": float(np.median(t)), "mean": float(np.mean(t)), "max": float(np.max(t))}}

    return {"cameras": int(len(world_from_camera)), "after_similarity": stats(sim), "after_rigid": stats(rig),
            "scale_error": abs(sim["scale"] - 1.0), "scale_truth_over_estimate": sim["scale"],
            "up_error_deg": sim["up_deg"], "truth_from_world": np.asarray(sim["true_from_est"]).tolist()}
