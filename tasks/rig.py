"""The RLBench camera rig shared by every task (paper appendix 7.3), and the
shoulder-camera perturbation of paper Table 4.

World frame = the RLBench task frame: origin on the table top at the task root, x away
from the robot, z up. The Panda base sits ROBOT_BASE_X behind the origin.

Static cameras are placed by (eye, look-at) pairs. RLBench's exact camera poses are not
in TASKS.md; these reproduce their role: the shoulder cameras stand above and beside the
robot's shoulders looking down at the workspace, the front camera faces the robot, the
wrist camera rides on the hand looking along the fingers.
"""

from __future__ import annotations

import dataclasses

import numpy as np

ROBOT_BASE_X = -0.52  # m, Panda base behind the task origin (TASKS.md)
WORKSPACE_LOOK_AT = (0.10, 0.0, 0.05)  # m, what the shoulder cameras look at

CAMERA_NAMES = ("left_shoulder", "right_shoulder", "wrist", "front")
SHOULDER_CAMERAS = ("left_shoulder", "right_shoulder")

DEFAULT_RESOLUTION = 128  # square images unless a policy asks for others (its config image_size: the cpu preset's)
FOV = np.deg2rad(60.0)  # vertical field of view of the static cameras
WRIST_FOV = np.deg2rad(75.0)
NEAR, FAR = 0.01, 10.0  # m

# Perturbation of paper Table 4: each shoulder camera turns about the vertical axis
# through the look-at point by an angle drawn uniformly from this range (either sign).
PERTURB_DEGREES = (20.0, 30.0)


@dataclasses.dataclass(frozen=True)
class StaticCamera:
    name: str
    eye: tuple[float, float, float]
    look_at: tuple[float, float, float]


STATIC_CAMERAS = {
    "left_shoulder": StaticCamera("left_shoulder", (ROBOT_BASE_X + 0.17, 0.50, 0.80), WORKSPACE_LOOK_AT),
    "right_shoulder": StaticCamera("right_shoulder", (ROBOT_BASE_X + 0.17, -0.50, 0.80), WORKSPACE_LOOK_AT),
    "front": StaticCamera("front", (1.05, 0.0, 0.55), (-0.15, 0.0, 0.20)),
}

# The wrist camera in the frame of the Panda's `panda_hand` link (z = approach direction):
# 5 cm off the hand centre, looking along +z (a SAPIEN camera looks along its local +x).
WRIST_MOUNT_LINK = "panda_hand"
WRIST_OFFSET = (0.05, 0.0, 0.0)
WRIST_QUAT_WXYZ = (np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0)  # rotate camera +x onto hand +z


def perturbation_angles(seed: int) -> dict[str, float]:
    """Yaw (radians) applied to each shoulder camera for an episode seed; a pure function
    of the seed so that every method sees the same perturbed views."""
    rng = np.random.default_rng([0x7AB1E4, int(seed)])
    out = {}
    for name in SHOULDER_CAMERAS:
        magnitude = rng.uniform(*PERTURB_DEGREES)
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        out[name] = float(np.deg2rad(sign * magnitude))
    return out


def perturbed_eye(camera: StaticCamera, yaw: float) -> tuple[float, float, float]:
    """The eye turned by `yaw` about the vertical axis through the look-at point."""
    eye = np.asarray(camera.eye, dtype=float)
    target = np.asarray(camera.look_at, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    rel = eye - target
    turned = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
    return tuple(float(v) for v in target + turned)


def camera_configs(resolution: int, wrist_mount, perturb_seed: int | None = None, cameras=CAMERA_NAMES):
    """ManiSkill CameraConfigs for the rig. `wrist_mount` is the hand link to ride on;
    `perturb_seed` (an episode seed) turns the shoulder cameras for paper Table 4."""
    import sapien
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils

    unknown = [c for c in cameras if c not in CAMERA_NAMES]
    if unknown:
        raise ValueError(f"unknown camera(s) {unknown}; the rig has {list(CAMERA_NAMES)}")
    angles = perturbation_angles(perturb_seed) if perturb_seed is not None else {}
    configs = []
    for name in cameras:
        if name == "wrist":
            pose = sapien.Pose(p=list(WRIST_OFFSET), q=list(WRIST_QUAT_WXYZ))
            configs.append(
                CameraConfig("wrist", pose, resolution, resolution, WRIST_FOV, NEAR, FAR, mount=wrist_mount)
            )
            continue
        cam = STATIC_CAMERAS[name]
        eye = perturbed_eye(cam, angles[name]) if name in angles else cam.eye
        pose = sapien_utils.look_at(list(eye), list(cam.look_at))
        configs.append(CameraConfig(name, pose, resolution, resolution, FOV, NEAR, FAR))
    return configs
