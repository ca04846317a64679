"""The action space: an absolute TCP pose target (world, wxyz) + gripper reaches the pose
through either controller: ManiSkill's pd_ee_pose (which takes intrinsic XYZ Euler angles
in the root frame), or our inverse kinematics + ManiSkill's pd_joint_pos."""

import gymnasium as gym
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import tasks.probe  # noqa: F401
from harness import control


@pytest.mark.parametrize("controller", control.CONTROLLERS)
def test_tcp_reaches_a_commanded_pose_and_the_gripper_follows(controller):
    env = gym.make("ProbeBox-v0", obs_mode="none", control_mode=controller)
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


@pytest.mark.parametrize("controller", control.CONTROLLERS)
def test_bad_pose_target_is_rejected(controller):
    env = gym.make("ProbeBox-v0", obs_mode="none", control_mode=controller)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="pose target"):
        control.ee_action(env, np.array([0.1, 0.0, np.nan, 1.0, 0.0, 0.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="zero norm"):
        control.ee_action(env, np.array([0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0]), 1.0)
    env.close()


def test_both_controllers_follow_the_same_commands_to_the_same_tcp():
    """The same wobbling pose targets, step by step, under both controllers: the joint
    controller fed by our inverse kinematics tracks like ManiSkill's pose controller."""
    tcps = {}
    for controller in control.CONTROLLERS:
        env = gym.make("ProbeBox-v0", obs_mode="none", control_mode=controller)
        env.reset(seed=0)
        start, path = control.tcp_pose(env), []
        for i in range(60):
            goal = start.copy()
            goal[:3] += [0.04 * np.sin(i / 10), 0.03 * np.sin(i / 7), -0.03 * np.sin(i / 12)]
            env.step(control.ee_action(env, goal, 1.0))
            path.append(control.tcp_pose(env))
        tcps[controller] = np.array(path)
        env.close()
    a, b = tcps["pd_ee_pose"], tcps["pd_joint_pos"]
    assert np.max(np.linalg.norm(a[:, :3] - b[:, :3], axis=1)) < 1e-3
    assert np.min(np.abs(np.sum(a[:, 3:] * b[:, 3:], axis=1))) > np.cos(np.deg2rad(0.5) / 2)


def test_an_unknown_controller_in_the_environment_is_refused():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", "import harness.control"], capture_output=True, text=True,
                       env={"HARNESS_CONTROLLER": "pd_magic", "PATH": ""}, cwd=str(__import__("pathlib").Path(__file__).parents[1]))
    assert r.returncode != 0 and "HARNESS_CONTROLLER='pd_magic'" in r.stderr and "pd_joint_pos" in r.stderr
