"""What ``flope reconstruct`` reads: a capture, as a :class:`Capture` of RGB frames with what is
known about them (intrinsics, z-depth, camera poses).

Accepted (:func:`load_capture` tells them apart):

- a flope BOP dataset (``flope render``): RGB-D, intrinsics and metric, z-up poses;
- a folder of RGB-D frames or a ROS bag (:func:`flope.sources.open_source`: the FloPE
  recording layout, TUM RGB-D, bags), with their poses when the source has them;
- a nerfstudio ``transforms.json`` (or the folder holding one): images, intrinsics, poses in
  the file's own frame and scale;
- a COLMAP model folder (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``, read
  with pycolmap) and its images (``images/`` beside or above it, or ``images=``);
- a video file (frames picked by sharpness and spacing, :func:`select_video_frames`);
- a folder of images (``.png``, ``.jpg``), in natural name order.

Optional ``intrinsics`` (a file, a TUM camera name or a 3×3 matrix,
:func:`flope.sources.intrinsics.as_intrinsics`) and ``poses`` (a file that
:func:`flope.scene.transform.read_camera_poses` reads, one pose per image in order) add what a
folder of images or a video lacks. Images are RGB uint8 (docs/conventions.md), depth is z-depth
in metres (0 = none), poses are ``world_from_camera`` with OpenCV axes.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FlopeError, FlopeWarning, FormatError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
COLMAP_FILES = ("cameras", "images", "points3D")
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
MAX_FRAMES = 2000


@dataclass
class Capture:
    """Frames of one capture. ``K`` (N, 3, 3) is None when the intrinsics are unknown (SfM
    estimates them). ``depths``: z-depth per frame or None. ``world_from_camera`` (N, 4, 4):
    known poses or None; ``poses_metric`` says whether they are in metres with world z up (a
    flope dataset, an RGB-D source with poses) rather than in an arbitrary frame (nerfstudio,
    COLMAP, a poses file). ``points_xyz``/``points_rgb``: a sparse cloud that came with the
    capture (COLMAP), in the poses' frame."""

    source: Path
    kind: str
    names: list[str]
    images: list[np.ndarray]
    K: np.ndarray | None = None
    depths: list[np.ndarray] | None = None
    world_from_camera: np.ndarray | None = None
    poses_metric: bool = False
    points_xyz: np.ndarray | None = None
    points_rgb: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.images)

    @property
    def size_wh(self) -> tuple[int, int]:
        return int(self.images[0].shape[1]), int(self.images[0].shape[0])

    def summary(self) -> dict:
        w, h = self.size_wh
        return {"source": str(self.source), "kind": self.kind, "frames": len(self), "width": w, "height": h,
                "intrinsics": self.K is not None, "depth": self.depths is not None,
                "poses": None if self.world_from_camera is None else ("metric" if self.poses_metric else "arbitrary frame"),
                "notes": list(self.notes)}


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def read_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file; a FormatError naming it when it does not decode."""
    import cv2

    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as e:
        raise FormatError(path, "<file>", f"cannot read: {e.strerror or e}") from None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise FormatError(path, "<image>", "not a decodable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- video
def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a grey image (higher = sharper)."""
    import cv2

    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def _median_motion_px(a: np.ndarray, b: np.ndarray) -> float:
    """Median displacement (px) of corners tracked from grey image ``a`` to ``b`` (LK flow)."""
    import cv2

    pts = cv2.goodFeaturesToTrack(a, 300, 0.01, 7)
    if pts is None or len(pts) < 8:
        return float("inf")
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None)
    ok = st.reshape(-1) == 1
    if ok.sum() < 8:
        return float("inf")
    return float(np.median(np.linalg.norm((nxt - pts).reshape(-1, 2)[ok], axis=1)))


