"""BOP-format RGB-D datasets of a plant scene, with every flower's pose in every view.

Layout (one BOP "scene" per rendered dataset; every flower is BOP object ``obj_id = 1`` and
carries its own ``flower_id``)::

    OUT/flope_dataset.json   flope's plan: format, parameters, seed, poses (for resume)
    OUT/camera.json          BOP camera: cx cy fx fy width height depth_scale
    OUT/models_info.json     {"1": {"diameter": mm, ...}}
    OUT/synth/000000/rgb/{im:06d}.jpg                 RGB, JPEG quality 95
    OUT/synth/000000/depth/{im:06d}.png               uint16 z-depth; mm = value × depth_scale
    OUT/synth/000000/mask_visib/{im:06d}_{gt:06d}.png visible mask of ground truth #gt (1-bit PNG)
    OUT/synth/000000/flower_id/{im:06d}.png           uint16 instance map: flower id + 1, 0 = none
    OUT/synth/000000/scene_camera.json   cam_K, depth_scale, cam_R_w2c, cam_t_w2c (mm)
    OUT/synth/000000/scene_gt.json       obj_id, flower_id, cam_R_m2c, cam_t_m2c (mm)
    OUT/synth/000000/scene_gt_info.json  bbox_obj, bbox_visib, px_count_all, px_count_visib, visib_fract

BOP conventions: rotations row-major 9-lists, translations in **millimetres**, bboxes
``[x, y, w, h]`` in pixels; ``cam_R_w2c, cam_t_w2c`` map world to camera (``camera_from_world``).
The model frame of a flower is its annotated flower frame (origin at its centre, z = facing).
The depth images are the simulated D405's z-depth; the clean rendered depth is not stored.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from ..errors import FlopeError, FormatError
from ..geometry.rotations import invert_rigid
from ..io_utils import atomic_path, read_bytes_capped, read_json, write_json_atomic
from ..views.depth_sensor import depth_from_uint16, depth_to_uint16

DATASET_FORMAT = "flope.bop/1"
SPLIT = "synth"
SCENE_ID = 0
OBJ_ID = 1


def scene_dir(root: Path) -> Path:
    return Path(root) / SPLIT / f"{SCENE_ID:06d}"


# ----------------------------------------------------------------------------- image I/O
def write_rgb_jpg(path: Path, rgb_u8: np.ndarray, quality: int = 95) -> None:
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb_u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise OSError(f"{path}: could not write JPEG")


def write_png(path: Path, img: np.ndarray, compression: int = 1, rle: bool = False, bilevel: bool = False) -> None:
    """Lossless PNG, atomically. ``rle``: zlib's run-length strategy, fast for id maps;
    ``bilevel``: a 1-bit PNG for a 0/255 mask (cv2 reads it back as 0/255, PIL as bool)."""
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img, _png_params(compression, rle=rle, bilevel=bilevel)):
            raise OSError(f"{path}: could not write PNG")


MAX_IMAGE_BYTES = 1 << 29   # 512 MiB: the largest image file read


def _decode(path: Path, flags: int) -> np.ndarray:
    """The image file at ``path`` decoded by cv2; only a regular file is read (a FIFO or a
    device is refused, never waited on), a file that does not decode is a FormatError."""
    data = read_bytes_capped(path, MAX_IMAGE_BYTES)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None:
        raise FormatError(path, "<image>", "not a readable image")
    return img


def _check_size(path: Path, img: np.ndarray, size_wh: tuple[int, int] | None) -> np.ndarray:
    if size_wh is not None and (img.shape[1], img.shape[0]) != tuple(size_wh):
        raise FormatError(path, "<image>", f"{img.shape[1]}x{img.shape[0]} px, expected the camera's "
                          f"{size_wh[0]}x{size_wh[1]}")
    return img


def read_rgb(path: Path, size_wh: tuple[int, int] | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3); ``size_wh``: the (width, height) it must have."""
    bgr = _check_size(path, _decode(path, cv2.IMREAD_COLOR), size_wh)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_png_u16(path: Path, size_wh: tuple[int, int] | None = None) -> np.ndarray:
    """A single-channel uint16 PNG; ``size_wh``: the (width, height) it must have."""
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise FormatError(path, "<image>", f"expected a single-channel uint16 PNG, got {img.dtype} {img.shape}")
    return _check_size(path, img, size_wh)


