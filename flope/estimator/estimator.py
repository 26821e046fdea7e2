"""The flower pose estimator P(I, D): detect, crop, orient, uplift, to the world.

    from flope.estimator import Estimator
    est = Estimator.default(detector)              # committed PoseNet pair, ONNX Runtime
    result = est(rgb, depth_m, K, world_from_camera)
    for m in result.measurements: m.position_world, m.R_world_flower, m.depth_valid, m.cov_position_world
    flower_map.update(result.measurements, t, camera, world_from_camera)   # no conversion needed

Per detected flower (one :class:`FlowerMeasurement` each):

1. **detect** — any ``detector(rgb)`` returning boxes (pixel-edge x1 y1 x2 y2), scores, 2D centres
   and (N, H, W) bool masks at the image's resolution (:class:`flope.detect.Detections`, the
   student :class:`flope.detect.FlowerDetector`), or detections passed in (the exact teacher).
2. **crop** — a rectified crop per flower (:mod:`flope.pose.crops`), background masked black,
   all crops of the frame in one batch.
3. **orient** — PoseNet (:class:`flope.pose.infer.Orienter`, torch or ONNX Runtime) gives
   ``R_crop_flower`` and the 2D centre's offset in the crop; ``R_camera_flower =
   R_camera_crop R_crop_flower``. The centre used for the uplift is the network's refined
   centre (``center_source="net"``) or the detector's (``"detector"``, default: as good, see Table I).
4. **uplift** — the robust depth of the mask near the centre (:func:`flope.pose.uplift.mask_depth`,
   z-depth unless ``depth.convention == "ray"``) lifts the centre to ``x_camera``; with too few
   valid depth pixels the depth is flagged invalid and the position falls back to the
   apparent size of the flower (``flower_radius_m`` prior), clipped to the range of the depth
   just around the mask (``ring_fallback_px``), with a large covariance.
   Finally ``world_from_camera`` maps pose and covariance to the world.
5. **depth refinement of the orientation** (``orientation="depth+net"``, default): the flower
   frame's z is the petal plane's normal (docs/conventions.md), which the depth measures: a PCA
   plane through the mask's valid depth points (:func:`flope.pose.uplift.fit_petal_plane`)
   gives the facing *axis*; its *sign* (front or back) comes from the cup of the petals (their
   tips lean toward the facing side) when that is measurable, else from PoseNet. When the
   fit is ill-conditioned or the depth invalid, PoseNet's rotation is used alone. The network's
   own estimate is kept in ``R_camera_flower_net``.

Uncertainty (for the filter): ``position_cov_camera`` propagates a pixel error of the centre
(``sigma_center_px``) and a depth error ``sqrt(σ_D405(z)² + σ_b²)``, σ_b = ``sigma_depth_bias_m`` +
``sigma_depth_bias_oblique_m`` · (1 − |cos θ|) for a view ray at θ from the facing (σ_D405 from
:class:`flope.views.DepthSensorConfig`); a partly hidden flower adds ``partial_sigma_m`` across the
ray (by its visible share); size-based positions get ``size_rel_sigma`` × z in depth. The range
bias of views from behind (``range_bias``) is stated, not applied: the map corrects it on its
track's side.
``rot_sigma_deg``: a per-flower facing-direction error scale, the model's calibrated median
validation error (from its JSON), scaled up for small masks (fewer pixels, less detail).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from ..detect.types import detection_arrays
from ..geometry.camera import REF_WIDTH_PX
from ..geometry.rotations import project_to_so3, rotmat_between_vectors
from ..pose.crops import crop_point_to_image, extract_crops
from ..pose.infer import DEFAULT_MODELS, Orienter, load_orienter
from ..pose.uplift import (DepthConfig, box_window, camera_to_world, fit_petal_plane, fit_rim_circle, mask_depth,
                           pixel_rays, point_covariance, ring_depth_range, uplift)
from ..refine.measurement import RangeBiasModel
from ..views.depth_sensor import DepthSensorConfig


@dataclass
class FlowerMeasurement:
    """One detected flower in one frame (metres; OpenCV camera frame; world z up).

    It is a :class:`flope.refine.measurement.MeasurementLike`: :class:`flope.refine.FlowerMap`
    takes it as it is (``position_world``, ``R_world_flower``, ``cov_position_world``,
    ``rot_sigma_rad``, ``depth_valid``, ``score``, ``center_px``, and ``camera_position_world``,
    ``area_px``, ``facing_from_depth``, ``range_bias``, ``sim_truth_id``).
    """

    box_xyxy: np.ndarray
    score: float
    center_px: np.ndarray           # the centre used for the uplift
    center_px_detector: np.ndarray
    mask: np.ndarray                # (H, W) bool
    R_camera_flower: np.ndarray
    x_camera_m: np.ndarray
    R_world_flower: np.ndarray
    position_world: np.ndarray      # (3,) flower centre in the world frame, metres
    depth_valid: bool
    depth_m: float                  # z-depth of the centre used (NaN when nothing usable)
    depth_source: str               # "center", "mask", "sparse" (depth image); "size" (apparent-size prior) or
    #                                 "ring" (that prior clipped to the depth around the mask): depth-invalid
    position_cov_camera: np.ndarray
    cov_position_world: np.ndarray  # (3, 3) m^2
    rot_sigma_deg: float            # 1-sigma facing-direction error per tangent axis, degrees
    R_camera_flower_net: np.ndarray | None = None  # PoseNet's own estimate (before the depth refinement)
    orientation_source: str = "net"                 # "net" or "depth+net" (petal-plane normal, sign from PoseNet)
    center_source: str = "detector"                 # "detector", "net" or "rim" (amodal outline circle)
    # share of a flower disc of EstimatorConfig.flower_radius_m the mask covers at this depth and
    # view angle (mask pixels over π (f r / z)² max(|cos θ|, 0.2)); NaN without a depth
    visible_fraction: float = float("nan")
    camera_position_world: np.ndarray | None = None  # (3,) the camera centre of this frame, metres
    range_bias: RangeBiasModel | None = None         # the estimator's range bias by view side (the map applies it)
    sim_truth_id: int = -1                           # ground-truth flower id for scoring only (-1: unknown)

    @property
    def rot_sigma_rad(self) -> float:
        return float(np.deg2rad(self.rot_sigma_deg))

    @property
    def area_px(self) -> float:
        """Visible pixels of the flower's mask."""
        return float(np.count_nonzero(self.mask))

    @property
    def facing_from_depth(self) -> bool:
        """The facing's axis came from the depth image (the petal plane), not PoseNet alone."""
        return self.orientation_source != "net"

    @property
    def facing_camera(self) -> np.ndarray:
        return self.R_camera_flower[:, 2]

    @property
    def facing_world(self) -> np.ndarray:
        return self.R_world_flower[:, 2]

    def world_from_flower(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_world_flower, self.position_world
        return T


@dataclass
class EstimatorResult:
    measurements: list[FlowerMeasurement]
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.measurements)


