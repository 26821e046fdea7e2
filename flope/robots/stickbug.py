"""A StickBug-like robot: six 5-joint arms on a mast, each with its own eye-in-hand camera.

StickBug (Smith et al. 2024) is a six-armed pollination robot whose arms have fewer joints
than a UR5. This is a kinematic stand-in, stated here in full, built as roboticstoolbox
``DHRobot`` models (library FK and IK):

One arm (standard DH, joint by joint, in its mount frame: x toward the plant, z up):

====  ==========  ==========  =====  =====  ========  ======================
 j    type        θ           d      a      α         range
====  ==========  ==========  =====  =====  ========  ======================
 1    prismatic   0           q1     0      0         ±0.12 m (lift on the mast)
 2    revolute    q2          0      0.25   0         ±150° (shoulder yaw)
 3    revolute    q3          0      0.22   0         ±150° (elbow yaw)
 4    revolute    q4          0      0      −90°      ±170° (wrist yaw)
 5    revolute    q5          0      0.06   0         ±100° (wrist pitch)
====  ==========  ==========  =====  =====  ========  ======================

The pollinator tip is 0.10 m along the last link (``flange_from_tip``: tip z = flange x).
Joints 2–4 share a vertical axis direction, so the tip's twist about its axis is fixed by
the structure (5 joints for the 5 constraints of a point + an approach direction): see
:meth:`StickBugArm.orientation_for`. The mast stands ``standoff_m`` from the plant's axis;
the arms are mounted at three heights, two per height, turned ±``splay_deg`` from the plant
direction and ``side_offset_m`` to either side. Arm–arm collisions are not modelled (the
Commander never sends two arms to one flower).
"""

from __future__ import annotations

import numpy as np

from .arm import Arm, ArmTiming, eye_in_hand_mount, translation

TIP_LENGTH_M = 0.10


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    return T


class StickBugArm(Arm):
    def orientation_for(self, z_world: np.ndarray) -> list[np.ndarray]:
        """The (at most two) tip rotations this arm can take with its z along ``z_world``:
        the yaw sum q2+q3+q4 = ψ and pitch q5 from the direction, evaluated with the
        library's FK at q = (0, 0, 0, ψ, q5)."""
        z = np.asarray(z_world, float)
        z = z / np.linalg.norm(z)
        R_base = np.asarray(self.robot.base.A, float)[:3, :3]
        zm = R_base.T @ z
        out = []
        psi0 = np.arctan2(zm[1], zm[0])
        horiz = float(np.hypot(zm[0], zm[1]))
        for psi, sgn in ((psi0, 1.0), (psi0 + np.pi, -1.0)):
            for pitch in (np.arctan2(-zm[2], sgn * horiz), np.arctan2(zm[2], sgn * horiz)):
                q = np.array([0.0, 0.0, 0.0, np.arctan2(np.sin(psi), np.cos(psi)), pitch])
                if abs(pitch) > np.radians(100):
                    continue
                R = self.fk_tip(q)[:3, :3]
                if np.dot(R[:, 2], z) > 1 - 1e-9:
                    out.append(R)
        return out


def make_stickbug_arm(mount_world: np.ndarray, name: str, joint_speed_deg_s: float = 45.0,
                      lift_speed_m_s: float = 0.10, frame_s: float = 1 / 3.45) -> StickBugArm:
    """One arm mounted at ``mount_world`` (4×4: x toward the plant, z up)."""
    import roboticstoolbox as rtb
    from spatialmath import SE3

    links = [
        rtb.PrismaticDH(theta=0.0, a=0.0, alpha=0.0, qlim=[-0.12, 0.12]),
        rtb.RevoluteDH(d=0.0, a=0.25, alpha=0.0, qlim=np.radians([-150, 150])),
        rtb.RevoluteDH(d=0.0, a=0.22, alpha=0.0, qlim=np.radians([-150, 150])),
        rtb.RevoluteDH(d=0.0, a=0.0, alpha=-np.pi / 2, qlim=np.radians([-170, 170])),
        rtb.RevoluteDH(d=0.0, a=0.06, alpha=0.0, qlim=np.radians([-100, 100])),
    ]
    r = rtb.DHRobot(links, name=f"StickBug-like arm {name}")
    r.base = SE3(np.asarray(mount_world, float), check=False)
    flange_from_tip = translation(TIP_LENGTH_M, 0, 0) @ _ry(np.pi / 2)
    q_home = np.array([0.0, np.radians(-60), np.radians(120), np.radians(-60), 0.0])
    speed = np.array([lift_speed_m_s] + [np.radians(joint_speed_deg_s)] * 4)
    return StickBugArm(name=name, robot=r, q=q_home.copy(), flange_from_tip=flange_from_tip,
                       tip_from_camera=eye_in_hand_mount(), q_home=q_home,
                       timing=ArmTiming(joint_speed=speed, frame_s=frame_s), twist="structural",
                       link_radius_m=0.03)


def make_stickbug(standoff_m: float = 0.62, azimuth_deg: float = 0.0, heights_m=(0.45, 0.62, 0.79),
                  splay_deg: float = 35.0, side_offset_m: float = 0.06) -> list[StickBugArm]:
    """Six arms on a mast ``standoff_m`` from the plant's axis at ``azimuth_deg`` (0 = +x)."""
    a = np.radians(azimuth_deg)
    mast = np.array([standoff_m * np.cos(a), standoff_m * np.sin(a)])
    toward = -mast / np.linalg.norm(mast)
    side = np.array([-toward[1], toward[0]])
    arms = []
    for level, h in enumerate(heights_m):
        for s_i, s in enumerate((-1.0, 1.0)):
            yaw = np.arctan2(toward[1], toward[0]) + s * np.radians(splay_deg)
            T = np.eye(4)
            c, si = np.cos(yaw), np.sin(yaw)
            T[:3, :3] = [[c, -si, 0], [si, c, 0], [0, 0, 1]]
            T[:2, 3] = mast + s * side_offset_m * side
            T[2, 3] = h
            arms.append(make_stickbug_arm(T, name=f"arm{level * 2 + s_i}"))
    return arms
