"""The action space every policy and the scripted experts share: an absolute end-effector
pose target (world frame, xyz + quaternion wxyz, of the Panda's `panda_hand_tcp`) plus a
gripper openness in [0, 1], turned into the action of the env's ManiSkill controller.

Two controllers, one interface (`ee_action`); the env is built with `CONTROL_MODE`
(tasks/base.py), set by `HARNESS_CONTROLLER` in the environment:
- `pd_joint_pos` (default): the target in the robot root frame by quaternion algebra, the
  arm's joint targets from the inverse kinematics ManiSkill's pd_ee_pose runs on the CPU
  (`PoseIK`: its pinocchio model and call, from the current joint positions, 100
  iterations, the arm joints active; a failed solve holds the current joints, as there),
  then ManiSkill's joint position controller with the Panda's same PD gains. ~3x cheaper
  per control step than pd_ee_pose, the same TCP to 0.000 mm median on the experts'
  commands, experts and executor checked under it (results/bench/control.md,
  results/expert_check_pd_joint_pos, results/executor_check_pd_joint_pos).
- `pd_ee_pose`: ManiSkill's absolute end-effector pose controller. Its action is [xyz in
  the robot root frame, intrinsic XYZ Euler angles of the target orientation in that frame,
  gripper in [-1, 1]]; it solves the inverse kinematics inside env.step, in small torch ops.
Robot state is read from the PhysX objects directly on the CPU simulator (`_physx`).
"""

from __future__ import annotations

import os

import numpy as np
from scipy.spatial.transform import Rotation

CONTROLLERS = ("pd_ee_pose", "pd_joint_pos")
CONTROL_MODE = os.environ.get("HARNESS_CONTROLLER", "pd_joint_pos")
if CONTROL_MODE not in CONTROLLERS:
    raise ValueError(f"HARNESS_CONTROLLER={CONTROL_MODE!r}: expected one of {', '.join(CONTROLLERS)}")
FINGER_OPEN = 0.04  # m per finger at full opening
IK_ITERATIONS = 100  # as ManiSkill's pd_ee_pose on the CPU
WAYPOINT_HZ = 10.0  # segments are followed at the paper's 10 Hz
# The Panda's Cartesian velocity limits (Franka's published FCI limits for the end effector).
TCP_SPEED_LIMIT = 1.7  # m/s
TCP_ROTATION_SPEED_LIMIT = 2.5  # rad/s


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


def _physx(entity):
    """The single PhysX object behind a ManiSkill articulation or link when the scene runs
    on the CPU (one env), read directly: ManiSkill's batched torch accessors cost ~0.3 ms a
    pose on this CPU, the PhysX call ~10 us. None on the GPU simulator, whose per-object
    state is not kept up to date; callers then use the torch accessor."""
    objs = getattr(entity, "_objs", None)
    scene = getattr(entity, "scene", None)
    if objs is None or len(objs) != 1 or scene is None or getattr(scene, "gpu_sim_enabled", True):
        return None
    return objs[0]


def _pose7(p) -> np.ndarray:
    return np.concatenate([np.asarray(p.p, dtype=np.float64), np.asarray(p.q, dtype=np.float64)])


def qpos(env) -> np.ndarray:
    """The robot's joint positions (arm joints, then the two fingers), float64."""
    robot = env.unwrapped.agent.robot
    a = _physx(robot)
    return np.asarray(a.get_qpos(), dtype=np.float64) if a is not None else _np(robot.get_qpos())[0]


def qvel(env) -> np.ndarray:
    """The robot's joint velocities, in qpos's order."""
    robot = env.unwrapped.agent.robot
    a = _physx(robot)
    return np.asarray(a.get_qvel(), dtype=np.float64) if a is not None else _np(robot.get_qvel())[0]


ARM_JOINTS = 7  # the Panda's arm joints lead qpos and qvel; the two fingers follow

_SPEED_LIMITS: dict[str, np.ndarray] = {}


def arm_speed_limits(env) -> np.ndarray:
    """The velocity limits (rad/s) of the arm joints, in qpos order, as the robot's URDF
    declares them (the Panda's: 2.175 rad/s for joints 1-4, 2.61 for 5-7)."""
    import xml.etree.ElementTree as ET

    agent = env.unwrapped.agent
    path = agent.urdf_path
    names = [j.name for j in agent.robot.get_active_joints()][:ARM_JOINTS]
    key = f"{path}:{','.join(names)}"
    if key not in _SPEED_LIMITS:
        declared = {j.get("name"): j.find("limit") for j in ET.parse(path).getroot().iter("joint")}
        missing = [n for n in names if declared.get(n) is None or declared[n].get("velocity") is None]
        if missing:
            raise ValueError(f"{path}: no velocity limit for the arm joints {missing}")
        _SPEED_LIMITS[key] = np.array([float(declared[n].get("velocity")) for n in names])
    return _SPEED_LIMITS[key]