# ----------------------------------------------------------------------------- ground truth
def _bbox_xywh(mask: np.ndarray) -> list[int]:
    """Tight ``[x, y, w, h]`` of a boolean mask's True pixels; ``[-1, -1, 0, 0]`` when empty."""
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    return [-1, -1, 0, 0] if w == 0 else [int(x), int(y), int(w), int(h)]


def flower_disc_bbox(K: np.ndarray, R_camera_flower: np.ndarray, t_camera_flower_m: np.ndarray,
                     radius_m: float, width: int, height: int) -> list[int]:
    """BOP ``bbox_obj``: the box of the projected flower disc (radius ``radius_m`` in the
    flower's xy plane), clipped to the image; ``[-1, -1, 0, 0]`` when behind the camera."""
    a = np.linspace(0, 2 * np.pi, 33)[:-1]
    pts_f = np.stack([radius_m * np.cos(a), radius_m * np.sin(a), np.zeros_like(a)], 1)
    pts_f = np.vstack([pts_f, [[0, 0, 0]]])
    pc = pts_f @ R_camera_flower.T + t_camera_flower_m
    if np.any(pc[:, 2] <= 1e-4):
        return [-1, -1, 0, 0]
    uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    x0, y0 = np.clip(np.floor(uv.min(0)), 0, [width - 1, height - 1]).astype(int)
    x1, y1 = np.clip(np.ceil(uv.max(0)), 0, [width - 1, height - 1]).astype(int)
    if x1 <= x0 or y1 <= y0:
        return [-1, -1, 0, 0]
    return [int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)]


def view_ground_truth(flowers, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int,
                      flower_id_map: np.ndarray, px_count_all: dict[int, int]) -> list[dict]:
    """Per-flower BOP records (scene_gt entry merged with scene_gt_info entry) for one view.

    A flower is listed when its centre is in front of the camera and either some of its
    pixels are visible or its centre projects inside the image. ``px_count_all`` maps flower
    id -> pixel count of the flower rendered alone (unoccluded).
    """
    camera_from_world = invert_rigid(world_from_camera)
    Rcw, tcw = camera_from_world[:3, :3], camera_from_world[:3, 3]
    ids, counts = np.unique(flower_id_map[flower_id_map >= 0], return_counts=True)
    visible = dict(zip(ids.tolist(), counts.tolist()))
    out = []
    for f in flowers:
        R_cf = Rcw @ f.R_world_flower
        t_cf = Rcw @ f.position_world + tcw
        if t_cf[2] <= 0.01:
            continue
        u = K[0, 0] * t_cf[0] / t_cf[2] + K[0, 2]
        v = K[1, 1] * t_cf[1] / t_cf[2] + K[1, 2]
        inside = (-0.5 <= u < width - 0.5) and (-0.5 <= v < height - 0.5)
        n_vis = int(visible.get(f.id, 0))
        if n_vis == 0 and not inside:
            continue
        n_all = int(max(px_count_all.get(f.id, 0), n_vis))
        out.append({
            "obj_id": OBJ_ID, "flower_id": int(f.id),
            "cam_R_m2c": [float(x) for x in R_cf.reshape(-1)],
            "cam_t_m2c": [float(x) * 1000.0 for x in t_cf],
            "bbox_obj": flower_disc_bbox(K, R_cf, t_cf, f.radius, width, height),
            "bbox_visib": _bbox_xywh(flower_id_map == f.id) if n_vis else [-1, -1, 0, 0],
            "px_count_all": n_all, "px_count_visib": n_vis,
            "visib_fract": float(n_vis / n_all) if n_all else 0.0,
        })
    return out


# ----------------------------------------------------------------------------- writer
# the id image stores flower id + 1 in a uint16 (0 = no flower): the largest id it holds
MAX_FLOWER_ID = 65534


