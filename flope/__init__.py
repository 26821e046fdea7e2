"""flope: 6-DoF flower pose estimation for robotic pollination (after FloPE, Shrestha et al. 2025).

The package is laid out by pipeline stage:

- ``flope.scene``    plant model: 3DGS Gaussians (INRIA .ply) + flower annotations
- ``flope.plant``    the embedded procedural bramble plant
- ``flope.render``   CPU Gaussian-splatting rasterizer (+ reference twin, gsplat backend)
- ``flope.views``    cameras poses to render from; the D405 depth-sensor model
- ``flope.dataset``  BOP-format RGB-D datasets with flower poses, contact sheets

Conventions (metres, world z up, OpenCV cameras, ``world_from_camera`` poses, wxyz
quaternions, z-depth) are in ``docs/conventions.md``.
"""

__version__ = "0.1.0"