@dataclass
class EstimatorConfig:
    center_source: str = "detector"      # "detector" (mask core centre) or "net" (PoseNet's refined centre; measured no better)
    depth: DepthConfig = field(default_factory=DepthConfig)
    sensor: DepthSensorConfig = field(default_factory=DepthSensorConfig)
    # apparent-size prior when the depth is invalid: calibrate_flower_radius() on the default
    # plant's training render (median z·a/f of 1481 well-visible flowers; relative MAD 0.15)
    flower_radius_m: float = 0.0149
    size_rel_sigma: float = 0.2
    sigma_center_px: float = 3.0         # at 1280×720; scaled with image width
    # depth error beyond the sensor's: sigma_depth_bias_m + sigma_depth_bias_oblique_m·(1 − |cos θ|),
    # θ between the view ray and the facing. Measured on the training plant's validation render
    # (benchmarks/bench_depth_view_angle.py: 60 views, unhidden depth-valid flowers): views
    # within 30° of the facing 0.5-0.8 mm rms, oblique ones 4-6 mm (the ray meets stamens and
    # cupped petals first). The covariance the filter gets, so it trusts straight-on views most.
    sigma_depth_bias_m: float = 0.0006
    sigma_depth_bias_oblique_m: float = 0.006
    min_score: float = 0.0
    rot_sigma_deg: float | None = None   # None: from the model's validation metrics (median error)
    orientation: str = "depth+net"       # "net": PoseNet only; "depth+net": petal-plane normal from the depth
    plane_max_planarity: float = 0.2     # λ_min/λ_mid above this: the plane fit is not trusted
    # sqrt(λ_mid) of the depth points below this: not trusted (a small eroded mask keeps a few mm
    # of depth points; their axis is still good: training plant validation render, rotation
    # teacher / student path 11.51 / 17.87° at 2 mm, 11.34 / 17.53° at 1.5 mm, 11.26 / 17.77° at 1 mm)
    plane_min_extent_m: float = 0.0015
    # the plane is the RANSAC one with most depth points within plane_trim_m, refit on those
    # (fit_petal_plane): a detector mask that spills onto the leaf behind no longer tilts it.
    # Training plant validation render, student path (40 views): facing flips 36 -> 29 of 327,
    # depth-oriented facing error mean 24.4° -> 18.3°; the exact-mask path unchanged (14 -> 15)
    plane_trim_m: float = 0.003
    plane_rot_sigma_deg: float = 4.0     # facing error of the plane fit (default-plant val views: mean 3.8°)
    # in a view along the flower's facing (within origin_offset_max_deg: the servo's close
    # views) the centre pixels read the dome and stamens, this far behind the flower origin
    # (the pistil top): the depth-valid point is moved by it along the estimated facing.
    # Calibrated on close views of the training plant (88 views within 15° of the facing at
    # 7-10 cm, unhidden flowers: z error +1.36 mm without it, +0.07 mm with it); oblique views
    # read other surfaces and are left as they are (the offset made them worse)
    origin_offset_m: float = 0.0013
    origin_offset_max_deg: float = 30.0
    cup_min_m: float = 5e-5              # petal-cup strength (m) from which the depth decides front / back (tuned on default-plant val views)
    # amodal centre (flope.pose.uplift.fit_rim_circle): the centre of the circle through the
    # flower's own petal tips (outline pixels with no nearer occluder just outside), in the
    # petal plane, replaces the mask's centre when the fit holds and lies within the flower's
    # apparent radius of it. Training plant validation render (60 views, exact masks,
    # depth-valid flowers, px at 1280×720, hull centre -> rim centre, mean / median):
    # 30-50 % visible 9.4 / 10.0 -> 6.7 / 3.8; 50-70 % 5.6 / 3.9 -> 3.9 / 2.1; >= 90 % 3.9 / 1.5 -> 2.6 / 1.2
    center_rim: bool = True
    rim_min_span_deg: float = 120.0
    rim_min_tips: int = 4
    # range bias by view side (flope.refine.measurement.RangeBiasModel): how far the depth-valid
    # point falls short of the pistil top, toward the camera, against cos = facing · (flower ->
    # camera). Not applied here (the single shot's facing can be reversed); handed with each
    # measurement to the map, which corrects it on its track's voted side. Training plant
    # validation render (benchmarks/bench_depth_view_angle.py data/val_default2 --views 60, all
    # 452 depth-valid flowers; median shortfall per cos bin, bin medians as knots): from behind
    # 4.5 mm (cos -0.85), 7.7 (-0.53), 8.2 (-0.27), edge-on 8.0 (0.05); from the front 0.6 mm
    # (0.33), -0.5 (0.66), 0.2 (0.93), taken as 0 (the pistil offset above is the front's). None: no correction
    range_bias: RangeBiasModel | None = field(default_factory=lambda: RangeBiasModel(
        (-0.85, -0.53, -0.27, 0.05, 0.33), (0.0045, 0.0077, 0.0082, 0.0080, 0.0)))
    # a leaf that hides part of the flower moves its centre estimate toward the visible part
    # (the rim fit helps but cannot see tips that are hidden): the position covariance gets
    # this extra 1-sigma across the view ray, piecewise linear in the estimated visible share
    # (FlowerMeasurement.visible_fraction), 0 from the last knot on. Training plant validation
    # render (60 views, exact masks, depth-valid flowers; lateral rms by visible share, the
    # ~1 mm of well-visible flowers removed in quadrature): 0.07 -> 6.1 mm, 0.22 -> 5.1,
    # 0.37 -> 2.4, 0.52 -> 1.1, >= 0.7 -> 0. Without it the servo's close partial views
    # (sub-mm pixel sigma at 6 cm) pulled a blind finish's aim mm off. () : none
    partial_sigma_vis_knots: tuple = (0.07, 0.22, 0.37, 0.52, 0.7)
    partial_sigma_m: tuple = (0.0061, 0.0051, 0.0024, 0.0011, 0.0)
    # the depth's shape (petal plane -> facing, rim circle -> centre) is read only this near:
    # beyond the D405's ideal range the depth noise is a large part of a flower's size, so a far
    # flower keeps PoseNet's facing and the mask centre and uses the depth for its range only
    shape_max_depth_m: float = 0.5
    # a "sparse" depth (DepthConfig.min_pixels_sparse .. min_pixels valid pixels) gets this
    # extra depth sigma (see the calibration note in the README's Table I section)
    sparse_depth_sigma_m: float = 0.01
    # no depth pixel on the mask (a small, mostly hidden or far flower): the apparent-size
    # depth is clipped into [median, 90th percentile] of the valid depth within
    # ring_fallback_px around the mask (source "ring", still depth-invalid, size sigma): the
    # flower lies behind what hides it (the ring's median is mostly the occluder) and not far
    # behind the scene around it, while a sliver's apparent size makes it look far too far.
    # Training plant validation render (60 views, exact masks, all 50 depth-invalid flowers):
    # mean |z error| 51.9 cm (size alone) -> 12.6 cm at 16 px (4 px: 14.6, 8 px: 14.3; the
    # ring's median alone 16.5, its p90 alone 14.1). 0: size prior only
    ring_fallback_px: int = 16
    ring_fallback_min_pixels: int = 5


