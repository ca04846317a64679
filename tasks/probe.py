"""A calibration scene, not a benchmark task: the shared table, robot and camera rig plus
one box of known size and pose. `harness doctor` renders it, and the unprojection test
checks that depth + intrinsics + extrinsics put the box's pixels on the box's surface."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from tasks.base import RigTask


@register_env("ProbeBox-v0", max_episode_steps=50)
class ProbeBox(RigTask):
    NAME = "probe_box"
    VARIATIONS = (("calibration scene",),)
    BOX_HALF_SIZE = (0.06, 0.04, 0.03)  # m
    BOX_POSITION = (0.05, 0.03, 0.03)  # m, resting on the table
    BOX_YAW = np.deg2rad(25.0)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        builder = self.scene.create_actor_builder()
        builder.add_box_collision(half_size=list(self.BOX_HALF_SIZE))
        builder.add_box_visual(half_size=list(self.BOX_HALF_SIZE), material=sapien.render.RenderMaterial(base_color=[0.1, 0.4, 0.9, 1]))
        builder.initial_pose = self.box_pose()
        self.box = builder.build_kinematic(name="probe_box")

    def box_pose(self) -> sapien.Pose:
        half = self.BOX_YAW / 2
        return sapien.Pose(p=list(self.BOX_POSITION), q=[np.cos(half), 0.0, 0.0, np.sin(half)])

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        self.box.set_pose(self.box_pose())