def root_pose(env) -> np.ndarray:
    robot = env.unwrapped.agent.robot
    a = _physx(robot)
    if a is not None:
        return _pose7(a.get_root_pose())
    p = robot.pose
    return np.concatenate([_np(p.p)[0], _np(p.q)[0]])


def tcp_pose(env) -> np.ndarray:
    """The current end-effector (TCP) pose in the world, [x, y, z, qw, qx, qy, qz], w >= 0."""
    tcp = env.unwrapped.agent.tcp
    link = _physx(tcp)
    if link is not None:
        out = _pose7(link.get_entity_pose())
    else:
        p = tcp.pose
        out = np.concatenate([_np(p.p)[0], _np(p.q)[0]])
    if out[3] < 0:
        out[3:] *= -1
    return out


def gripper_openness(env) -> float:
    """Finger opening in [0, 1] (1 = fully open)."""
    q = qpos(env)
    return float(np.clip((q[-1] + q[-2]) / (2 * FINGER_OPEN), 0.0, 1.0))


def rotation_angle_deg(q1, q2):
    """The rotation angle (degrees) between wxyz quaternions, q and -q alike; over the last
    axis, so (N, 4) arrays give N angles."""
    dot = np.clip(np.abs(np.sum(np.asarray(q1, dtype=np.float64) * np.asarray(q2, dtype=np.float64), axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def _q_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _q_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _q_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q (wxyz)."""
    w, x, y, z = (float(c) for c in q)
    vx, vy, vz = (float(c) for c in v)
    # t = 2 u x v, then v + w t + u x t (u = the vector part), as scalars: np.cross on
    # 3-vectors costs more than the rest of the conversion
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array([vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)])


class PoseIK:
    """TCP pose in the robot root frame -> arm joint targets, by the inverse kinematics
    ManiSkill's pd_ee_pose runs on the CPU (its Kinematics object: the same pinocchio model,
    link, active-joint mask and initial joint positions), without its torch glue."""

    def __init__(self, env):
        from mani_skill.agents.controllers.utils.kinematics import Kinematics

        agent = env.unwrapped.agent
        arm = agent.controller.controllers["arm"]
        self.kinematics = Kinematics(agent.urdf_path, agent.ee_link_name, agent.robot, arm.active_joint_indices)
        self.env = env
        self.active = np.asarray(self.kinematics.pmodel_active_joint_indices.cpu())
        self.controlled = np.asarray(self.kinematics.pmodel_controlled_joint_indices.cpu())

    @staticmethod
    def of(env) -> "PoseIK":
        u = env.unwrapped
        ik = getattr(u, "_harness_pose_ik", None)
        if ik is None:
            ik = u._harness_pose_ik = PoseIK(env)
        return ik

    def joint_targets(self, p_local: np.ndarray, q_local_wxyz: np.ndarray) -> np.ndarray:
        import sapien

        q0 = qpos(self.env)
        k = self.kinematics
        result, success, _ = k.pmodel.compute_inverse_kinematics(
            k.end_link_idx, sapien.Pose(p_local, q_local_wxyz), initial_qpos=q0[self.active],
            active_qmask=k.qmask, max_iterations=IK_ITERATIONS)
        # pd_ee_pose holds the current joints when the solve fails
        return (result if success else q0[self.active])[self.controlled]


def ee_action(env, pose_world, gripper: float) -> np.ndarray:
    """The action of the env's controller that targets `pose_world` with the given
    gripper openness."""
    pose_world = np.asarray(pose_world, dtype=np.float64)
    if pose_world.shape != (7,) or not np.all(np.isfinite(pose_world)):
        raise ValueError(f"pose target: expected 7 finite values (xyz + wxyz), got {pose_world}")
    if np.linalg.norm(pose_world[3:]) < 1e-9:
        raise ValueError(f"pose target: the quaternion (wxyz) has zero norm: {pose_world}")
    root = root_pose(env)
    g = float(np.clip(gripper, 0.0, 1.0)) * 2.0 - 1.0
    mode = env.unwrapped.control_mode
    if mode == "pd_ee_pose":
        r_root = quat_wxyz_to_rotation(root[3:])
        p_local = r_root.inv().apply(pose_world[:3] - root[:3])
        r_local = r_root.inv() * quat_wxyz_to_rotation(pose_world[3:])
        return np.concatenate([p_local, r_local.as_euler("XYZ"), [g]]).astype(np.float32)
    if mode == "pd_joint_pos":
        # the target in the root frame by plain quaternion algebra (scipy's Rotation objects
        # cost more than the inverse kinematics)
        inv_root = _q_conj(root[3:])
        p_local = _q_rotate(inv_root, pose_world[:3] - root[:3])
        q_local = _q_mul(inv_root, pose_world[3:] / np.linalg.norm(pose_world[3:]))
        return np.append(PoseIK.of(env).joint_targets(p_local, q_local), g).astype(np.float32)
    raise ValueError(f"control mode {mode!r}: harness.control drives {', '.join(CONTROLLERS)}")