def _png_params(compression: int = 1, rle: bool = False, bilevel: bool = False, up: bool = False) -> list[int]:
    """cv2's PNG options. ``up``: every row filtered against the one above (no per-row search
    over the five filters): 2-3× faster on depth and id images, and as small or smaller."""
    params = [cv2.IMWRITE_PNG_COMPRESSION, compression]
    if bilevel:
        params += [cv2.IMWRITE_PNG_BILEVEL, 1]
    if rle:
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if up:
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    return params


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    import struct
    import zlib

    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png_bilevel(height: int, width: int, x0: int, y0: int, crop: np.ndarray) -> bytes:
    """A 1-bit greyscale PNG of a ``height`` × ``width`` mask that is False outside the box whose
    top-left corner is ``(x0, y0)`` and ``crop`` (bool) inside it: the file ``write_png(...,
    bilevel=True)`` writes for the whole mask, up to zlib's choices, built from the box's rows
    alone (no whole-image pass per mask). cv2 reads it back as 0/255, PIL as bool."""
    import struct
    import zlib

    if x0 < 0 or y0 < 0 or x0 + crop.shape[1] > width or y0 + crop.shape[0] > height:
        raise ValueError(f"box at ({x0}, {y0}) of {crop.shape[1]}x{crop.shape[0]} px outside {width}x{height}")
    stride = (width + 7) // 8
    raw = np.zeros((height, 1 + stride), np.uint8)  # a filter byte (0: none) and the packed row
    band = np.zeros((crop.shape[0], stride * 8), np.bool_)
    band[:, x0:x0 + crop.shape[1]] = crop
    raw[y0:y0 + crop.shape[0], 1:] = np.packbits(band, axis=1)
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(raw.tobytes(), 1))
            + _png_chunk(b"IEND", b""))


def _encode(ext: str, img: np.ndarray, params: list[int], path: Path) -> bytes:
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise OSError(f"{path}: could not encode {ext[1:].upper()}")
    return buf.tobytes()


def encode_view_files(root: Path, im_id: int, rgb_u8: np.ndarray, depth_measured_m: np.ndarray,
                      flower_id_map: np.ndarray, gts: list[dict], depth_scale_mm: float) -> list[tuple[Path, bytes]]:
    """One view's image files, encoded in memory: ``[(path, file bytes)]`` (the bytes
    :func:`write_rgb_jpg` / :func:`write_png` would write)."""
    if flower_id_map.size and int(flower_id_map.max()) > MAX_FLOWER_ID:
        raise FlopeError(f"flower id {int(flower_id_map.max())} does not fit the uint16 id image "
                         f"(ids 0..{MAX_FLOWER_ID})")
    sd = scene_dir(root)
    paths = [sd / "rgb" / f"{im_id:06d}.jpg", sd / "depth" / f"{im_id:06d}.png", sd / "flower_id" / f"{im_id:06d}.png"]
    out = [(paths[0], _encode(".jpg", cv2.cvtColor(rgb_u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95], paths[0])),
           (paths[1], _encode(".png", depth_to_uint16(depth_measured_m, depth_scale_mm), _png_params(rle=True, up=True),
                              paths[1]))]
    ids_u16 = np.where(flower_id_map >= 0, flower_id_map + 1, 0).astype(np.uint16)
    out.append((paths[2], _encode(".png", ids_u16, _png_params(rle=True, up=True), paths[2])))
    height, width = flower_id_map.shape
    for gt_idx, g in enumerate(gts):
        x, y, w, h = g["bbox_visib"]  # the flower's pixels lie in its visible box ...
        x0, y0 = max(x, 0), max(y, 0)
        crop = flower_id_map[y0:y + h, x0:x + w] == g["flower_id"] if w > 0 else None
        if crop is None or crop.sum() != g["px_count_visib"]:  # ... unless the record says otherwise
            x0 = y0 = 0
            crop = flower_id_map == g["flower_id"]
        path = sd / "mask_visib" / f"{im_id:06d}_{gt_idx:06d}.png"
        out.append((path, encode_png_bilevel(height, width, x0, y0, crop)))
    return out


def write_view_files(root: Path, im_id: int, rgb_u8: np.ndarray, depth_measured_m: np.ndarray,
                     flower_id_map: np.ndarray, gts: list[dict], depth_scale_mm: float) -> list[Path]:
    """Write one view's images (atomically, each file); returns their paths."""
    from ..io_utils import write_bytes_atomic

    files = encode_view_files(root, im_id, rgb_u8, depth_measured_m, flower_id_map, gts, depth_scale_mm)
    for path, data in files:
        write_bytes_atomic(path, data)
    return [p for p, _ in files]


def byte_records(root: Path, files: list[tuple[Path, bytes]]) -> dict[str, list]:
    """:func:`file_records` of files from their bytes in memory (no read back)."""
    import hashlib

    return {Path(p).relative_to(root).as_posix(): [len(d), hashlib.sha256(d).hexdigest()] for p, d in files}


