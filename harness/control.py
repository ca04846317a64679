"""The action space every policy and the scripted experts share: an absolute end-effector
pose target (world frame, xyz + quaternion wxyz, of the Panda's `panda_hand_tcp`) plus a
gripper openness in [0, 1], turned into ManiSkill `pd_ee_pose` actions.

ManiSkill's absolute `pd_ee_pose` controller takes [xyz in the robot root frame,
intrinsic XYZ Euler angles of the target orientation in that frame, gripper in [-1, 1]].
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

CONTROL_MODE = "pd_ee_pose"
FINGER_OPEN = 0.04  # m per finger at full opening


def _np(x):
    if hasattr(x, "cpu"):
        x = x.cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def quat_wxyz_to_rotation(q) -> Rotation:
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def rotation_to_quat_wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def root_pose(env) -> np.ndarray:
    p = env.unwrapped.agent.robot.pose
    return np.concatenate([_np(p.p)[0], _np(p.q)[0]])


def tcp_pose(env) -> np.ndarray:
    """The current end-effector (TCP) pose in the world, [x, y, z, qw, qx, qy, qz], w >= 0."""
    p = env.unwrapped.agent.tcp.pose
    out = np.concatenate([_np(p.p)[0], _np(p.q)[0]])
    if out[3] < 0:
        out[3:] *= -1
    return out


def gripper_openness(env) -> float:
    """Finger opening in [0, 1] (1 = fully open)."""
    q = _np(env.unwrapped.agent.robot.get_qpos())[0]
    return float(np.clip((q[-1] + q[-2]) / (2 * FINGER_OPEN), 0.0, 1.0))


def ee_action(env, pose_world, gripper: float) -> np.ndarray:
    """The pd_ee_pose action that targets `pose_world` with the given gripper openness."""
    pose_world = np.asarray(pose_world, dtype=np.float64)
    if pose_world.shape != (7,) or not np.all(np.isfinite(pose_world)):
        raise ValueError(f"pose target: expected 7 finite values (xyz + wxyz), got {pose_world}")
    root = root_pose(env)
    r_root = quat_wxyz_to_rotation(root[3:])
    p_local = r_root.inv().apply(pose_world[:3] - root[:3])
    r_local = r_root.inv() * quat_wxyz_to_rotation(pose_world[3:])
    euler = r_local.as_euler("XYZ")
    g = float(np.clip(gripper, 0.0, 1.0)) * 2.0 - 1.0
    return np.concatenate([p_local, euler, [g]]).astype(np.float32)
