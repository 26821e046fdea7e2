"""Camera poses and a sparse point cloud from a capture, with pycolmap on the CPU.

:func:`run_sfm`: SIFT features, exhaustive or sequential matching, incremental mapping (poses
unknown; the result lives in an arbitrary frame and scale). :func:`triangulate_known`: the same
features and matches, points triangulated with the capture's poses held fixed.
:func:`sparse_from_capture_points`: a COLMAP model's own points. Both return a
:class:`SparseModel`, saved as ``.npz`` (plain arrays, read back without pickle).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..errors import FlopeError
from ..io_utils import atomic_path
from .inputs import Capture

MIN_REGISTERED = 3
EXHAUSTIVE_MAX_IMAGES = 80  # "auto" matching: exhaustive up to this many images, sequential above


@dataclass
class SparseModel:
    """Registered frames (``image_index`` into the capture's frames), their ``world_from_camera``
    (R, 4, 4) and ``K`` (R, 3, 3) in the model's frame, and the points: ``xyz`` (P, 3), ``rgb``
    (P, 3) in [0, 1], reprojection ``error_px`` (P,), and the observations ``obs_point`` /
    ``obs_image`` (which point is seen in which capture frame)."""

    image_index: np.ndarray
    world_from_camera: np.ndarray
    K: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error_px: np.ndarray
    obs_point: np.ndarray
    obs_image: np.ndarray

    def save(self, path: Path) -> Path:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **{fl.name: getattr(self, fl.name) for fl in fields(self)})
        return path

    @classmethod
    def load(cls, path: Path) -> "SparseModel":
        with np.load(path, allow_pickle=False) as z:
            return cls(**{fl.name: z[fl.name] for fl in fields(cls)})

    def summary(self) -> dict:
        return {"registered": int(len(self.image_index)), "points": int(len(self.xyz)),
                "mean_reprojection_px": float(np.mean(self.error_px)) if len(self.error_px) else None,
                "mean_track_length": float(len(self.obs_point) / max(1, len(self.xyz)))}


def _pycolmap():
    """pycolmap, its log cut to warnings and errors; missing: a one-line error naming the extra."""
    from .._optional import MissingDependencyError

    try:
        import pycolmap
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] != "pycolmap":
            raise
        raise MissingDependencyError("pycolmap", "reconstruct") from e
    pycolmap.logging.minloglevel = 2
    return pycolmap


def write_images(capture: Capture, folder: Path) -> Path:
    """The capture's frames as PNG files named ``capture.names`` (kept when already there)."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for name, img in zip(capture.names, capture.images):
        p = folder / Path(name).with_suffix(".png").name
        if not p.is_file():
            with atomic_path(p) as tmp:
                if not cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                    raise FlopeError(f"{p}: cannot write the image")
    return folder


def _image_names(capture: Capture) -> list[str]:
    return [Path(n).with_suffix(".png").name for n in capture.names]


def _features(capture: Capture, work: Path, matching: str, threads: int) -> tuple[Path, Path]:
    """Extract and match SIFT features of the capture into ``work/database.db``."""
    pc = _pycolmap()
    img_dir = write_images(capture, work / "images")
    db = work / "database.db"
    if db.exists():
        db.unlink()
    ro = pc.ImageReaderOptions()
    K = capture.K
    same_K = K is not None and np.allclose(K, K[0], atol=1e-9)
    if same_K:
        ro.camera_model = "PINHOLE"
        ro.camera_params = ",".join(f"{v:.10g}" for v in (K[0, 0, 0], K[0, 1, 1], K[0, 0, 2], K[0, 1, 2]))
    else:
        ro.camera_model = "PINHOLE" if K is not None else "SIMPLE_PINHOLE"
    mode = pc.CameraMode.SINGLE if (K is None or same_K) else pc.CameraMode.PER_IMAGE
    eo = pc.FeatureExtractionOptions()
    eo.num_threads = threads
    pc.extract_features(db, img_dir, image_names=_image_names(capture), camera_mode=mode, reader_options=ro,
                        extraction_options=eo, device=pc.Device.cpu)
    if K is not None and not same_K:  # one camera per image: write each image's K
        database = pc.Database.open(db)
        try:
            by_name = {n: i for i, n in enumerate(_image_names(capture))}
            for im in database.read_all_images():
                k = K[by_name[im.name]]
                cam = database.read_camera(im.camera_id)
                cam.params = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
                database.update_camera(cam)
        finally:
            database.close()
    mo = pc.FeatureMatchingOptions()
    mo.num_threads = threads
    if matching == "auto":
        matching = "exhaustive" if len(capture) <= EXHAUSTIVE_MAX_IMAGES else "sequential"
    if matching == "exhaustive":
        pc.match_exhaustive(db, matching_options=mo, device=pc.Device.cpu)
    elif matching == "sequential":
        po = pc.SequentialPairingOptions()
        po.overlap = 12
        po.quadratic_overlap = True
        pc.match_sequential(db, matching_options=mo, pairing_options=po, device=pc.Device.cpu)
    else:
        raise FlopeError(f"--matching: expected auto, exhaustive or sequential, got {matching!r}")
    return db, img_dir


def _to_model(rec, capture: Capture) -> SparseModel:
    by_name = {n: i for i, n in enumerate(_image_names(capture))}
    iids = sorted(rec.reg_image_ids())
    idx, poses, Ks = [], [], []
    index_of_iid = {}
    for iid in iids:
        im = rec.images[iid]
        T = np.eye(4)
        T[:3, :4] = np.asarray(im.cam_from_world().matrix(), np.float64)
        index_of_iid[iid] = by_name[im.name]
        idx.append(by_name[im.name])
        poses.append(np.linalg.inv(T))
        Ks.append(np.asarray(rec.cameras[im.camera_id].calibration_matrix(), np.float64))
    xyz, rgb, err, op, oi = [], [], [], [], []
    for j, p in enumerate(rec.points3D.values()):
        xyz.append(p.xyz)
        rgb.append(p.color)
        err.append(p.error)
        for el in p.track.elements:
            if el.image_id in index_of_iid:
                op.append(j)
                oi.append(index_of_iid[el.image_id])
    order = np.argsort(idx)
    return SparseModel(np.asarray(idx, np.int64)[order], np.asarray(poses).reshape(-1, 4, 4)[order],
                       np.asarray(Ks).reshape(-1, 3, 3)[order], np.asarray(xyz, np.float64).reshape(-1, 3),
                       np.asarray(rgb, np.float64).reshape(-1, 3) / 255.0, np.asarray(err, np.float64),
                       np.asarray(op, np.int64), np.asarray(oi, np.int64))


def _check_registered(model: SparseModel, capture: Capture, what: str) -> list[str]:
    n = len(model.image_index)
    if n < MIN_REGISTERED:
        raise FlopeError(f"{capture.source}: {what} registered only {n} of {len(capture)} images (needs "
                         f"{MIN_REGISTERED}): the views share too few features; capture more overlapping, "
                         "sharper views of a textured scene (or give known poses: --poses known)")
    notes = []
    if n < len(capture):
        missing = sorted(set(range(len(capture))) - set(model.image_index.tolist()))
        notes.append(f"{len(capture) - n} of {len(capture)} images did not register (frames {missing[:12]}"
                     f"{' ...' if len(missing) > 12 else ''}); they are left out")
    return notes


def run_sfm(capture: Capture, work: Path, matching: str = "auto", threads: int = 2, seed: int = 0) -> tuple[SparseModel, list[str]]:
    """Incremental SfM on the capture's frames in ``work`` (images, database, model). With the
    capture's K they are held fixed, else one focal length is estimated for all frames. The
    largest model is kept; fewer than 3 registered frames is a FlopeError."""
    pc = _pycolmap()
    if len(capture) < MIN_REGISTERED:
        raise FlopeError(f"{capture.source}: {len(capture)} images are too few for SfM (needs at least "
                         f"{MIN_REGISTERED}, better 20+ overlapping views)")
    pc.set_random_seed(seed)
    db, img_dir = _features(capture, work, matching, threads)
    opts = pc.IncrementalPipelineOptions()
    opts.num_threads = threads
    opts.random_seed = seed
    known = capture.K is not None
    opts.ba_refine_focal_length = not known
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    out = work / "colmap"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    recs = pc.incremental_mapping(db, img_dir, out, options=opts)
    if not recs:
        raise FlopeError(f"{capture.source}: SfM found no initial image pair among {len(capture)} images: the views "
                         "share too few features; capture overlapping, sharper views of a textured scene")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    model = _to_model(rec, capture)
    notes = _check_registered(model, capture, "SfM")
    if len(recs) > 1:
        notes.append(f"SfM split the capture into {len(recs)} models; kept the largest")
    return model, notes


def triangulate_known(capture: Capture, work: Path, matching: str = "auto", threads: int = 2) -> tuple[SparseModel, list[str]]:
    """Sparse points triangulated with the capture's poses and K held fixed (pycolmap)."""
    pc = _pycolmap()
    if capture.world_from_camera is None or capture.K is None:
        raise FlopeError(f"{capture.source}: triangulating with known poses needs poses and intrinsics; "
                         "use --poses sfm or pass --intrinsics")
    db, img_dir = _features(capture, work, matching, threads)
    database = pc.Database.open(db)
    try:
        cams, ims = database.read_all_cameras(), database.read_all_images()
    finally:
        database.close()
    by_name = {n: i for i, n in enumerate(_image_names(capture))}
    rec = pc.Reconstruction()
    for c in cams:
        rec.add_camera_with_trivial_rig(c)
    for im in ims:
        T = np.linalg.inv(capture.world_from_camera[by_name[im.name]])
        rec.add_image_with_trivial_frame(pc.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                                         pc.Rigid3d(T[:3, :4]))
    out = work / "colmap"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    rec = pc.triangulate_points(rec, db, img_dir, out)
    model = _to_model(rec, capture)
    if len(model.xyz) == 0:
        raise FlopeError(f"{capture.source}: no point could be triangulated with the given poses: are they the poses "
                         "of these images (world_from_camera, OpenCV axes)?")
    return model, []


def sparse_from_capture_points(capture: Capture) -> SparseModel:
    """The sparse model a COLMAP capture came with (all its frames registered, no observations)."""
    n = len(capture)
    return SparseModel(np.arange(n), capture.world_from_camera.copy(), capture.K.copy(), capture.points_xyz.copy(),
                       capture.points_rgb.copy(), np.zeros(len(capture.points_xyz)), np.zeros(0, np.int64),
                       np.zeros(0, np.int64))
