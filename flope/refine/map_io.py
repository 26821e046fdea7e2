"""Reading a saved :class:`~flope.refine.map.FlowerMap` (``flope.flower_map/1`` JSON).

A map file comes from a crash-safe autosave, or from anywhere: every field is checked before
use (types, shapes, finite numbers, known statuses and filter kinds, unique track ids), and a
bad one is refused with a :class:`~flope.errors.FormatError` naming the file and the field.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..io_utils import read_json

_TOP_KEYS = {"format", "units", "seq", "t", "next_id", "config", "tracks"}
_STATUSES = ("tentative", "confirmed", "dropped")
_ROT_KINDS = ("sphere", "r9")


class _Reader:
    def __init__(self, path: Path):
        self.path = path

    def fail(self, field: str, why: str):
        raise FormatError(self.path, field, why)

    def obj(self, v, field: str) -> dict:
        if not isinstance(v, dict):
            self.fail(field, f"expected an object, got {type(v).__name__}")
        return v

    def key(self, d: dict, k: str, field: str):
        if k not in d:
            self.fail(f"{field}.{k}" if field else k, "missing")
        return d[k]

    def num(self, v, field: str, lo: float = -math.inf, integer: bool = False) -> float:
        ok = type(v) is int or (not integer and type(v) is float)
        if not ok or not math.isfinite(v) or v < lo:
            kind = "an integer" if integer else "a finite number"
            self.fail(field, f"expected {kind}{f' >= {lo:g}' if lo > -math.inf else ''}, got {v!r}"[:200])
        return v

    def array(self, v, field: str, shape: tuple) -> np.ndarray:
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            self.fail(field, "expected an array of numbers")
        if a.shape != shape:
            self.fail(field, f"expected shape {shape}, got {a.shape}")
        if not np.isfinite(a).all():
            self.fail(field, "holds NaN or infinity")
        return a


def _check_config(r: _Reader, d: dict):
    from .map import MapConfig

    d = r.obj(d, "config")
    known = {f.name: f for f in dataclasses.fields(MapConfig)}
    kw = {}
    for k, v in d.items():
        if k not in known:
            r.fail(f"config.{k}", "unknown field")
        default = getattr(MapConfig(), k)
        if isinstance(default, bool):
            if not isinstance(v, bool):
                r.fail(f"config.{k}", f"expected true or false, got {v!r}")
        elif isinstance(default, (int, float)):
            r.num(v, f"config.{k}", integer=isinstance(default, int))
        elif isinstance(default, tuple):
            v = tuple(r.array(v, f"config.{k}", (len(default),)).tolist())
        elif isinstance(default, str) and not isinstance(v, str):
            r.fail(f"config.{k}", f"expected a string, got {v!r}")
        kw[k] = v
    try:
        return MapConfig(**kw)
    except (TypeError, ValueError) as e:
        r.fail("config", str(e))


def _check_kf(r: _Reader, d, field: str) -> dict:
    d = r.obj(d, field)
    r.array(r.key(d, "x", field), f"{field}.x", (3,))
    r.array(r.key(d, "P", field), f"{field}.P", (3, 3))
    for k in ("n_updates", "n_rejected", "consecutive_rejects"):
        r.num(r.key(d, k, field), f"{field}.{k}", lo=0, integer=True)
    if "q_m2_per_s" in d:
        r.num(d["q_m2_per_s"], f"{field}.q_m2_per_s", lo=0)
    return d


def _check_rot(r: _Reader, d, field: str) -> dict:
    d = r.obj(d, field)
    kind = r.key(d, "kind", field)
    if kind not in _ROT_KINDS:
        r.fail(f"{field}.kind", f"expected one of {_ROT_KINDS}, got {kind!r}"[:200])
    if kind == "sphere":
        n = r.array(r.key(d, "n", field), f"{field}.n", (3,))
        if not 0.5 < np.linalg.norm(n) < 1.5:
            r.fail(f"{field}.n", "not a unit vector")
        r.array(r.key(d, "E", field), f"{field}.E", (3, 2))
        r.array(r.key(d, "P", field), f"{field}.P", (2, 2))
    else:
        r.array(r.key(d, "R", field), f"{field}.R", (3, 3))
        r.array(r.key(d, "P", field), f"{field}.P", (9, 9))
        if not isinstance(r.key(d, "align", field), bool):
            r.fail(f"{field}.align", "expected true or false")
    r.num(r.key(d, "q", field), f"{field}.q", lo=0)
    for k in ("n_updates", "n_rejected", "consecutive_rejects"):
        r.num(r.key(d, k, field), f"{field}.{k}", lo=0, integer=True)
    if "sign_votes" in d:
        r.num(d["sign_votes"], f"{field}.sign_votes")
    return d


def _check_track(r: _Reader, d, field: str) -> None:
    d = r.obj(d, field)
    r.num(r.key(d, "id", field), f"{field}.id", lo=0, integer=True)
    _check_kf(r, r.key(d, "pos", field), f"{field}.pos")
    _check_rot(r, r.key(d, "rot", field), f"{field}.rot")
    if d.get("rot_depth") is not None:
        _check_rot(r, d["rot_depth"], f"{field}.rot_depth")
    if "depth_min_updates" in d:
        r.num(d["depth_min_updates"], f"{field}.depth_min_updates", lo=0, integer=True)
    if r.key(d, "status", field) not in _STATUSES:
        r.fail(f"{field}.status", f"expected one of {_STATUSES}, got {d['status']!r}"[:200])
    for k in ("hits", "misses", "consecutive_misses", "attempts"):
        r.num(r.key(d, k, field), f"{field}.{k}", lo=0, integer=True)
    for k in ("born_t", "last_t"):
        r.num(r.key(d, k, field), f"{field}.{k}")
    if not isinstance(r.key(d, "pollinated", field), bool):
        r.fail(f"{field}.pollinated", "expected true or false")
    dirs = r.key(d, "view_dirs", field)
    if not isinstance(dirs, list):
        r.fail(f"{field}.view_dirs", "expected a list")
    for i, v in enumerate(dirs):
        r.array(v, f"{field}.view_dirs[{i}]", (3,))
    seen = d.get("seen_from", [])
    if not isinstance(seen, list):
        r.fail(f"{field}.seen_from", "expected a list")
    for i, v in enumerate(seen):
        r.array(v, f"{field}.seen_from[{i}]", (4,))
    votes = r.obj(r.key(d, "truth_votes", field), f"{field}.truth_votes")
    for k, v in votes.items():
        if not (isinstance(k, str) and k.lstrip("-").isdigit()):
            r.fail(f"{field}.truth_votes", f"key {k!r} is not an integer")
        r.num(v, f"{field}.truth_votes.{k}", lo=0, integer=True)
    if d.get("clean") is not None:
        _check_kf(r, d["clean"], f"{field}.clean")
    if "clean_t" in d:
        r.num(d["clean_t"], f"{field}.clean_t")


def read_map(path: str | Path, autosave: bool = True):
    """The :class:`~flope.refine.map.FlowerMap` saved at ``path`` (autosaving back to it when
    ``autosave``), every field checked first."""
    from .map import MAP_FORMAT, FlowerMap, FlowerTrack

    path = Path(path)
    r = _Reader(path)
    d = r.obj(read_json(path), "<file>")
    if d.get("format") != MAP_FORMAT:
        r.fail("format", f"expected {MAP_FORMAT!r}, got {d.get('format')!r}"[:200])
    for k in d:
        if k not in _TOP_KEYS:
            r.fail(k, "unknown field")
    config = _check_config(r, r.key(d, "config", ""))
    tracks = r.key(d, "tracks", "")
    if not isinstance(tracks, list):
        r.fail("tracks", "expected a list")
    seen: set[int] = set()
    for i, td in enumerate(tracks):
        _check_track(r, td, f"tracks[{i}]")
        if td["id"] in seen:
            r.fail(f"tracks[{i}].id", f"duplicate track id {td['id']}")
        seen.add(td["id"])
    seq = r.num(r.key(d, "seq", ""), "seq", lo=0, integer=True)
    t = r.num(r.key(d, "t", ""), "t")
    next_id = r.num(r.key(d, "next_id", ""), "next_id", lo=0, integer=True)
    if seen and next_id <= max(seen):
        r.fail("next_id", f"{next_id} is not above the largest track id {max(seen)}")
    m = FlowerMap(config, autosave_path=path if autosave else None)
    for td in tracks:
        tr = FlowerTrack.from_json(td)
        m.tracks[tr.id] = tr
    m.seq, m.t, m.next_id = int(seq), float(t), int(next_id)
    return m
