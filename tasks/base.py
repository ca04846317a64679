"""The scene every task shares: a table whose top is the world's z = 0 plane, a Franka
Panda behind it, and the RLBench camera rig (tasks/rig.py).

A task subclasses `RigTask`, adds its objects in `_load_scene` (after calling
`super()._load_scene`) and places them in `_initialize_episode`.
"""

from __future__ import annotations

import zlib

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.ground import build_ground

from harness import control
from harness.follower import success_of
from tasks import rig

TABLE_SIZE = (1.6, 1.4, 0.05)  # m (x, y, thickness); its top is z = 0
TABLE_CENTER_X = 0.1  # m
FLOOR_Z = -0.75  # m, the floor under the table
# Panda resting configuration (7 arm joints + 2 finger joints), arm above the table.
PANDA_REST_QPOS = np.array([0.0, np.pi / 8, 0.0, -5 * np.pi / 8, 0.0, 3 * np.pi / 4, np.pi / 4, 0.04, 0.04])


class RigTask(BaseEnv):
    """Base of all tasks. A task sets the class attributes below and implements
    `_load_scene`, `_initialize_episode` (drawing from `self.rng`), `evaluate` (exact
    success test, a dict with a boolean "success"), `expert()` and `failure_detail()`.

    Reset with `env.reset(seed=s, options={"variation": v})`: the initial state is a pure
    function of (task, variation, seed).

    Keyword arguments beyond ManiSkill's:

    resolution: square image size of every rig camera (a policy's config image_size).
    camera_perturb_seed: if set, the shoulder cameras are turned as in paper Table 4,
        by angles drawn from this seed (the harness passes the episode seed).
    cameras: which rig cameras to render (default: all four).
    """

    NAME = ""  # task name, e.g. "wipe_desk"
    GROUP = ""  # "A" (paper Table 1) or "B" (paper Table 2, continuous interaction)
    # One list of instruction templates per variation (the variation index is the key).
    VARIATIONS: tuple[tuple[str, ...], ...] = ()
    CONTROL_STEP_BUDGET = 600  # control steps (20 Hz) before an episode is a timeout
    MACRO_STEP_BUDGET = 10  # policy calls before an episode is a timeout
    PLANNER_IGNORE: tuple[str, ...] = ()  # entities the free-move planner may touch
    # Hashes (registry.task_source) of earlier versions of the task's file whose demos this
    # version's equal: edits that changed no scene, expert or success check (a failure
    # message, a comment), each named beside its hash. Demo folders those versions recorded
    # stay usable (harness.demos.record); an edit that changes what a demo holds lists nothing.
    DEMOS_SAME_AS: tuple[str, ...] = ()

    SUPPORTED_ROBOTS = ["panda"]
    SUPPORTED_REWARD_MODES = ["none", "sparse"]

    def __init__(
        self,
        *args,
        robot_uids="panda",
        resolution: int = rig.DEFAULT_RESOLUTION,
        camera_perturb_seed: int | None = None,
        cameras=rig.CAMERA_NAMES,
        **kwargs,
    ):
        if int(resolution) < 16:
            raise ValueError(f"resolution must be at least 16 pixels, got {resolution}")
        self.resolution = int(resolution)
        self.camera_perturb_seed = camera_perturb_seed
        self.camera_names = tuple(cameras)
        kwargs.setdefault("reward_mode", "none")
        kwargs.setdefault("control_mode", control.CONTROL_MODE)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # -- episodes --------------------------------------------------------------------
    def reset(self, seed=None, options=None):
        options = dict(options or {})
        if isinstance(seed, (list, tuple)):  # ManiSkill's own first reset passes a list
            seed = seed[0]
        variation = int(options.get("variation", 0))
        if not 0 <= variation < len(self.VARIATIONS):
            raise ValueError(
                f"{self.NAME}: unknown variation {variation}; it has variations 0..{len(self.VARIATIONS) - 1}"
            )
        if seed is None:
            raise ValueError(f"{self.NAME}: reset needs an episode seed (the initial state is a function of it)")
        self.variation = variation
        self.episode_seed = int(seed)
        self.rng = np.random.default_rng([zlib.crc32(self.NAME.encode()), variation, int(seed)])
        self.instruction = self.VARIATIONS[variation][int(self.rng.integers(len(self.VARIATIONS[variation])))]
        return super().reset(seed=int(seed), options=options)

    #: The cameras get_obs renders, by name; None: every rig camera. The executor sets the
    #: policy's cameras, so a macro step renders only what the policy reads.
    render_cameras: tuple[str, ...] | None = None

    def get_obs(self, info=None, unflattened: bool = False):
        # Between macro steps the harness steps physics without rendering (EVALUATION.md):
        # it sets skip_observation and calls get_obs() itself when the policy needs a view.
        if getattr(self, "skip_observation", False):
            return {}
        return super().get_obs(info, unflattened)

    def capture_sensor_data(self):
        for name, sensor in self._sensors.items():
            if self.render_cameras is None or name in self.render_cameras:
                sensor.capture()

    def _get_obs_sensor_data(self, apply_texture_transforms: bool = True) -> dict:
        if self.render_cameras is None:
            return super()._get_obs_sensor_data(apply_texture_transforms)
        unknown = [c for c in self.render_cameras if c not in self.scene.sensors]
        if unknown:
            raise KeyError(f"render_cameras {unknown}: the rig has {sorted(self.scene.sensors)}")
        every = self.scene.sensors
        self.scene.sensors = {n: s for n, s in every.items() if n in self.render_cameras}
        try:  # ManiSkill reads the texture of every sensor in scene.sensors
            return super()._get_obs_sensor_data(apply_texture_transforms)
        finally:
            self.scene.sensors = every

    def tcp_pose(self) -> np.ndarray:
        """The end-effector (TCP) pose in the world, [x, y, z, qw, qx, qy, qz]."""
        from harness import control

        return control.tcp_pose(self)

    def is_success(self) -> bool:
        return success_of(self.evaluate())

    def failure_detail(self) -> str:
        """Why the success test does not hold right now (for failure reports)."""
        return ""

    def expert(self):
        raise NotImplementedError(f"{type(self).__name__} has no scripted expert")

    # -- sensors -----------------------------------------------------------------------
    @property
    def _default_sensor_configs(self):
        # The wrist camera needs the robot's hand link, which exists only after the agent
        # is loaded; ManiSkill builds sensors after _load_agent, so this is safe.
        hand = self.agent.robot.links_map[rig.WRIST_MOUNT_LINK]
        return rig.camera_configs(self.resolution, hand, self.camera_perturb_seed, self.camera_names)

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([1.0, -0.9, 0.9], [0.0, 0.0, 0.1])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 10)

    # -- scene -------------------------------------------------------------------------
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[rig.ROBOT_BASE_X, 0.0, 0.0]))

    def _load_scene(self, options: dict):
        builder = self.scene.create_actor_builder()
        half = [TABLE_SIZE[0] / 2, TABLE_SIZE[1] / 2, TABLE_SIZE[2] / 2]
        pose = sapien.Pose(p=[TABLE_CENTER_X, 0.0, -half[2]])
        builder.add_box_collision(pose=pose, half_size=half)
        builder.add_box_visual(pose=pose, half_size=half, material=sapien.render.RenderMaterial(base_color=[0.72, 0.6, 0.45, 1]))
        builder.initial_pose = sapien.Pose()
        self.table = builder.build_kinematic(name="table")
        self.ground = build_ground(self.scene, altitude=FLOOR_Z)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self.agent.reset(torch.as_tensor(PANDA_REST_QPOS, dtype=torch.float32))
        self.agent.robot.set_pose(sapien.Pose(p=[rig.ROBOT_BASE_X, 0.0, 0.0]))

    def evaluate(self):
        return {}

    def _get_obs_extra(self, info: dict):
        return {}
