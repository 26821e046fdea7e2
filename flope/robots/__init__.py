"""Simulated robots: a UR5 and a six-arm StickBug-like robot with eye-in-hand RGB-D cameras,
library kinematics (roboticstoolbox-python), a pollinator tip, and the world they act in.

    from flope.robots import make_robot, SimWorld
    arms = make_robot("ur5")            # [Arm]; "stickbug" -> six arms
"""

from .arm import Arm, ArmTiming, eye_in_hand_mount
from .world import Frame, SimWorld, WorldConfig

ROBOTS = ("ur5", "stickbug")


def make_robot(name: str, **kw) -> list[Arm]:
    """The arms of robot ``name`` ("ur5": one arm; "stickbug": six)."""
    if name == "ur5":
        from .ur5 import make_ur5
        return [make_ur5(**kw)]
    if name == "stickbug":
        from .stickbug import make_stickbug
        return make_stickbug(**kw)
    raise ValueError(f"unknown robot {name!r}; choose one of {ROBOTS}")


__all__ = ["Arm", "ArmTiming", "Frame", "SimWorld", "WorldConfig", "make_robot", "eye_in_hand_mount", "ROBOTS"]
