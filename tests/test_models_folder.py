"""The model folder: models.json read, validated and written (flope.models.folder)."""

import json
import shutil

import pytest

from flope.errors import FormatError
from flope.models import DEFAULT_MODELS_DIR
from flope.models.folder import MODELS_FORMAT, ModelFolder, read_model_folder, write_models_json


def _copy_default(tmp_path):
    d = tmp_path / "models"
    shutil.copytree(DEFAULT_MODELS_DIR, d)
    return d


def _edit(d, fn):
    p = d / "models.json"
    obj = json.loads(p.read_text())
    fn(obj)
    p.write_text(json.dumps(obj))


def test_default_folder_loads_with_every_stage():
    m = ModelFolder.default()
    assert m.detector.path.name == "flower-yolo11n-seg.pt"
    assert m.verifier is not None and m.verifier.onnx is not None and m.mask_net is not None
    assert [p.path.name for p in m.posenet] == ["posenet.pt", "posenet-dr.pt"]
    kw = m.detector_kwargs()
    assert kw["verifier"] == m.verifier.path and kw["mask_net"] == m.mask_net.path


def test_write_then_read_round_trip(tmp_path):
    d = _copy_default(tmp_path)
    (d / "models.json").unlink()
    write_models_json(d, detector=d / "flower-yolo11n-seg.pt", posenet=[d / "posenet.pt"], name="mine",
                      metrics={"val": {"f1": 0.9}})
    m = read_model_folder(d)
    assert m.name == "mine" and m.verifier is None and m.mask_net is None
    assert m.detector.params["imgsz"] == 576 and m.metrics == {"val": {"f1": 0.9}}
    assert m.detector_kwargs()["verifier"] is None  # absent stages are off, explicitly


@pytest.mark.parametrize("edit, field", [
    (lambda o: o.update(format="flope.models/9"), "format"),
    (lambda o: o.update(surprise=1), "surprise"),
    (lambda o: o["detector"].update(file="../../etc/passwd"), "detector.file"),
    (lambda o: o["detector"].update(file="missing.pt"), "detector.file"),
    (lambda o: o["detector"].update(sha256="0" * 64), "detector.file"),
    (lambda o: o["detector"].update(sha256="xyz"), "detector.sha256"),
    (lambda o: o["detector"].update(conf=3.0), "detector.conf"),
    (lambda o: o["verifier"].update(activation="__import__('os').system('x')"), "verifier.activation"),
    (lambda o: o.update(posenet=[]), "posenet"),
    (lambda o: o["posenet"][0].pop("config"), "posenet[0].config"),
    (lambda o: o.update(metrics={"a": float("nan")}), "metrics.a"),
    (lambda o: o.pop("detector"), "detector"),
    (lambda o: o.update(estimator={"orientation": "magic"}), "estimator.orientation"),
    (lambda o: o.update(estimator={"cup_sign": "yes"}), "estimator.cup_sign"),
    (lambda o: o.update(estimator={"plane_trim_m": 1.0}), "estimator.plane_trim_m"),
    (lambda o: o.update(estimator=[1]), "estimator"),
])
def test_bad_folders_are_refused_naming_the_field(tmp_path, edit, field):
    d = _copy_default(tmp_path)
    _edit(d, edit)
    with pytest.raises(FormatError) as e:
        read_model_folder(d)
    assert str(d / "models.json") in str(e.value) or str(d) in str(e.value)
    assert field in str(e.value)


def test_changed_weights_are_refused(tmp_path):
    d = _copy_default(tmp_path)
    with open(d / "posenet-dr.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(FormatError, match=r"posenet\[1\]\.onnx.*sha256"):
        read_model_folder(d)


def test_missing_folder_and_file(tmp_path):
    with pytest.raises(FormatError, match="no such directory"):
        read_model_folder(tmp_path / "nope")
    with pytest.raises(FormatError, match="models.json"):
        read_model_folder(tmp_path)
    assert MODELS_FORMAT == "flope.models/1"


def test_a_folders_estimator_settings_reach_the_estimator(tmp_path):
    import math

    from flope.estimator import Estimator
    from flope.estimator.estimator import EstimatorConfig

    d = _copy_default(tmp_path)
    _edit(d, lambda o: o.update(estimator={"orientation": "net", "cup_sign": False}))
    folder = read_model_folder(d)
    assert folder.estimator == {"orientation": "net", "cup_sign": False}
    est = Estimator.from_models(d, detector=False, threads=1, config=EstimatorConfig(min_score=0.3))
    assert est.config.orientation == "net" and math.isinf(est.config.cup_min_m) and est.config.min_score == 0.3
    default = Estimator.from_models(None, detector=False, threads=1)
    assert default.config.orientation == "depth+net" and default.config.cup_min_m == EstimatorConfig().cup_min_m