def file_records(root: Path, paths: list[Path]) -> dict[str, list]:
    """``{path relative to root: [size in bytes, sha256 hex]}`` of written files: what a resumed
    render checks before it trusts a finished view."""
    import hashlib

    out = {}
    for p in paths:
        data = Path(p).read_bytes()
        out[Path(p).relative_to(root).as_posix()] = [len(data), hashlib.sha256(data).hexdigest()]
    return out


def files_intact(root: Path, records: dict) -> bool:
    """Whether every file of :func:`file_records` is still a regular file of that size and hash."""
    import hashlib

    if not isinstance(records, dict) or not records:
        return False
    for rel, rec in records.items():
        p = Path(root) / rel
        if not isinstance(rec, list) or len(rec) != 2 or not p.is_file() or p.is_symlink() or p.stat().st_size != rec[0]:
            return False
        if hashlib.sha256(p.read_bytes()).hexdigest() != rec[1]:
            return False
    return True


def camera_record(K: np.ndarray, world_from_camera: np.ndarray, depth_scale_mm: float) -> dict:
    cfw = invert_rigid(world_from_camera)
    return {"cam_K": [float(x) for x in K.reshape(-1)], "depth_scale": float(depth_scale_mm),
            "cam_R_w2c": [float(x) for x in cfw[:3, :3].reshape(-1)],
            "cam_t_w2c": [float(x) * 1000.0 for x in cfw[:3, 3]]}


GT_KEYS = ("obj_id", "flower_id", "cam_R_m2c", "cam_t_m2c")
INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract")


def merge_parts(root: Path, im_ids: list[int], parts: dict[int, dict]) -> None:
    """Write scene_camera.json, scene_gt.json and scene_gt_info.json from per-view parts."""
    sd = scene_dir(root)
    cams, gts, infos = {}, {}, {}
    for im in im_ids:
        p = parts[im]
        cams[str(im)] = p["camera"]
        gts[str(im)] = [{k: g[k] for k in GT_KEYS} for g in p["gts"]]
        infos[str(im)] = [{k: g[k] for k in INFO_KEYS} for g in p["gts"]]
    write_json_atomic(sd / "scene_camera.json", cams, indent=None)
    write_json_atomic(sd / "scene_gt.json", gts, indent=None)
    write_json_atomic(sd / "scene_gt_info.json", infos, indent=None)


# ----------------------------------------------------------------------------- overwrite
# Every file a rendered dataset holds (the layout above, plus ``flope render``'s contact sheet
# and the per-view part files): the only files an overwrite removes.
DATASET_FILE = "flope_dataset.json"
ROOT_FILES = (DATASET_FILE, "camera.json", "models_info.json", "contact_sheet.png")
SCENE_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
VIEW_FILES = {"rgb": r"\d{6}\.jpg", "depth": r"\d{6}\.png", "flower_id": r"\d{6}\.png",
              "mask_visib": r"\d{6}_\d{6}\.png", ".parts": r"\d{6}\.json"}


def is_flope_dataset(root: Path) -> bool:
    """Whether ``root`` holds a flope dataset: a readable ``flope_dataset.json`` of this format."""
    p = Path(root) / DATASET_FILE
    if not p.is_file() or p.is_symlink():
        return False
    try:
        d = read_json(p)
    except FormatError:
        return False
    return isinstance(d, dict) and d.get("format") == DATASET_FORMAT


def remove_stray_temporaries(root: Path) -> int:
    """Remove the temporaries that interrupted atomic writes left in a dataset's folders
    (``.{name}.XXXX{suffix}`` beside the dataset's own file names). Returns how many."""
    import re

    root = Path(root)
    sd = scene_dir(root)
    folders = [(root, "|".join(re.escape(n) for n in ROOT_FILES)), (sd, "|".join(re.escape(n) for n in SCENE_FILES))]
    folders += [(sd / sub, pattern) for sub, pattern in VIEW_FILES.items()]
    n = 0
    for folder, alts in folders:
        temp = re.compile(rf"\.(?:{alts})\..+")
        for f in _own_file_names(folder, pattern=alts):
            if temp.fullmatch(f.name):
                f.unlink()
                n += 1
    return n


