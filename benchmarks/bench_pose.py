"""PoseNet inference speed: batch of crops per frame vs crop size, width, backend, threads.

    python benchmarks/bench_pose.py --batch 12 --threads 1

Random weights (speed does not depend on them); ONNX models are exported to a temp folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path



def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--configs", default="16:64,16:96,32:64,32:96,64:96")
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()
    import onnxruntime as ort
    import torch

    from flope.pose.model import PoseNet, PoseNetConfig, count_parameters
    from flope.pose.train import export_onnx

    torch.set_num_threads(args.threads)
    print(f"| width | crop | params (M) | MB fp32 | torch ms / {args.batch} crops | ONNX Runtime ms / {args.batch} crops |")
    print("|---|---|---|---|---|---|")
    for spec in args.configs.split(","):
        w, s = (int(x) for x in spec.split(":"))
        m = PoseNet(PoseNetConfig(width=w, crop_size=s)).eval()
        x = torch.rand(args.batch, 3, s, s)
        with torch.no_grad():
            for _ in range(3):
                m(x)
            t = time.perf_counter()
            for _ in range(args.reps):
                m(x)
            tt = (time.perf_counter() - t) / args.reps
        with tempfile.TemporaryDirectory() as d:
            p = export_onnx(m, Path(d) / "m.onnx")
            so = ort.SessionOptions()
            so.intra_op_num_threads = args.threads
            sess = ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])
            xn = x.numpy()
            for _ in range(3):
                sess.run(None, {"crops": xn})
            t = time.perf_counter()
            for _ in range(args.reps):
                sess.run(None, {"crops": xn})
            to = (time.perf_counter() - t) / args.reps
        n = count_parameters(m)
        print(f"| {w} | {s} | {n / 1e6:.2f} | {n * 4 / 1e6:.1f} | {tt * 1e3:.1f} | {to * 1e3:.1f} |")


if __name__ == "__main__":
    main()