def select_video_frames(path: str | Path, max_frames: int = 150, min_motion_frac: float = 0.02,
                        analysis_width: int = 320) -> tuple[list[np.ndarray], list[int]]:
    """Frames of a video for SfM: the video is cut into ``max_frames`` equal spans of time and
    the sharpest frame of each span (variance of the Laplacian) is a candidate; a candidate is
    dropped when the image moved less than ``min_motion_frac`` of the image width since the
    last kept frame (median optical flow of tracked corners: too little baseline). Returns the
    RGB frames and their indices in the video. An unreadable or empty video is a FlopeError."""
    import cv2

    path = Path(path)
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise FlopeError(f"{path}: not a video OpenCV can decode; convert it (e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) "
                         "or extract its frames into a folder of images")
    n_hint = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    scores, small = [], []
    i = 0
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            s = analysis_width / bgr.shape[1]
            g = cv2.cvtColor(cv2.resize(bgr, None, fx=s, fy=s, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
            scores.append(sharpness(g))
            small.append(g)
            i += 1
    finally:
        cap.release()
    if not scores:
        raise FlopeError(f"{path}: no frame could be decoded (OpenCV reported {n_hint} frames); re-encode the video "
                         "(e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) or pass a folder of images")
    bounds = np.linspace(0, len(scores), min(max_frames, len(scores)) + 1).round().astype(int)
    cands = [int(a + np.argmax(scores[a:b])) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    keep = [cands[0]]
    for c in cands[1:]:
        if _median_motion_px(small[keep[-1]], small[c]) >= min_motion_frac * analysis_width:
            keep.append(c)
    want = set(keep)
    frames: list[np.ndarray] = []
    cap = cv2.VideoCapture(str(path))
    try:
        j = 0
        while len(frames) < len(keep):
            ok, bgr = cap.read()
            if not ok:
                break
            if j in want:
                frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            j += 1
    finally:
        cap.release()
    return frames, keep[:len(frames)]


# ----------------------------------------------------------------------------- readers
def _from_bop(path: Path) -> Capture:
    from ..dataset.bop import BopDataset

    ds = BopDataset(path)
    names, images, Ks, depths, poses = [], [], [], [], []
    for v in ds:
        names.append(f"{v.im_id:06d}.png")
        images.append(v.rgb)
        Ks.append(v.K)
        depths.append(v.depth_m.astype(np.float32))
        poses.append(v.world_from_camera)
    if not images:
        raise FormatError(path, "scene_camera.json", "the dataset has no views")
    return Capture(path, "bop", names, images, np.array(Ks), depths, np.array(poses), poses_metric=True)


def _from_source(path: Path, **options) -> Capture:
    from ..sources import open_source

    names, images, Ks, depths, poses = [], [], [], [], []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        src = open_source(path, **options)
        try:
            for fr in src:
                names.append(f"{len(names):06d}.png")
                images.append(fr.rgb)
                Ks.append(fr.K)
                depths.append(fr.depth_m)
                poses.append(fr.world_from_camera)
                if len(images) >= MAX_FRAMES:
                    break
        finally:
            src.close()
    for w in caught:
        warnings.warn(str(w.message), FlopeWarning, stacklevel=3)
    if not images:
        raise FlopeError(f"{path}: the source yielded no frames")
    cap = Capture(path, "frames", names, images, np.array(Ks))
    if all(d is not None for d in depths):
        cap.depths = depths
    if all(p is not None for p in poses):
        cap.world_from_camera, cap.poses_metric = np.array(poses), True
    elif any(p is not None for p in poses):
        cap.notes.append(f"{sum(p is None for p in poses)} of {len(poses)} frames have no pose: poses ignored")
    return cap


def _intrinsics_of(path: Path, d: dict, where: str, w: int, h: int) -> np.ndarray:
    def num(key):
        v = d.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise FormatError(path, f"{where}{key}", "missing or not a finite number")
        return float(v)

    fx = num("fl_x")
    fy = num("fl_y") if "fl_y" in d else fx
    cx = num("cx") if "cx" in d else (w - 1) / 2
    cy = num("cy") if "cy" in d else (h - 1) / 2
    if fx <= 0 or fy <= 0:
        raise FormatError(path, f"{where}fl_x", "focal lengths must be > 0")
    if any(abs(float(d.get(k, 0.0) or 0.0)) > 1e-6 for k in ("k1", "k2", "k3", "p1", "p2")):
        raise FlopeError(f"{path}: {where}k1..p2: the images are distorted; undistort them first "
                         "(ns-process-data or colmap image_undistorter)")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _from_transforms(path: Path) -> Capture:
    from ..io_utils import read_json
    from ..scene.transform import read_camera_poses

    obj = read_json(path, max_bytes=64 << 20)
    poses = read_camera_poses(path)
    names, images, Ks = [], [], []
    for i, fr in enumerate(obj["frames"]):
        fp = fr.get("file_path") if isinstance(fr, dict) else None
        if not isinstance(fp, str) or not fp:
            raise FormatError(path, f"frames[{i}].file_path", "missing or not a string")
        img_path = (path.parent / fp).resolve()
        if not img_path.suffix and not img_path.exists():
            img_path = next((img_path.with_suffix(s) for s in IMAGE_SUFFIXES if img_path.with_suffix(s).exists()), img_path)
        if not img_path.is_file():
            raise FormatError(path, f"frames[{i}].file_path", f"{fp!r}: no such image")
        img = read_image_rgb(img_path)
        h, w = img.shape[:2]
        src = fr if "fl_x" in fr else obj
        Ks.append(_intrinsics_of(path, src, f"frames[{i}]." if src is fr else "", w, h))
        names.append(f"{i:06d}{img_path.suffix.lower()}")
        images.append(img)
    return Capture(path, "transforms", names, images, np.array(Ks), world_from_camera=poses, poses_metric=False)


def is_colmap_model(folder: Path) -> bool:
    return all(any((folder / f"{n}{s}").is_file() for s in (".bin", ".txt")) for n in COLMAP_FILES)


def _find_colmap_images(model: Path, images: Path | None) -> Path:
    if images is not None:
        return Path(images)
    for up in (model, *list(model.parents)[:3]):
        if (up / "images").is_dir():
            return up / "images"
    raise FlopeError(f"{model}: no images/ folder beside or above the COLMAP model; pass --images FOLDER")


def _from_colmap(model: Path, images_dir: Path | None = None) -> Capture:
    from .sfm import _pycolmap

    pycolmap = _pycolmap()
    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as e:  # pycolmap raises its own RuntimeError/ValueError for a bad model
        raise FormatError(model, "<model>", f"pycolmap cannot read it: {str(e).splitlines()[0][:200]}") from None
    img_dir = _find_colmap_images(model, images_dir)
    names, imgs, Ks, poses = [], [], [], []
    for iid in sorted(rec.reg_image_ids()):
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        if cam.model.name not in PINHOLE_MODELS:
            raise FlopeError(f"{model}: camera {im.camera_id}: model {cam.model.name} has distortion; undistort the "
                             "images first (colmap image_undistorter) and pass the undistorted model")
        p = img_dir / im.name
        if not p.is_file():
            raise FormatError(model, f"image {iid}", f"{im.name!r}: no such file in {img_dir}")
        imgs.append(read_image_rgb(p))
        names.append(f"{len(names):06d}{p.suffix.lower()}")
        Ks.append(np.asarray(cam.calibration_matrix(), np.float64))
        T = np.eye(4)
        T[:3, :4] = np.asarray(im.cam_from_world().matrix(), np.float64)
        poses.append(np.linalg.inv(T))
    if not imgs:
        raise FormatError(model, "images", "no registered images")
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.float64).reshape(-1, 3) / 255.0
    return Capture(model, "colmap", names, imgs, np.array(Ks), world_from_camera=np.array(poses), poses_metric=False,
                   points_xyz=xyz, points_rgb=rgb)


def _from_images(folder: Path) -> Capture:
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                   key=lambda p: _natural_key(p.name))
    if not files:
        raise FlopeError(f"{folder}: no images (.png, .jpg) and no known capture layout (flope dataset, RGB-D "
                         "recording, transforms.json, COLMAP model)")
    images = [read_image_rgb(p) for p in files[:MAX_FRAMES]]
    cap = Capture(folder, "images", [f"{i:06d}.png" for i in range(len(images))], images)
    if len(files) > MAX_FRAMES:
        cap.notes.append(f"kept the first {MAX_FRAMES} of {len(files)} images")
    return cap


def _detect(path: Path, images: Path | None, video_frames: int, source_options: dict) -> Capture:
    from ..dataset.bop import is_flope_dataset
    from ..sources.bags import is_bag
    from ..sources.folders import detect_layout

    if not path.exists():
        raise FlopeError(f"{path}: does not exist (expected a capture: a folder of images, a video, a flope dataset, "
                         "an RGB-D folder or bag, a transforms.json or a COLMAP model)")
    if path.is_file():
        if path.suffix.lower() in VIDEO_SUFFIXES:
            frames, idx = select_video_frames(path, video_frames)
            cap = Capture(path, "video", [f"{i:06d}.png" for i in idx], frames)
            cap.notes.append(f"video: {len(frames)} frames picked by sharpness and spacing")
            return cap
        if path.suffix.lower() == ".json":
            return _from_transforms(path)
        if is_bag(path):
            return _from_source(path, **source_options)
        raise FlopeError(f"{path}: not a capture: expected a video ({', '.join(VIDEO_SUFFIXES)}), a transforms.json, "
                         "a ROS bag or a folder")
    if is_flope_dataset(path):
        return _from_bop(path)
    if (path / "transforms.json").is_file():
        return _from_transforms(path / "transforms.json")
    for model in (path, path / "sparse" / "0", path / "sparse"):
        if model.is_dir() and is_colmap_model(model):
            return _from_colmap(model, images)
    if is_bag(path):
        return _from_source(path, **source_options)
    try:
        detect_layout(path)
    except FormatError:
        return _from_images(path)
    return _from_source(path, **source_options)


def load_capture(path: str | Path, *, intrinsics=None, poses: str | Path | None = None, images: str | Path | None = None,
                 video_frames: int = 150, **source_options) -> Capture:
    """Read a capture (see the module docstring). ``intrinsics`` override or supply K (all
    frames); ``poses`` supply poses in an arbitrary frame for a folder of images or a video;
    ``images`` is the image folder of a COLMAP model; ``source_options`` go to
    :func:`flope.sources.open_source` (``depth_scale``, ``layout``, topics, ...)."""
    path = Path(path)
    opts = {k: v for k, v in source_options.items() if v is not None}
    cap = _detect(path, None if images is None else Path(images), video_frames, opts)
    if intrinsics is not None:
        from ..sources.intrinsics import as_intrinsics

        from ..sources.base import BadFrame

        intr = as_intrinsics(intrinsics, "--intrinsics")
        w, h = cap.size_wh
        try:
            intr.check_size(w, h)
        except BadFrame as e:
            raise FlopeError(f"--intrinsics: {e.problem}") from None
        cap.K = np.repeat(np.asarray(intr.K, np.float64)[None], len(cap), axis=0)
    if poses is not None:
        from ..scene.transform import read_camera_poses

        if cap.world_from_camera is not None:
            raise FlopeError(f"--poses: {path} already holds camera poses ({cap.kind}); leave --poses out")
        T = read_camera_poses(poses)
        if len(T) != len(cap):
            raise FormatError(poses, "<root>", f"{len(T)} poses for {len(cap)} images; give one pose per image, in order")
        cap.world_from_camera, cap.poses_metric = T, False
    sizes = {im.shape[:2] for im in cap.images}
    if len(sizes) > 1:
        raise FlopeError(f"{path}: images of {len(sizes)} sizes ({sorted(sizes)[:3]}); a capture needs one camera size")
    return cap
