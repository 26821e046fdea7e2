"""Flowers of a known plant carried into a reconstruction's world (flope.reconstruct.carry):
through the truth alignment of an SfM reconstruction, the known-pose alignment, or a given
similarity; the Gaussians labelled; a reconstruction without a transform refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import write_toy_scene
from flope.errors import FlopeError, OutputExistsError
from flope.geometry import similarity_matrix
from flope.reconstruct.carry import CARRIED_KEY, carry_flowers, reconstruction_from_capture
from flope.scene import load_scene
from flope.scene.gaussians import write_ply
from flope.scene.transform import rotation_from_euler_deg, transform_cloud


def _recon(folder, truth, world_from_capture, mode, truth_from_world=None):
    """A reconstruction folder as `flope reconstruct` writes it: the plant's Gaussians in the
    reconstruction's world, no flower ids, an empty flowers.json, the alignment records."""
    folder.mkdir()
    cloud = transform_cloud(truth.gaussians, world_from_capture)
    cloud.flower_id = np.full(len(cloud), -1, np.int32)
    write_ply(folder / "gaussians.ply", cloud)
    (folder / "flowers.json").write_text(json.dumps({"format": "flope.flowers/1", "units": "m", "flowers": []}))
    wfm = np.eye(4) if mode == "sfm" else world_from_capture
    (folder / "scene.json").write_text(json.dumps({"units": "m", "source": "flope reconstruct",
                                                   "reconstruct": {"world_from_model": wfm.tolist()}}))
    rep = {"stages": {"sfm": {"result": {"mode": mode}}},
           "truth": None if truth_from_world is None else {"truth_from_world": truth_from_world.tolist()}}
    (folder / "reconstruct.json").write_text(json.dumps(rep))
    return folder


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    folder = write_toy_scene(tmp_path_factory.mktemp("truth") / "plant")
    return folder, load_scene(folder)


def test_flowers_carried_through_the_truth_alignment_of_an_sfm_reconstruction(truth, tmp_path):
    folder, scene = truth
    R, s, t = rotation_from_euler_deg(10.0, -20.0, 35.0), 0.8, np.array([0.1, -0.2, 0.05])
    S = similarity_matrix(R, s)
    S[:3, 3] = t
    recon = _recon(tmp_path / "recon", scene, S, "sfm", truth_from_world=np.linalg.inv(S))
    T, source = reconstruction_from_capture(recon)
    assert source == "truth alignment" and np.allclose(T, S, atol=1e-12)
    rec = carry_flowers(folder, recon, tmp_path / "carried")
    assert rec["transform_from"] == "truth alignment" and rec["flowers"] == 3
    out = load_scene(tmp_path / "carried")
    assert json.loads((tmp_path / "carried" / "scene.json").read_text())[CARRIED_KEY]["flowers"] == 3
    for f0, f in zip(scene.flowers, out.flowers):
        assert f.id == f0.id
        assert np.allclose(f.position_world, s * R @ f0.position_world + t, atol=1e-9)
        assert np.allclose(f.R_world_flower, R @ f0.R_world_flower, atol=1e-9)
        assert f.radius == pytest.approx(s * f0.radius)
    # the Gaussians of each disc flower carry its id again (the toy scene's own labels, moved)
    for f0 in scene.flowers:
        own = scene.gaussians.flower_id == f0.id
        got = out.gaussians.flower_id == f0.id
        assert rec["labelled_gaussians"][f0.id] == got.sum() > 0.8 * own.sum()
        assert (got & own).sum() > 0.8 * own.sum()
    assert rec["flowers_without_gaussians"] == []
    with pytest.raises(OutputExistsError, match="not empty"):
        carry_flowers(folder, recon, tmp_path / "carried")


def test_known_poses_use_the_reconstructions_own_alignment_and_a_given_transform_wins(truth, tmp_path):
    folder, scene = truth
    recon = _recon(tmp_path / "recon", scene, np.eye(4), "known")
    rec = carry_flowers(folder, recon, tmp_path / "carried")
    assert rec["transform_from"] == "reconstruction" and np.allclose(rec["world_from_capture"], np.eye(4))
    out = load_scene(tmp_path / "carried")
    assert all(np.allclose(a.position_world, b.position_world) and a.radius == b.radius
               for a, b in zip(scene.flowers, out.flowers))
    G = np.eye(4)
    G[:3, 3] = [0.0, 0.0, 0.01]
    rec = carry_flowers(folder, recon, tmp_path / "given", world_from_capture=G)
    assert rec["transform_from"] == "given"
    assert np.allclose(load_scene(tmp_path / "given").flowers[0].position_world,
                       scene.flowers[0].position_world + [0.0, 0.0, 0.01])


def test_an_sfm_reconstruction_without_true_poses_is_refused(truth, tmp_path):
    folder, scene = truth
    recon = _recon(tmp_path / "recon", scene, np.eye(4), "sfm")
    with pytest.raises(FlopeError, match=r"reconstruct\.json: truth\.truth_from_world: missing"):
        carry_flowers(folder, recon, tmp_path / "carried")
    assert not (tmp_path / "carried").exists()