def _own_file_names(folder: Path, names: tuple[str, ...] = (), pattern: str | None = None) -> list[Path]:
    """Plain files (or links, never followed) of ``folder`` named in ``names`` or matching
    ``pattern``, and the temporaries of their atomic writes (``.{name}.XXXX{suffix}``)."""
    import re

    if not folder.is_dir() or folder.is_symlink():
        return []
    alts = [re.escape(n) for n in names] + ([pattern] if pattern else [])
    own = re.compile(rf"(?:{'|'.join(alts)})|\.(?:{'|'.join(alts)})\..+")
    out = []
    with os.scandir(folder) as it:
        for e in it:
            if own.fullmatch(e.name) and not e.is_dir(follow_symlinks=False):
                out.append(Path(e.path))
    return out


def remove_dataset_files(root: Path) -> int:
    """Remove a flope dataset's own files from ``root`` (and its folders once empty); anything
    else in ``root`` stays. Returns the number of files removed."""
    root = Path(root)
    sd = scene_dir(root)
    files = _own_file_names(root, ROOT_FILES) + _own_file_names(sd, SCENE_FILES)
    for sub, pattern in VIEW_FILES.items():
        files += _own_file_names(sd / sub, pattern=pattern)
    for f in files:
        f.unlink()
    for d in [sd / sub for sub in VIEW_FILES] + [sd, sd.parent]:
        if d.is_dir() and not d.is_symlink() and not any(d.iterdir()):
            d.rmdir()
    return len(files)


# ----------------------------------------------------------------------------- reader
@dataclass
class GtFlower:
    """One flower's ground truth in one view (metres, OpenCV camera frame)."""

    flower_id: int
    R_camera_flower: np.ndarray
    t_camera_flower_m: np.ndarray
    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_visib: int
    visib_fract: float
    center_px: np.ndarray
    _mask_path: Path | None = None
    _id_map: np.ndarray | None = field(default=None, repr=False)

    @property
    def mask_visib(self) -> np.ndarray:
        if self._id_map is not None:
            return self._id_map == self.flower_id
        return _decode(self._mask_path, cv2.IMREAD_GRAYSCALE) > 127


@dataclass
class View:
    im_id: int
    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray
    flower_id_map: np.ndarray
    gts: list[GtFlower]

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


def _get(path, obj, key, typ=None, n=None):
    if not isinstance(obj, dict) or key not in obj:
        raise FormatError(path, key, "missing")
    v = obj[key]
    if n is not None:
        if not isinstance(v, list) or len(v) != n or not all(type(x) is float or (type(x) is int and abs(x) < 2 ** 1023) for x in v):
            raise FormatError(path, key, f"expected a list of {n} numbers")
        arr = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise FormatError(path, key, "non-finite values")
        return arr
    if typ is not None and (not isinstance(v, typ) or isinstance(v, bool)):
        raise FormatError(path, key, f"expected {typ.__name__ if isinstance(typ, type) else typ}")
    return v


