"""The action space: an absolute TCP pose target (world, wxyz) + gripper reaches the pose
through ManiSkill's pd_ee_pose (which takes intrinsic XYZ Euler angles in the root frame)."""

import gymnasium as gym
import numpy as np
from scipy.spatial.transform import Rotation

import tasks.probe  # noqa: F401
from harness import control


def test_tcp_reaches_a_commanded_pose_and_the_gripper_follows():
    env = gym.make("ProbeBox-v0", obs_mode="none")
    env.reset(seed=0)
    start = control.tcp_pose(env)
    turn = Rotation.from_euler("zx", [30, 15], degrees=True)
    goal = np.concatenate([start[:3] + [0.05, 0.05, -0.05], control.rotation_to_quat_wxyz(turn * control.quat_wxyz_to_rotation(start[3:]))])
    for _ in range(40):
        env.step(control.ee_action(env, goal, 0.0))
    reached = control.tcp_pose(env)
    assert np.linalg.norm(reached[:3] - goal[:3]) < 0.005
    angle = (control.quat_wxyz_to_rotation(reached[3:]).inv() * control.quat_wxyz_to_rotation(goal[3:])).magnitude()
    assert np.rad2deg(angle) < 1.0
    assert control.gripper_openness(env) < 0.05
    for _ in range(15):
        env.step(control.ee_action(env, goal, 1.0))
    assert control.gripper_openness(env) > 0.95
    env.close()


def test_bad_pose_target_is_rejected():
    env = gym.make("ProbeBox-v0", obs_mode="none")
    env.reset(seed=0)
    import pytest

    with pytest.raises(ValueError, match="pose target"):
        control.ee_action(env, np.array([0.1, 0.0, np.nan, 1.0, 0.0, 0.0, 0.0]), 1.0)
    env.close()
