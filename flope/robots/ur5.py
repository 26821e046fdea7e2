"""The UR5: roboticstoolbox-python's ``models.DH.UR5`` (Universal Robots' standard DH table).

Joint limits: the UR5 datasheet gives ±360° on every joint; the elbow is limited to ±180°
here (beyond it the forearm folds through the upper arm; UR's software does the same with
its default safety settings). The one change to the library's table: d1 = 0.089159 m, the
value UR publishes for the (CB3) UR5 (the library has 0.089459); the model is rebuilt as a\n``DHRobot`` from the library's links with that one value changed.

Placement (``make_ur5``): the plant's pot stands at the origin, the plant up to ~0.9 m
tall and ~0.35 m in radius; the UR5 stands on a ``pedestal_m`` pedestal ``standoff_m`` from
the plant's axis, facing it, so most of the plant's near half is within its 0.85 m reach.
"""

from __future__ import annotations

import numpy as np

from .arm import Arm, ArmTiming, eye_in_hand_mount, translation

UR5_D1_M = 0.089159
TIP_LENGTH_M = 0.12   # flange -> pollinator tip (a thin rod past the camera bracket)


def make_ur5(standoff_m: float = 0.55, pedestal_m: float = 0.40, azimuth_deg: float = 0.0,
             joint_speed_deg_s: float = 60.0, frame_s: float = 1 / 15.5, name: str = "ur5") -> Arm:
    """A UR5 at azimuth ``azimuth_deg`` around the plant (0 = on +x), facing it.

    ``joint_speed_deg_s``: an operating speed well under the UR5's 180°/s maximum.
    ``frame_s``: capture + estimator time per frame (paper: the student at 15.5 FPS on the
    UR5's workstation GPU)."""
    import roboticstoolbox as rtb
    from spatialmath import SE3

    lib = rtb.models.DH.UR5()
    # rebuilt from the library's table (a fresh DHRobot: the C++ solver caches the links'
    # parameters at construction, so editing lib.links[0].d in place would desynchronise it)
    links = [rtb.RevoluteDH(d=(UR5_D1_M if i == 0 else L.d), a=L.a, alpha=L.alpha, offset=L.offset)
             for i, L in enumerate(lib.links)]
    r = rtb.DHRobot(links, name="UR5", manufacturer="Universal Robots")
    lim = np.array([[-2 * np.pi] * 6, [2 * np.pi] * 6])
    lim[:, 2] = [-np.pi, np.pi]
    r.qlim = lim
    a = np.radians(azimuth_deg)
    base = translation(standoff_m * np.cos(a), standoff_m * np.sin(a), pedestal_m)
    c, s = np.cos(a + np.pi), np.sin(a + np.pi)
    base[:2, :2] = [[c, -s], [s, c]]
    # UR5 DH base: the shoulder points along base -x at q1=0 (a2 < 0); rotate so that the arm
    # reaches toward the plant (world origin) at q1 = 0.
    rot = np.eye(4)
    rot[:2, :2] = [[-1, 0], [0, -1]]
    r.base = SE3(base @ rot, check=False)
    q_home = np.radians([0.0, -110.0, 110.0, -90.0, -90.0, 0.0])
    # home: forearm forward, tool pointing at the plant, level
    arm = Arm(name=name, robot=r, q=q_home.copy(), flange_from_tip=translation(0, 0, TIP_LENGTH_M),
              tip_from_camera=eye_in_hand_mount(), q_home=q_home,
              timing=ArmTiming(joint_speed=np.full(6, np.radians(joint_speed_deg_s)), frame_s=frame_s),
              twist="free", link_radius_m=0.045)
    return arm