class BopDataset:
    """Reader of a flope BOP dataset (see module docstring). ``ds[i]`` -> :class:`View`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.scene_dir = scene_dir(self.root)
        meta_path = self.root / "flope_dataset.json"
        self.meta = read_json(meta_path) if meta_path.exists() else {}
        if not isinstance(self.meta, dict):
            raise FormatError(meta_path, "<root>", f"expected an object, got {type(self.meta).__name__}")
        if self.meta and self.meta.get("format") != DATASET_FORMAT:
            raise FormatError(meta_path, "format", f"expected {DATASET_FORMAT!r}, got {self.meta.get('format')!r}")
        if self.meta and not self.meta.get("complete", False):
            raise FormatError(meta_path, "complete", "dataset render did not finish; re-run `flope render` to resume")
        cam_path = self.scene_dir / "scene_camera.json"
        gt_path = self.scene_dir / "scene_gt.json"
        info_path = self.scene_dir / "scene_gt_info.json"
        self._cams = read_json(cam_path)
        self._gts = read_json(gt_path)
        self._infos = read_json(info_path)
        for p, d in [(cam_path, self._cams), (gt_path, self._gts), (info_path, self._infos)]:
            if not isinstance(d, dict):
                raise FormatError(p, "<root>", "expected an object keyed by image id")
        bad = next((k for k in self._cams if not re.fullmatch(r"0|[1-9][0-9]{0,8}", k)), None)
        if bad is not None:
            raise FormatError(cam_path, bad[:40], "image ids must be non-negative integers")
        self.im_ids = sorted(int(k) for k in self._cams)
        for im in self.im_ids:
            if str(im) not in self._gts:
                raise FormatError(gt_path, str(im), "image id present in scene_camera.json is missing")
            for p, d in ((gt_path, self._gts), (info_path, self._infos)):
                if not isinstance(d.get(str(im)), list):
                    raise FormatError(p, str(im), "missing, or not a list of flowers")
            if len(self._infos[str(im)]) != len(self._gts[str(im)]):
                raise FormatError(info_path, str(im), "missing, or a different number of entries than scene_gt.json")
        self._cam_path, self._gt_path, self._info_path = cam_path, gt_path, info_path
        self.size_wh = self._image_size()

    def _image_size(self) -> tuple[int, int] | None:
        """(width, height) every image must have: the BOP ``camera.json``'s, else the plan's;
        None when neither is there (each view's depth and ids must then match its rgb)."""
        path = self.root / "camera.json"
        if path.exists():
            d = read_json(path)
        elif self.meta:
            d, path = self.meta, self.root / "flope_dataset.json"
        else:
            return None
        wh = []
        for key in ("width", "height"):
            v = _get(path, d, key, int)
            if not 1 <= v <= 1 << 16:
                raise FormatError(path, key, f"expected 1..65536 px, got {v}")
            wh.append(v)
        return wh[0], wh[1]

    def __len__(self) -> int:
        return len(self.im_ids)

    def camera(self, im_id: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(K, world_from_camera, depth_scale_mm) of view ``im_id``."""
        c = self._cams[str(im_id)]
        where = f"{im_id}"
        K = _get(self._cam_path, c, "cam_K", n=9).reshape(3, 3)
        R = _get(self._cam_path, c, "cam_R_w2c", n=9).reshape(3, 3)
        t = _get(self._cam_path, c, "cam_t_w2c", n=3) / 1000.0
        scale = _get(self._cam_path, c, "depth_scale", (int, float))
        cfw = np.eye(4)
        cfw[:3, :3], cfw[:3, 3] = R, t
        del where
        return K, invert_rigid(cfw), float(scale)

    def ground_truth(self, im_id: int, id_map: np.ndarray | None = None) -> list[GtFlower]:
        K, _, _ = self.camera(im_id)
        out = []
        for gi, (g, inf) in enumerate(zip(self._gts[str(im_id)], self._infos[str(im_id)])):
            R = _get(self._gt_path, g, "cam_R_m2c", n=9).reshape(3, 3)
            t = _get(self._gt_path, g, "cam_t_m2c", n=3) / 1000.0
            c = np.array([K[0, 0] * t[0] / t[2] + K[0, 2], K[1, 1] * t[1] / t[2] + K[1, 2]])
            out.append(GtFlower(
                flower_id=int(_get(self._gt_path, g, "flower_id", int)), R_camera_flower=R, t_camera_flower_m=t,
                bbox_obj=tuple(int(x) for x in _get(self._info_path, inf, "bbox_obj", n=4)),
                bbox_visib=tuple(int(x) for x in _get(self._info_path, inf, "bbox_visib", n=4)),
                px_count_all=int(_get(self._info_path, inf, "px_count_all", int)) if isinstance(inf, dict) and "px_count_all" in inf else 0,
                px_count_visib=int(_get(self._info_path, inf, "px_count_visib", int)),
                visib_fract=float(_get(self._info_path, inf, "visib_fract", (int, float))),
                center_px=c, _mask_path=self.scene_dir / "mask_visib" / f"{im_id:06d}_{gi:06d}.png", _id_map=id_map))
        return out

    def rgb_path(self, im_id: int) -> Path:
        return self.scene_dir / "rgb" / f"{im_id:06d}.jpg"

    def __getitem__(self, i: int) -> View:
        im = self.im_ids[i]
        K, T, scale = self.camera(im)
        rgb = read_rgb(self.rgb_path(im), self.size_wh)
        size = self.size_wh or (rgb.shape[1], rgb.shape[0])
        depth = depth_from_uint16(read_png_u16(self.scene_dir / "depth" / f"{im:06d}.png", size), scale)
        ids = read_png_u16(self.scene_dir / "flower_id" / f"{im:06d}.png", size).astype(np.int32) - 1
        return View(im, rgb, depth, K, T, ids, self.ground_truth(im, ids))

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]