class Estimator:
    """P(I, D): see the module doc. ``detector``: ``rgb -> detections`` (may be None when
    detections are always passed to :meth:`estimate`)."""

    def __init__(self, orienter: Orienter, detector: Callable | None = None, config: EstimatorConfig = EstimatorConfig()):
        if config.orientation not in ("net", "depth+net"):
            raise ValueError(f"orientation must be 'net' or 'depth+net', got {config.orientation!r}")
        if config.center_source not in ("net", "detector"):
            raise ValueError(f"center_source must be 'net' or 'detector', got {config.center_source!r}")
        self.orienter, self.detector, self.config = orienter, detector, config
        rs = config.rot_sigma_deg
        if rs is None:
            val = (orienter.meta or {}).get("val", {}) or {}
            rs = float(val.get("rot_median_deg") or 15.0)
        self._rot_sigma = rs

    @classmethod
    def default(cls, detector: Callable | None = None, model=DEFAULT_MODELS, backend: str = "auto",
                threads: int | None = None, config: EstimatorConfig = EstimatorConfig()) -> "Estimator":
        """``model``: one PoseNet path, or several (an :class:`~flope.pose.infer.OrienterEnsemble`;
        default: the committed pair)."""
        return cls(load_orienter(model, backend=backend, threads=threads), detector, config)

    @classmethod
    def from_models(cls, models=None, detector=None, backend: str = "auto", threads: int | None = None,
                    config: EstimatorConfig = EstimatorConfig(), engine: str = "onnxruntime") -> "Estimator":
        """The estimator of a model folder (:class:`~flope.models.ModelFolder` or its path; None:
        the committed default): its PoseNet(s) and, unless ``detector`` is given (a callable,
        or ``False`` for none), its student detector with the folder's verifier and mask net.
        ``engine`` (:mod:`flope.runtime`): "onnxruntime", or "openvino" for every network (then
        ``backend`` is not used). The folder's ``estimator`` settings (chosen for its plant by
        ``flope fit``) are applied over ``config``."""
        from ..models import resolve_models
        from ..runtime import check_engine

        folder = resolve_models(models)
        ov = check_engine(engine) == "openvino"
        if detector is None:
            detector = folder.build_detector(backend="openvino" if ov else "onnx", threads=threads)
        return cls(load_orienter(folder.posenet_paths, backend="openvino" if ov else backend, threads=threads),
                   detector or None, folder.estimator_config(config))

    def __call__(self, rgb, depth_m, K, world_from_camera, detections=None) -> EstimatorResult:
        return self.estimate(rgb, depth_m, K, world_from_camera, detections)

    def estimate_stream(self, frames: Iterable[tuple], prefetch: int = 1,
                        detect_workers: int = 1) -> Iterator[EstimatorResult]:
        """P(I, D) over a stream of frames ``(rgb, depth_m, K, world_from_camera)``, results in
        frame order: the detector runs ``prefetch`` frame(s) ahead on worker thread(s) while this
        thread crops, orients and uplifts the previous frame, so on two cores the halves overlap
        (the detector's ONNX Runtime and OpenCV release the GIL). The same results as
        ``estimate`` frame by frame; only the detector runs on the workers.

        ``detect_workers`` = 1: one frame is detected at a time, so any detector works.
        ``detect_workers`` > 1: that many frames are detected at once (``prefetch`` is raised to
        at least that), which keeps both cores busy when the detector alone takes longer than the
        rest of a frame: more throughput, ``detect_workers`` frames more latency. It needs a
        detector that may be called from several threads at once (``detector.thread_safe``:
        :class:`flope.detect.FlowerDetector` on ONNX Runtime or PyTorch; not OpenVINO).
        ``timings_ms["detect"]`` is the wait for the detections (0 when they were ready);
        ``timings_ms["detector"]`` the detector's own time."""
        if self.detector is None:
            raise ValueError("estimate_stream needs a detector (Estimator(orienter, detector, ...))")
        if prefetch < 1:
            raise ValueError(f"prefetch must be >= 1, got {prefetch}")
        if detect_workers < 1:
            raise ValueError(f"detect_workers must be >= 1, got {detect_workers}")
        if detect_workers > 1 and not getattr(self.detector, "thread_safe", False):
            raise ValueError(f"detect_workers={detect_workers} calls the detector from several threads at once, but "
                             f"{type(self.detector).__name__} does not declare thread_safe = True (flope's "
                             "FlowerDetector does on ONNX Runtime and PyTorch); use detect_workers=1")
        prefetch = max(prefetch, detect_workers)
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        def timed_detect(rgb):
            t0 = time.perf_counter()
            d = self.detector(rgb)
            return d, (time.perf_counter() - t0) * 1e3

        it = iter(frames)
        with ThreadPoolExecutor(max_workers=detect_workers, thread_name_prefix="flope-detect") as pool:
            pending: deque = deque()

            def submit() -> None:
                f = next(it, None)
                if f is not None:
                    f = tuple(f)
                    if len(f) != 4:
                        raise ValueError(f"a frame is (rgb, depth_m, K, world_from_camera), got {len(f)} items")
                    pending.append((f, pool.submit(timed_detect, np.asarray(f[0]))))

            for _ in range(prefetch + 1):
                submit()
            while pending:
                f, fut = pending.popleft()
                submit()
                t0 = time.perf_counter()
                det, det_ms = fut.result()
                wait_ms = (time.perf_counter() - t0) * 1e3
                res = self.estimate(*f, detections=det)
                res.timings_ms["detect"] = wait_ms
                res.timings_ms["detector"] = det_ms
                yield res

    def estimate(self, rgb: np.ndarray, depth_m: np.ndarray | None, K: np.ndarray, world_from_camera: np.ndarray,
                 detections=None) -> EstimatorResult:
        """``rgb`` (H, W, 3) uint8 RGB; ``depth_m`` (H, W) float metres (0 = invalid; the depth
        convention is ``config.depth.convention``; None = no depth image: sizes only); ``K`` 3×3;
        ``world_from_camera`` 4×4. ``detections``: skip the detector and use these."""
        cfg = self.config
        t = {}
        t0 = time.perf_counter()
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb: expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        K = np.asarray(K, np.float64)
        T = np.asarray(world_from_camera, np.float64)
        if K.shape != (3, 3) or T.shape != (4, 4):
            raise ValueError(f"K must be 3×3 and world_from_camera 4×4, got {K.shape} and {T.shape}")
        if depth_m is not None and np.asarray(depth_m).shape != rgb.shape[:2]:
            raise ValueError(f"depth_m: shape {np.asarray(depth_m).shape} differs from the image's {rgb.shape[:2]}")
        if detections is None:
            if self.detector is None:
                raise ValueError("no detector configured: pass detections=")
            detections = self.detector(rgb)
        boxes, scores, centers_det, masks = detection_arrays(detections)
        keep = scores >= cfg.min_score
        if not keep.all():  # (indexing copies the full-resolution masks: only when needed)
            boxes, scores, centers_det, masks = boxes[keep], scores[keep], centers_det[keep], masks[keep]
        t1 = time.perf_counter()
        t["detect"] = (t1 - t0) * 1e3
        n = len(boxes)
        S = self.orienter.crop_size
        crops = extract_crops(rgb, masks, boxes, K, S, self.orienter.crop_margin)
        t2 = time.perf_counter()
        t["crop"] = (t2 - t1) * 1e3
        R_crop_flower, off = self.orienter.predict(crops.images) if n else (np.zeros((0, 3, 3)), np.zeros((0, 2)))
        R_cam = project_to_so3(crops.R_camera_crop @ R_crop_flower) if n else np.zeros((0, 3, 3))
        t3 = time.perf_counter()
        t["orient"] = (t3 - t2) * 1e3
        centers_net = crop_point_to_image(crops.H, (S - 1) / 2.0 + off * (S / 2.0)) if n else np.zeros((0, 2))
        use = centers_net if cfg.center_source == "net" else centers_det
        # a refined centre that left its box (a bad prediction) falls back to the detector's
        bad = ~np.all(np.isfinite(use), axis=1) | (use[:, 0] < boxes[:, 0] - 1) | (use[:, 0] > boxes[:, 2]) | \
            (use[:, 1] < boxes[:, 1] - 1) | (use[:, 1] > boxes[:, 3])
        use = np.where(bad[:, None], centers_det, use)
        h, w = rgb.shape[:2]
        px_scale = w / float(REF_WIDTH_PX)
        sigma_px = cfg.sigma_center_px * px_scale
        sensor = cfg.sensor.scaled_to(w)
        out = []
        for i in range(n):
            bx0, by0, bx1, by1 = box_window(boxes[i], h, w)
            m_roi = masks[i][by0:by1, bx0:bx1]
            c_src = cfg.center_source
            md = mask_depth(depth_m, masks[i], use[i], cfg.depth, boxes[i]) if depth_m is not None else None
            # the rim circle only within shape_max_depth_m (read off the mask's depth first: a far
            # flower's fit would be thrown away, and it is the costly step)
            if cfg.center_rim and md is not None and md.valid and md.depth_m <= cfg.shape_max_depth_m:
                rim = fit_rim_circle(depth_m, masks[i], K, cfg.depth, boxes[i], min_span_deg=cfg.rim_min_span_deg,
                                     min_tips=cfg.rim_min_tips, min_depth_points=15)
                if rim is not None and float(rim.center_camera_m[2]) <= cfg.shape_max_depth_m and \
                        np.hypot(*(rim.center_uv - use[i])) < \
                        K[0, 0] * rim.radius_m / float(rim.center_camera_m[2]):
                    use[i], c_src = rim.center_uv, "rim"
                    md = mask_depth(depth_m, masks[i], use[i], cfg.depth, boxes[i])
            if md is not None and md.valid:
                z = md.depth_m
                if cfg.depth.convention == "ray":
                    r = pixel_rays(use[i], K)
                    z = md.depth_m / float(np.linalg.norm(r))
                x_cam = uplift(use[i], z, K, "z")
                valid, src = True, md.source   # its depth sigma needs the facing: below
            else:
                z, src = self._depth_from_size(m_roi, K), "size"
                if depth_m is not None and cfg.ring_fallback_px > 0:
                    ring = ring_depth_range(depth_m, masks[i], boxes[i], K, cfg.ring_fallback_px, cfg.depth,
                                            cfg.ring_fallback_min_pixels)
                    if ring is not None:
                        z, src = float(np.clip(z, *ring)) if np.isfinite(z) else ring[0], "ring"
                x_cam = uplift(use[i], z, K, "z") if np.isfinite(z) else np.full(3, np.nan)
                sig_z = cfg.size_rel_sigma * z if np.isfinite(z) else np.inf
                valid = False
            npx = float(m_roi.sum())
            rot_sigma = self._rot_sigma * float(np.clip(np.sqrt(2000.0 * px_scale ** 2 / max(npx, 1.0)), 1.0, 3.0))
            R_c, o_src = R_cam[i], "net"
            if cfg.orientation == "depth+net" and depth_m is not None and valid and z <= cfg.shape_max_depth_m:
                pf = fit_petal_plane(depth_m, masks[i], K, cfg.depth, boxes[i], max_planarity=cfg.plane_max_planarity,
                                     trim_m=cfg.plane_trim_m, min_extent_m=cfg.plane_min_extent_m)
                if pf.valid:
                    z_net = R_cam[i][:, 2]
                    if pf.cup_m >= cfg.cup_min_m and pf.cup_sign != 0:
                        nrm = pf.cup_sign * pf.normal       # the cupped petals open toward the facing side
                    else:
                        nrm = pf.normal if float(pf.normal @ z_net) >= 0 else -pf.normal
                    R_c = rotmat_between_vectors(z_net, nrm) @ R_cam[i]
                    o_src, rot_sigma = "depth+net", cfg.plane_rot_sigma_deg
            if valid:
                ray = x_cam / max(float(np.linalg.norm(x_cam)), 1e-12)
                cos_view = float(-R_c[:, 2] @ ray)      # 1: the camera looks straight at the flower's front
                sig_z = float(np.hypot(sensor.sigma_m(z), depth_bias_sigma_m(cos_view, cfg)))
                if src == "sparse":
                    sig_z = float(np.hypot(sig_z, cfg.sparse_depth_sigma_m))
                if cfg.origin_offset_m and cos_view >= np.cos(np.radians(cfg.origin_offset_max_deg)):
                    x_cam = x_cam + cfg.origin_offset_m * R_c[:, 2]
            cov = point_covariance(use[i], z, K, sigma_px, sig_z) if np.isfinite(z) else np.full((3, 3), np.inf)
            vis = float("nan")
            if valid and np.isfinite(z) and z > 0:
                disc = np.pi * (0.5 * (K[0, 0] + K[1, 1]) * cfg.flower_radius_m / z) ** 2 * max(abs(cos_view), 0.2)
                vis = npx / disc
                if len(cfg.partial_sigma_m):
                    s_occ = float(np.interp(vis, cfg.partial_sigma_vis_knots, cfg.partial_sigma_m))
                    if s_occ > 0:
                        cov = cov + s_occ ** 2 * (np.eye(3) - np.outer(ray, ray))
            R_w = T[:3, :3] @ R_c
            out.append(FlowerMeasurement(
                box_xyxy=boxes[i], score=float(scores[i]), center_px=use[i], center_px_detector=centers_det[i],
                mask=masks[i], R_camera_flower=R_c, x_camera_m=x_cam, R_world_flower=R_w,
                position_world=camera_to_world(T, x_cam), depth_valid=valid, depth_m=float(z), depth_source=src,
                position_cov_camera=cov, cov_position_world=T[:3, :3] @ cov @ T[:3, :3].T, rot_sigma_deg=rot_sigma,
                R_camera_flower_net=R_cam[i], orientation_source=o_src, center_source=c_src, visible_fraction=vis,
                camera_position_world=T[:3, 3].copy(), range_bias=cfg.range_bias))
        t4 = time.perf_counter()
        t["uplift"] = (t4 - t3) * 1e3
        t["total"] = (t4 - t0) * 1e3
        return EstimatorResult(out, t)

    def _depth_from_size(self, mask: np.ndarray, K: np.ndarray) -> float:
        a = apparent_radius_px(mask)
        f = 0.5 * (K[0, 0] + K[1, 1])
        return float(f * self.config.flower_radius_m / a) if np.isfinite(a) else float("nan")


