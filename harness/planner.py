"""mplib motion planning for the Panda (the planner of the `act3d_planner` baseline and of
the scripted experts' free moves). Poses given to the planner are in the robot base frame."""

from __future__ import annotations

import functools

PLANNER_MOVE_GROUP = "panda_hand_tcp"


@functools.lru_cache(maxsize=1)
def panda_paths() -> tuple[str, str]:
    from mani_skill.agents.robots.panda.panda import Panda

    urdf = Panda.urdf_path
    return urdf, urdf.replace(".urdf", ".srdf")


def panda_planner(joint_vel_scale: float = 0.9, joint_acc_scale: float = 0.9):
    """An mplib Planner for ManiSkill's Panda (7 arm joints + 2 fingers)."""
    import mplib
    import numpy as np

    urdf, srdf = panda_paths()
    planner = mplib.Planner(urdf=urdf, srdf=srdf, move_group=PLANNER_MOVE_GROUP)
    planner.joint_vel_limits = np.asarray(planner.joint_vel_limits) * joint_vel_scale
    planner.joint_acc_limits = np.asarray(planner.joint_acc_limits) * joint_acc_scale
    return planner
