"""The annotation model: everything the annotator does, without a browser.

:class:`AnnotationSession` holds the Gaussians, the flowers being annotated, the pending
proposals and the selection; every UI button is one method here, and every method that a
person triggers with one click appends its name to :attr:`AnnotationSession.actions` (the
"clicks" of ``benchmarks/bench_annotate.py``). The web UI (:mod:`flope.annotate.app`) is a
thin layer that calls these methods and redraws.

Conventions (docs/conventions.md): world metres, z up; a flower's ``R_world_flower`` has the
facing direction as its third column; translations nudge along world axes, rotations turn
about world axes through the flower's centre.
"""

from __future__ import annotations

import copy
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import FormatError
from ..geometry.rotations import frame_from_z, project_to_so3
from ..io_utils import write_bytes_atomic
from ..scene import Flower, GaussianCloud, read_flower_poses_npy, read_flowers_json, read_ply, write_flowers_json
from ..scene.flowers import DEFAULT_RADIUS_M, flowers_from_json_obj, flowers_to_json_obj
from .pick import pick_point
from .propose import Proposal, colour_classes, local_fit, propose_flowers

BACKUP_SUFFIX = ".bak"
EXPORT_PLY_NAMES = ("gaussians.ply", "splat.ply", "point_cloud.ply")
MIN_RADIUS_M, MAX_RADIUS_M = 0.003, 0.08


@dataclass
class ScenePaths:
    gaussians: Path          # the .ply that is read
    flowers_in: Optional[Path]  # annotations read at start (json or npy), None = start empty
    flowers_out: Path        # where Save writes flowers.json


def resolve_paths(scene: str | Path, flowers: str | Path | None = None) -> ScenePaths:
    """Find the Gaussians and annotations of ``scene``: a flope scene folder
    (``gaussians.ply`` + ``flowers.json``), a folder holding a gsplat / nerfstudio / INRIA
    export (``splat.ply``, ``point_cloud.ply`` or ``point_cloud/iteration_*/point_cloud.ply``),
    or a ``.ply`` file. ``flowers`` may name a ``flowers.json`` (read and saved back) or the
    paper's ``flower_poses.npy`` (read; Save writes ``flowers.json`` beside the scene)."""
    scene = Path(scene)
    if not scene.exists():
        raise FormatError(scene, "<scene>", "does not exist (expected a scene folder or a .ply file)")
    if scene.is_file():
        if scene.suffix.lower() != ".ply":
            raise FormatError(scene, "<scene>", "expected a scene folder or a 3DGS .ply file")
        ply, folder = scene, scene.parent
    else:
        folder = scene
        ply = next((folder / n for n in EXPORT_PLY_NAMES if (folder / n).is_file()), None)
        if ply is None:  # INRIA: point_cloud/iteration_<n>/point_cloud.ply; gsplat: ply/point_cloud_<n>.ply
            def step(p: Path) -> int:
                tail = (p.parent.name if p.name == "point_cloud.ply" else p.stem).split("_")[-1]
                return int(tail) if tail.isdigit() else -1

            its = sorted(list(folder.glob("point_cloud/iteration_*/point_cloud.ply"))
                         + list(folder.glob("ply/point_cloud_*.ply")), key=step)
            ply = its[-1] if its else None
        if ply is None:
            plys = sorted(folder.glob("*.ply"))
            ply = plys[0] if len(plys) == 1 else None
        if ply is None:
            raise FormatError(folder / "gaussians.ply", "<file>",
                              "no Gaussians found (looked for gaussians.ply, splat.ply, point_cloud.ply, "
                              "point_cloud/iteration_*/point_cloud.ply, ply/point_cloud_*.ply, or a single *.ply)")
    if flowers is not None:
        fin = Path(flowers)
        if fin.suffix.lower() == ".npy":
            if not fin.exists():
                raise FormatError(fin, "<file>", "does not exist")
            return ScenePaths(ply, fin, folder / "flowers.json")
        if fin.suffix.lower() != ".json":
            raise FormatError(fin, "<file>", "expected a flowers.json or a flower_poses.npy")
        return ScenePaths(ply, fin if fin.exists() else None, fin)
    if (folder / "flowers.json").exists():
        return ScenePaths(ply, folder / "flowers.json", folder / "flowers.json")
    if (folder / "flower_poses.npy").exists():
        return ScenePaths(ply, folder / "flower_poses.npy", folder / "flowers.json")
    return ScenePaths(ply, None, folder / "flowers.json")


