"""Reconstruction: a capture (images, video, RGB-D, a flope dataset, nerfstudio or COLMAP
output) -> a metric, z-up flope scene of 3D Gaussians (``flope reconstruct``; docs/reconstruct.md).

Stages (:mod:`flope.reconstruct.run`): SfM or known poses (:mod:`~flope.reconstruct.sfm`),
metric scale and gravity (:mod:`~flope.reconstruct.align`), the initial points
(:mod:`~flope.reconstruct.init`), 3DGS training (:mod:`~flope.reconstruct.train`, with
:mod:`~flope.reconstruct.densify`; image metrics in :mod:`~flope.reconstruct.metrics`), the
scene files. :mod:`~flope.reconstruct.carry` carries a known plant's flowers into the
reconstruction of its simulated capture (benchmarks/bench_real_pipeline.py).
"""
