"""Rotation helpers, batch-first (``(..., 3, 3)``, ``(..., 4)``), NumPy.

Quaternions are **wxyz** (INRIA / gsplat order) and unit length. scipy and roma use
xyzw: convert at the edge with ``q[..., [1, 2, 3, 0]]``.
"""

from __future__ import annotations

import numpy as np


def unitquat_wxyz_to_rotmat(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz quaternions (normalised here) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_unitquat_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    for i in range(m.shape[0]):
        a = m[i]
        if tr[i] > 0:
            s = np.sqrt(tr[i] + 1.0) * 2
            out[i] = [0.25 * s, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s]
        elif a[0, 0] > a[1, 1] and a[0, 0] > a[2, 2]:
            s = np.sqrt(1.0 + a[0, 0] - a[1, 1] - a[2, 2]) * 2
            out[i] = [(a[2, 1] - a[1, 2]) / s, 0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s]
        elif a[1, 1] > a[2, 2]:
            s = np.sqrt(1.0 + a[1, 1] - a[0, 0] - a[2, 2]) * 2
            out[i] = [(a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + a[2, 2] - a[0, 0] - a[1, 1]) * 2
            out[i] = [(a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s]
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1
    return out.reshape(R.shape[:-2] + (4,))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """(..., 3, 3) arbitrary matrices -> nearest rotation (SVD, determinant fixed to +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    S = np.zeros(U.shape[:-2] + (3, 3))
    S[..., 0, 0] = 1
    S[..., 1, 1] = 1
    S[..., 2, 2] = d
    return U @ S @ Vt


def random_rotmat(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniform random rotations: (3, 3) when ``n`` is None, else (n, 3, 3)."""
    q = rng.normal(size=(1 if n is None else n, 4))
    R = unitquat_wxyz_to_rotmat(q)
    return R[0] if n is None else R


def frame_from_z(z_world: np.ndarray, up_hint: np.ndarray | None = None) -> np.ndarray:
    """(..., 3) unit z axes -> (..., 3, 3) right-handed frames whose third column is z.

    The x axis is the component of ``up_hint`` (default world z, or world x when z is near
    parallel) orthogonal to z; y = z × x.
    """
    z = np.asarray(z_world, dtype=np.float64)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    hint = np.broadcast_to(np.array([0.0, 0.0, 1.0]) if up_hint is None else np.asarray(up_hint, float), z.shape).copy()
    parallel = np.abs(np.sum(hint * z, axis=-1)) > 0.95
    hint[parallel] = np.array([1.0, 0.0, 0.0])
    x = hint - np.sum(hint * z, axis=-1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def look_at_world_from_camera(eye_world: np.ndarray, target_world: np.ndarray, roll_rad: float = 0.0,
                              up_world: np.ndarray | None = None) -> np.ndarray:
    """4×4 ``world_from_camera`` pose of an OpenCV camera (x right, y down, z forward) at
    ``eye_world`` looking at ``target_world``, rolled by ``roll_rad`` about its optical axis.
    Image "up" points toward world ``up_world`` (default +z) when roll is 0."""
    eye = np.asarray(eye_world, dtype=np.float64)
    z = np.asarray(target_world, dtype=np.float64) - eye
    n = np.linalg.norm(z)
    if n < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    up = np.array([0.0, 0.0, 1.0]) if up_world is None else np.asarray(up_world, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)  # camera right = forward × up  (y down)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    if roll_rad:
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        R = R @ Rz
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = eye
    return T


def facing_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle in degrees between the facing directions (third columns) of two rotations."""
    za = np.asarray(R_a)[..., :, 2]
    zb = np.asarray(R_b)[..., :, 2]
    c = np.sum(za * zb, axis=-1) / (np.linalg.norm(za, axis=-1) * np.linalg.norm(zb, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out
