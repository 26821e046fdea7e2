"""CPU inference sessions for flope's ONNX networks: ONNX Runtime or OpenVINO behind one call.

    session = cpu_session("posenet.onnx", engine="openvino", threads=1)
    (features,) = session.run(None, {"crops": x})

Both engines run the same ``.onnx`` files and answer ``run(output_names | None, feed)`` with a
list of NumPy arrays (ONNX Runtime's own API; OpenVINO is wrapped to it), so the detector, its
second stages and PoseNet take an ``engine`` and nothing else changes.

- ``"onnxruntime"``: float32, the reference.
- ``"openvino"``: OpenVINO's CPU plugin at its default inference precision, which is bfloat16 on
  CPUs with native bf16 arithmetic (AVX512-BF16 or AMX) and float32 elsewhere. bf16 roughly
  halves the networks' time on such CPUs; ``precision="f32"`` keeps float32 everywhere.
  :func:`session_precision` says what a session runs at. A session may be called from several
  threads at once (one infer request per thread).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from .errors import FlopeError

ENGINES = ("onnxruntime", "openvino")
PRECISIONS = ("default", "f32", "bf16")


def default_cpu_threads() -> int:
    """flope's default count of CPU threads or worker processes: one per core, at most 8."""
    return max(1, min(8, os.cpu_count() or 1))


def check_engine(engine: str) -> str:
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    return engine


def cpu_session(path: str | Path, engine: str = "onnxruntime", threads: int | None = 1, spin: bool = False,
                precision: str = "default"):
    """A session over the ONNX model at ``path`` on the CPU. ``threads``: intra-op threads (None:
    the engine's default); ``spin``: ONNX Runtime's worker spin-waiting (off: a session beside
    another does not steal its core); ``precision`` (OpenVINO only): "default" (the plugin's
    choice, see the module doc), "f32" or "bf16"."""
    check_engine(engine)
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if engine == "openvino":
        return OpenVinoSession(path, threads=threads, precision=precision)
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads, so.inter_op_num_threads = max(int(threads), 1), 1
    if not spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _openvino():
    try:
        import openvino as ov
    except ImportError:
        raise FlopeError("engine 'openvino' needs the openvino package: pip install 'flope[openvino]' "
                         "(or use engine 'onnxruntime')") from None
    return ov


class OpenVinoSession:
    """An OpenVINO CPU compiled model with ONNX Runtime's ``run`` (see the module doc)."""

    def __init__(self, path: str | Path, threads: int | None = 1, precision: str = "default"):
        ov = _openvino()
        cfg = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1}
        if threads:
            cfg["INFERENCE_NUM_THREADS"] = int(threads)
        if precision != "default":
            cfg["INFERENCE_PRECISION_HINT"] = precision
        self.path = Path(path)
        self.model = ov.Core().compile_model(str(self.path), "CPU", cfg)
        self._outputs = {o.get_any_name(): o for o in self.model.outputs}
        self._inputs = [i.get_any_name() for i in self.model.inputs]
        self._local = threading.local()

    @property
    def precision(self) -> str:
        return str(self.model.get_property("INFERENCE_PRECISION_HINT"))

    def get_inputs(self):
        return [type("Input", (), {"name": n})() for n in self._inputs]

    def run(self, output_names, feed: dict) -> list[np.ndarray]:
        req = getattr(self._local, "request", None)
        if req is None:
            req = self._local.request = self.model.create_infer_request()
        res = req.infer({k: np.ascontiguousarray(v) for k, v in feed.items()})
        names = list(self._outputs) if output_names is None else list(output_names)
        # copies: the request's output memory is reused by its next call
        return [np.array(res[self._outputs[n]]) for n in names]


def session_precision(session) -> str:
    """"f32" for an ONNX Runtime session, the compiled precision ("bf16", "f32") for OpenVINO."""
    p = getattr(session, "precision", None)
    return "f32" if p is None else p.replace("<Type: '", "").replace("'>", "").replace("float32", "f32") \
        .replace("bfloat16", "bf16")
