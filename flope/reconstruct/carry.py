"""Flowers of a known plant carried into its reconstruction: a scene folder with the
reconstruction's Gaussians and the true flowers, mapped into the reconstruction's world.

    from flope.reconstruct.carry import carry_flowers
    info = carry_flowers("data/true_plant", "runs/recon", "runs/recon_flowers")

The reconstruction of a simulated capture (:mod:`flope.testing.capture`) has no flowers
(``flope reconstruct`` writes an empty flowers.json); the plant it was captured from knows
them. ``world_from_capture`` is the similarity from the capture's world (the true plant's,
in which the capture's poses are given) to the reconstruction's world. Unless given, it is
the one the reconstruction itself chose where it has one, else the truth alignment:

- ``--poses known``: the sparse model's frame is the capture's, and ``world_from_model``
  (scene.json ``reconstruct``; identity for metric poses) is that similarity
  (``transform_from = "reconstruction"``);
- ``--poses sfm``: the model frame is SfM's own; the reconstruction's cameras were aligned to
  the true ones afterwards (reconstruct.json ``truth.truth_from_world``, the best similarity
  over the camera centres), and its inverse is used (``transform_from = "truth alignment"``).

The flowers go through :func:`flope.scene.transform.transform_flowers` (position ``s R p + t``,
rotation ``R R_world_flower``, radius ``s r``); the Gaussians are labelled with their ids by the
disc rule (:func:`flope.scene.scene.assign_flower_ids`), as a real 3DGS export would be.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FlopeError, OutputExistsError
from ..io_utils import read_json, write_json_atomic

CARRIED_KEY = "flowers_carried"   # scene.json's record of the carry (written last: the folder is complete)


def reconstruction_from_capture(recon_dir: str | Path) -> tuple[np.ndarray, str]:
    """``(world_from_capture, transform_from)`` of the reconstruction in ``recon_dir`` (see the
    module doc): the reconstruction's own alignment with known poses, the truth alignment with
    SfM poses; a :class:`FlopeError` naming the file when it has neither."""
    recon_dir = Path(recon_dir)
    rep_path = recon_dir / "reconstruct.json"
    if not rep_path.is_file():
        raise FlopeError(f"{recon_dir}: not a finished `flope reconstruct` folder (no reconstruct.json)")
    rep = read_json(rep_path)
    mode = (((rep.get("stages") or {}).get("sfm") or {}).get("result") or {}).get("mode")
    if mode == "known":
        meta = read_json(recon_dir / "scene.json")
        T = (meta.get("reconstruct") or {}).get("world_from_model")
        if T is None:
            raise FlopeError(f"{recon_dir / 'scene.json'}: reconstruct.world_from_model: missing")
        return np.asarray(T, np.float64), "reconstruction"
    if mode == "sfm":
        T = (rep.get("truth") or {}).get("truth_from_world")
        if T is None:
            raise FlopeError(f"{rep_path}: truth.truth_from_world: missing (the capture had no metric true poses to "
                             "align the SfM cameras with); pass world_from_capture")
        return np.linalg.inv(np.asarray(T, np.float64)), "truth alignment"
    raise FlopeError(f"{rep_path}: stages.sfm.result.mode: expected known or sfm, got {mode!r}")


def carry_flowers(true_scene: str | Path, recon_dir: str | Path, out: str | Path,
                  world_from_capture: np.ndarray | None = None) -> dict:
    """Write the scene folder ``out`` (new or empty): the Gaussians of the reconstruction in
    ``recon_dir`` labelled with the flowers of the scene folder ``true_scene``, carried through
    ``world_from_capture`` (default: :func:`reconstruction_from_capture`), and its scene.json
    with ``flowers_carried`` = the transform, where it came from and the labelled Gaussians per
    flower. Returns that record."""
    from ..scene.flowers import write_flowers_json
    from ..scene.gaussians import read_ply, write_ply
    from ..scene.scene import assign_flower_ids, load_scene
    from ..scene.transform import transform_flowers

    true_scene, recon_dir, out = Path(true_scene), Path(recon_dir), Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputExistsError(f"{out}: not empty; choose a new or empty folder for the scene with carried flowers")
    if world_from_capture is None:
        T, source = reconstruction_from_capture(recon_dir)
    else:
        T, source = np.asarray(world_from_capture, np.float64), "given"
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise FlopeError(f"world_from_capture: expected a finite 4x4 similarity, got shape {T.shape}")
    truth = load_scene(true_scene)
    flowers = transform_flowers(truth.flowers, T)
    cloud = read_ply(recon_dir / "gaussians.ply")
    cloud.flower_id = assign_flower_ids(cloud, flowers)
    ids, counts = np.unique(cloud.flower_id[cloud.flower_id >= 0], return_counts=True)
    per_flower = {int(f.id): 0 for f in flowers} | {int(i): int(c) for i, c in zip(ids, counts)}
    meta = read_json(recon_dir / "scene.json")
    record = {"true_scene": str(true_scene.resolve()), "reconstruction": str(recon_dir.resolve()),
              "world_from_capture": T.tolist(), "transform_from": source, "flowers": len(flowers),
              "labelled_gaussians": per_flower, "flowers_without_gaussians": sorted(k for k, v in per_flower.items() if v == 0)}
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "gaussians.ply", cloud)
    write_flowers_json(out / "flowers.json", flowers)
    write_json_atomic(out / "scene.json", {**meta, CARRIED_KEY: record})
    return record