def depth_bias_sigma_m(cos_view: float, config: EstimatorConfig = EstimatorConfig()) -> float:
    """1-sigma depth error beyond the sensor's for a flower whose facing is at θ from the view
    ray (``cos_view`` = cos θ; the sign, front or back, does not matter): straight-on views read
    the pistil and petals, oblique ones the stamens and cupped petals in front of them."""
    return config.sigma_depth_bias_m + config.sigma_depth_bias_oblique_m * (1.0 - min(abs(float(cos_view)), 1.0))


def apparent_radius_px(mask: np.ndarray) -> float:
    """A flower's apparent radius from its mask: a disc of radius r images to an ellipse whose
    semi-major axis is ≈ f r / z, and a filled ellipse's semi-major axis is 2 sqrt(λ_max) of
    its pixel covariance. NaN for masks under 5 pixels."""
    ys, xs = np.nonzero(mask)
    if len(xs) < 5:
        return float("nan")
    c = np.cov(np.stack([xs, ys]).astype(np.float64))
    return float(2.0 * np.sqrt(max(np.linalg.eigvalsh(c).max(), 1e-6)))


def calibrate_flower_radius(dataset, min_visib_fract: float = 0.8, min_px: int = 60, max_views: int | None = None) -> dict:
    """The effective flower radius ``z · a_px / f`` (median over well-visible flowers of a BOP
    dataset) for :attr:`EstimatorConfig.flower_radius_m`, the apparent-size depth fallback."""
    if isinstance(dataset, (str, Path)):
        from ..dataset import BopDataset

        dataset = BopDataset(dataset)
    r = []
    n = len(dataset) if max_views is None else min(len(dataset), max_views)
    for i in range(n):
        v = dataset[i]
        f = 0.5 * (v.K[0, 0] + v.K[1, 1])
        for g in v.gts:
            if g.visib_fract >= min_visib_fract and g.px_count_visib >= min_px:
                a = apparent_radius_px(v.flower_id_map == g.flower_id)
                if np.isfinite(a):
                    r.append(g.t_camera_flower_m[2] * a / f)
    r = np.asarray(r)
    return {"n": int(len(r)), "radius_m": float(np.median(r)) if len(r) else None,
            "rel_spread": float(np.median(np.abs(r / np.median(r) - 1))) if len(r) else None}