def load_flowers(path: Path | None) -> list[Flower]:
    if path is None:
        return []
    if path.suffix.lower() == ".npy":
        return read_flower_poses_npy(path)
    return read_flowers_json(path)


def roi_from_meta(meta_path: Path, margin: float = 0.03):
    """The proposer's crop box: ``plant_bounds`` of a flope ``scene.json`` grown by
    ``margin`` metres (None when there is no such file or field; a bad file is ignored
    here, since the annotator does not need it)."""
    try:
        import json

        lo, hi = json.loads(Path(meta_path).read_text())["plant_bounds"]
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if lo.shape == (3,) and hi.shape == (3,) and np.all(np.isfinite(lo)) and np.all(hi >= lo):
            return lo - margin, hi + margin
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def _rot(axis: int, angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def rotate_to_facing(R: np.ndarray, facing: np.ndarray) -> np.ndarray:
    """The smallest rotation of ``R`` that makes its z axis ``facing`` (keeps the twist)."""
    z = R[:, 2]
    f = np.asarray(facing, np.float64)
    f = f / np.linalg.norm(f)
    v = np.cross(z, f)
    s, c = np.linalg.norm(v), float(z @ f)
    if s < 1e-9:
        return R.copy() if c > 0 else frame_from_z(f)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    Rk = np.eye(3) + s * K + (1 - c) * K @ K
    return project_to_so3(Rk @ R)


class AnnotationSession:
    """Annotate the flowers of one scene (see the module docstring).

    Selection is either a flower (by id) or a pending proposal (by index); the edit methods
    (``translate``, ``rotate``, ``set_radius``, ``snap``, ``move_to``) act on whichever is
    selected, so a proposal can be adjusted before it is accepted.
    """

    def __init__(self, gaussians: GaussianCloud, flowers: list[Flower], paths: ScenePaths, propose: bool = True,
                 step_t: float = 0.001, step_r_deg: float = 5.0, roi=None):
        self.paths = paths
        self.roi = None if roi is None else (np.asarray(roi[0], np.float64), np.asarray(roi[1], np.float64))
        self.gaussians = gaussians
        self.flowers: dict[int, Flower] = {f.id: copy.deepcopy(f) for f in flowers}
        self.proposals: list[Flower] = []
        self.proposal_info: list[Proposal] = []
        self.selected_flower: Optional[int] = None
        self.selected_proposal: Optional[int] = None
        self.step_t = float(step_t)
        self.step_r_deg = float(step_r_deg)
        self.actions: list[str] = []
        self.dirty = False
        self.message = ""
        self.warnings: list[str] = []
        self._history: list[tuple] = []
        self._lock = threading.RLock()
        self._cls = colour_classes(self.gaussians)
        fid = gaussians.flower_id
        self._id_floor = max(max(self.flowers, default=-1), int(fid.max()) if fid is not None and len(fid) else -1) + 1
        self._check_flower_ids()
        if propose:
            self.propose(count=False)
        if self.proposals:
            self.selected_proposal = 0
        elif self.flowers:
            self.selected_flower = next(iter(self.flowers))

    @classmethod
    def open(cls, scene: str | Path, flowers: str | Path | None = None, **kw) -> "AnnotationSession":
        """Open a scene folder or ``.ply`` (see :func:`resolve_paths`); bad files raise
        :class:`~flope.errors.FormatError` naming the file and field."""
        paths = resolve_paths(scene, flowers)
        if "roi" not in kw:
            kw["roi"] = roi_from_meta(paths.gaussians.parent / "scene.json")
        return cls(read_ply(paths.gaussians), load_flowers(paths.flowers_in), paths, **kw)

    @classmethod
    def in_memory(cls, gaussians: GaussianCloud, out: str | Path, flowers: list[Flower] | None = None,
                  **kw) -> "AnnotationSession":
        """A session on Gaussians already in memory (tests, benchmarks); Save writes ``out``."""
        return cls(gaussians, flowers or [], ScenePaths(Path("<memory>"), None, Path(out)), **kw)

    # ------------------------------------------------------------------ helpers
    def _check_flower_ids(self) -> None:
        fid = self.gaussians.flower_id
        if fid is None or not self.flowers:
            return
        used = set(np.unique(fid[fid >= 0]).tolist())
        missing = sorted(used - set(self.flowers))
        if missing:
            self.warnings.append(f"{self.paths.gaussians.name} tags Gaussians with flower ids {missing[:5]} "
                                 "that have no annotation")

    def _act(self, name: str, count: bool) -> None:
        if count:
            self.actions.append(name)

    def _push(self) -> None:
        self._history.append((copy.deepcopy(self.flowers), copy.deepcopy(self.proposals),
                              copy.deepcopy(self.proposal_info), self.selected_flower, self.selected_proposal))
        del self._history[:-100]
        self.dirty = True

    def _target(self) -> Optional[Flower]:
        if self.selected_flower is not None:
            return self.flowers.get(self.selected_flower)
        if self.selected_proposal is not None and self.selected_proposal < len(self.proposals):
            return self.proposals[self.selected_proposal]
        return None

    def next_id(self) -> int:
        """A fresh id: never one used before in this session or tagged in the .ply (a deleted
        flower's id is not recycled, so ``flower_id`` tags never point at the wrong flower)."""
        self._id_floor = max(self._id_floor, max(self.flowers, default=-1) + 1)
        return self._id_floor

    @property
    def selected(self) -> Optional[Flower]:
        """The flower or proposal being edited (None when nothing is selected)."""
        return self._target()

    # ------------------------------------------------------------------ proposals
    def propose(self, count: bool = True) -> int:
        """(Re)compute proposals, leaving out those that sit on an existing flower."""
        with self._lock:
            self._act("propose", count)
            props = propose_flowers(self.gaussians, roi=self.roi)
            keep = []
            for p in props:
                if any(np.linalg.norm(p.position - f.position_world) < max(f.radius, 0.01) for f in self.flowers.values()):
                    continue
                keep.append(p)
            self.proposal_info = keep
            self.proposals = [Flower(-1, p.position.copy(), p.R_world_flower,
                                     float(np.clip(p.radius, MIN_RADIUS_M, MAX_RADIUS_M))) for p in keep]
            self.selected_proposal = 0 if self.proposals else None
            if self.proposals:
                self.selected_flower = None
            self.message = f"{len(self.proposals)} proposals"
            return len(self.proposals)

    def accept_proposal(self, index: Optional[int] = None, count: bool = True) -> Optional[Flower]:
        """Turn a proposal (default: the selected one) into a flower; select the next proposal."""
        with self._lock:
            i = self.selected_proposal if index is None else index
            if i is None or not (0 <= i < len(self.proposals)):
                self.message = "no proposal selected"
                return None
            self._act("accept_proposal", count)
            self._push()
            p = self.proposals.pop(i)
            self.proposal_info.pop(i)
            f = Flower(self.next_id(), p.position_world.copy(), p.R_world_flower.copy(), p.radius)
            self.flowers[f.id] = f
            self._after_proposal_removed(i)
            self.message = f"accepted flower {f.id}"
            return f

    def reject_proposal(self, index: Optional[int] = None, count: bool = True) -> bool:
        with self._lock:
            i = self.selected_proposal if index is None else index
            if i is None or not (0 <= i < len(self.proposals)):
                self.message = "no proposal selected"
                return False
            self._act("reject_proposal", count)
            self._push()
            self.proposals.pop(i)
            self.proposal_info.pop(i)
            self._after_proposal_removed(i)
            self.message = "proposal rejected"
            return True

    def accept_all(self, count: bool = True) -> int:
        with self._lock:
            self._act("accept_all", count)
            n = len(self.proposals)
            if not n:
                return 0
            self._push()
            for p in self.proposals:
                f = Flower(self.next_id(), p.position_world.copy(), p.R_world_flower.copy(), p.radius)
                self.flowers[f.id] = f
            self.proposals, self.proposal_info = [], []
            self.selected_proposal = None
            self.selected_flower = max(self.flowers)
            self.message = f"accepted {n} proposals"
            return n

    def _after_proposal_removed(self, i: int) -> None:
        if self.proposals:
            self.selected_proposal = min(i, len(self.proposals) - 1)
            self.selected_flower = None
        else:
            self.selected_proposal = None
            self.selected_flower = max(self.flowers) if self.flowers else None

    # ------------------------------------------------------------------ selection
    def select(self, fid: Optional[int], count: bool = True) -> None:
        with self._lock:
            self._act("select", count)
            if fid is not None and fid not in self.flowers:
                raise KeyError(f"no flower {fid}")
            self.selected_flower, self.selected_proposal = fid, None

    def select_proposal(self, index: int, count: bool = True) -> None:
        with self._lock:
            self._act("select", count)
            if not (0 <= index < len(self.proposals)):
                raise IndexError(f"no proposal {index}")
            self.selected_flower, self.selected_proposal = None, index

    def select_next(self, step: int = 1, count: bool = True) -> None:
        """Cycle through the proposals when any are pending, else through the flowers."""
        with self._lock:
            self._act("next" if step > 0 else "previous", count)
            if self.proposals and self.selected_flower is None:
                i = -1 if self.selected_proposal is None else self.selected_proposal
                self.selected_proposal = (i + step) % len(self.proposals)
            elif self.flowers:
                ids = list(self.flowers)
                i = ids.index(self.selected_flower) if self.selected_flower in self.flowers else -1
                self.selected_flower = ids[(i + step) % len(ids)]
                self.selected_proposal = None

    def select_at_ray(self, origin, direction, count: bool = True) -> Optional[str]:
        """Select the flower or proposal nearest to where the ray meets the splats."""
        with self._lock:
            hit = pick_point(self.gaussians, origin, direction)
            if hit is None:
                return None
            best, kind, key = np.inf, None, None
            for fid, f in self.flowers.items():
                d = np.linalg.norm(f.position_world - hit)
                if d < max(1.3 * f.radius, 0.01) and d < best:
                    best, kind, key = d, "flower", fid
            for i, p in enumerate(self.proposals):
                d = np.linalg.norm(p.position_world - hit)
                if d < max(1.3 * p.radius, 0.01) and d < best:
                    best, kind, key = d, "proposal", i
            if kind == "flower":
                self.select(key, count=count)
            elif kind == "proposal":
                self.select_proposal(key, count=count)
            return kind

    # ------------------------------------------------------------------ add / delete
    def add(self, position, R_world_flower: Optional[np.ndarray] = None, radius: Optional[float] = None,
            fit: bool = True, hint: Optional[np.ndarray] = None, count: bool = True) -> Flower:
        """Add a flower at ``position``. With ``fit``, the petals near it give the centre
        (top of the nearest yellow dome), the facing (petal-plane normal; ``hint`` picks its
        sign when no centre is raised, e.g. toward the camera) and the radius."""
        with self._lock:
            self._act("add", count)
            pos = np.asarray(position, np.float64).copy()
            rad = DEFAULT_RADIUS_M if radius is None else float(radius)
            R = None if R_world_flower is None else project_to_so3(np.asarray(R_world_flower, np.float64))
            if fit:
                p = local_fit(self.gaussians, pos, hint=hint, cls=self._cls, search=0.03)
                if p is not None and np.linalg.norm(p.position - pos) < 0.03:
                    pos = p.position
                    if R is None:
                        R = p.R_world_flower
                    if radius is None:
                        rad = float(np.clip(p.radius, MIN_RADIUS_M, MAX_RADIUS_M))
            if R is None:
                R = frame_from_z(hint) if hint is not None else np.eye(3)
            self._push()
            f = Flower(self.next_id(), pos, R, rad)
            self.flowers[f.id] = f
            self.selected_flower, self.selected_proposal = f.id, None
            self.message = f"added flower {f.id}"
            return f

    def add_at_ray(self, origin, direction, count: bool = True) -> Optional[Flower]:
        """Add a flower where a viewing ray meets the splats (a click on the canvas)."""
        with self._lock:
            hit = pick_point(self.gaussians, origin, direction)
            if hit is None:
                self._act("add", count)
                self.message = "no splat under the cursor"
                return None
            d = -np.asarray(direction, np.float64)
            return self.add(hit, hint=d / np.linalg.norm(d), count=count)

    def delete(self, fid: Optional[int] = None, count: bool = True) -> bool:
        """Delete a flower (default: the selected one; a selected proposal is rejected)."""
        with self._lock:
            if fid is None and self.selected_flower is None and self.selected_proposal is not None:
                return self.reject_proposal(count=count)
            fid = self.selected_flower if fid is None else fid
            if fid is None or fid not in self.flowers:
                self.message = "nothing to delete"
                return False
            self._act("delete", count)
            self._push()
            ids = list(self.flowers)
            k = ids.index(fid)
            del self.flowers[fid]
            ids.remove(fid)
            self.selected_flower = ids[min(k, len(ids) - 1)] if ids else None
            self.message = f"deleted flower {fid}"
            return True

    # ------------------------------------------------------------------ edits of the selection
    def begin_drag(self, count: bool = True) -> None:
        """A gizmo drag starts: one click, one undo step for the whole drag."""
        with self._lock:
            if self._target() is not None:
                self._act("drag", count)
                self._push()

    def move_to(self, position, R_world_flower=None, count: bool = True, record: bool = True) -> None:
        """Set the selected item's pose (the transform gizmo). ``record`` = False while a
        drag started with :meth:`begin_drag` is in progress."""
        with self._lock:
            f = self._target()
            if f is None:
                return
            if record:
                self._act("drag", count)
                self._push()
            f.position_world = np.asarray(position, np.float64).copy()
            if R_world_flower is not None:
                f.R_world_flower = project_to_so3(np.asarray(R_world_flower, np.float64))

    def translate(self, axis: int, sign: int, count: bool = True) -> None:
        """Nudge the selection by ±ΔT along world axis 0/1/2 (x/y/z)."""
        with self._lock:
            f = self._target()
            if f is None:
                self.message = "nothing selected"
                return
            self._act(f"move{'+-'[sign < 0]}{'xyz'[axis]}", count)
            self._push()
            f.position_world = f.position_world.copy()
            f.position_world[axis] += np.sign(sign) * self.step_t

    def rotate(self, axis: int, sign: int, count: bool = True) -> None:
        """Turn the selection by ±ΔR about world axis 0/1/2 through its centre."""
        with self._lock:
            f = self._target()
            if f is None:
                self.message = "nothing selected"
                return
            self._act(f"turn{'+-'[sign < 0]}{'xyz'[axis]}", count)
            self._push()
            f.R_world_flower = project_to_so3(_rot(axis, np.sign(sign) * np.radians(self.step_r_deg)) @ f.R_world_flower)

    def scale_steps(self, factor: float, count: bool = True) -> None:
        """×10 / ÷10 on both ΔT and ΔR."""
        with self._lock:
            self._act("x10" if factor > 1 else "/10", count)
            self.step_t = float(np.clip(self.step_t * factor, 1e-5, 0.1))
            self.step_r_deg = float(np.clip(self.step_r_deg * factor, 0.01, 90.0))

    def set_steps(self, step_t: Optional[float] = None, step_r_deg: Optional[float] = None) -> None:
        with self._lock:
            if step_t is not None:
                self.step_t = float(np.clip(step_t, 1e-5, 0.1))
            if step_r_deg is not None:
                self.step_r_deg = float(np.clip(step_r_deg, 0.01, 90.0))

    def set_radius(self, radius: float, count: bool = True) -> None:
        with self._lock:
            f = self._target()
            if f is None:
                return
            r = float(np.clip(radius, MIN_RADIUS_M, MAX_RADIUS_M))
            if abs(r - f.radius) < 1e-9:
                return
            self._act("radius", count)
            self._push()
            f.radius = r

    def snap(self, count: bool = True) -> Optional[float]:
        """Snap the selection's facing to its petals' normal; returns the change in degrees
        (None when no petals are near)."""
        with self._lock:
            f = self._target()
            if f is None:
                self.message = "nothing selected"
                return None
            self._act("snap", count)
            p = local_fit(self.gaussians, f.position_world, radius=f.radius, hint=f.facing_world,
                          cls=self._cls, recentre=False)
            if p is None:
                self.message = "no petals near the selection"
                return None
            self._push()
            change = float(np.degrees(np.arccos(np.clip(p.facing @ f.facing_world, -1, 1))))
            f.R_world_flower = rotate_to_facing(f.R_world_flower, p.facing)
            self.message = f"snapped facing ({change:.1f}° change)"
            return change

    def undo(self, count: bool = True) -> bool:
        with self._lock:
            self._act("undo", count)
            if not self._history:
                self.message = "nothing to undo"
                return False
            (self.flowers, self.proposals, self.proposal_info,
             self.selected_flower, self.selected_proposal) = self._history.pop()
            self.message = "undone"
            return True

    # ------------------------------------------------------------------ save
    def save(self, path: str | Path | None = None, count: bool = True) -> Path:
        """Write ``flowers.json`` atomically; the previous file is kept as ``flowers.json.bak``.

        The written object is re-validated with the reader first, so a bad pose can never
        reach the disk.
        """
        with self._lock:
            self._act("save", count)
            out = Path(path) if path is not None else self.paths.flowers_out
            flowers = [Flower(f.id, f.position_world.copy(), project_to_so3(f.R_world_flower), f.radius)
                       for f in sorted(self.flowers.values(), key=lambda f: f.id)]
            obj = flowers_to_json_obj(flowers)
            flowers_from_json_obj(obj, out)  # raises FormatError on anything the reader would refuse
            if out.exists():
                write_bytes_atomic(out.with_name(out.name + BACKUP_SUFFIX), out.read_bytes())
            write_flowers_json(out, flowers)
            self.dirty = False
            self.message = f"saved {len(flowers)} flowers to {out}"
            return out

    # ------------------------------------------------------------------ text
    def status_markdown(self) -> str:
        with self._lock:
            lines = [f"**{len(self.flowers)} flowers**, {len(self.proposals)} proposals pending"
                     + (" · *unsaved*" if self.dirty else "")]
            f = self._target()
            if f is not None:
                what = (f"flower {self.selected_flower}" if self.selected_flower is not None
                        else f"proposal {self.selected_proposal + 1}/{len(self.proposals)}")
                p, z = f.position_world * 1000, f.facing_world
                lines.append(f"Selected: **{what}** at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm, "
                             f"facing ({z[0]:.2f}, {z[1]:.2f}, {z[2]:.2f}), r = {f.radius * 1000:.1f} mm")
            else:
                lines.append("Nothing selected")
            lines.append(f"ΔT = {self.step_t * 1000:g} mm, ΔR = {self.step_r_deg:g}°")
            if self.message:
                lines.append(self.message)
            for w in self.warnings:
                lines.append(f"⚠ {w}")
            return "\n\n".join(lines)
