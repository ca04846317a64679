"""take_umbrella_out_of_umbrella_stand (group A): lift the umbrella out of its stand.

RLBench: an open-top umbrella stand ~10 x 10 x 20 cm; a folded umbrella ~7 cm x 25 cm
standing in it, its handle at the top. Success: the umbrella out of the stand's inner
8 x 8 x 10 cm volume (a proximity sensor, negated). Expert: top-down grasp of the handle
-> lift 22.5 cm straight up.

Our stand is a 10 x 10 x 20 cm box of 1 cm walls and floor. The umbrella (meshes in
RLBench) is four coaxial cylinders, 25 cm long: a 3 cm tip, a folded canopy 6 cm across
(7 cm would leave 5 mm to the walls and the umbrella would lean on them), a short shaft
and an 8 cm handle 3 cm across that stands 6 cm above the rim. The inner volume is the
upper 10 cm of the stand's inside (z 0.10 - 0.20): the umbrella passes once it is wholly
above the rim (or outside the stand), not when it is only partly drawn out. The test is
exact on the umbrella's bounding box (each cylinder's box computed from its axis), which
must not overlap the volume.

The stand is drawn within ~0.7 m of the robot's base, beside the resting hand: further
away the Panda cannot lift the umbrella the full 22.5 cm with a top-down hand.
Stand frame: origin on the table at the stand's centre, z up, yaw drawn per episode.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# Top-down hand (TCP z pointing down), fingers closing along the stand's y.
TOP_DOWN = Rotation.from_euler("x", np.pi)


@register_task
class TakeUmbrellaOutOfUmbrellaStand(RigTask):
    NAME = "take_umbrella_out_of_umbrella_stand"
    GROUP = "A"
    VARIATIONS = (("take umbrella out of umbrella stand", "grasping the umbrella by its handle, lift it up and out of the stand",
                   "remove the umbrella from the umbrella stand", "retrieve the umbrella from the stand",
                   "get the umbrella", "lift the umbrella out of the stand"),)
    CONTROL_STEP_BUDGET = 300
    MACRO_STEP_BUDGET = 8  # 1.5 x the most keyframes (5) in 10 expert demos

    STAND_HALF = (0.05, 0.05, 0.10)  # m, outside of the stand
    WALL = 0.01  # m, wall and floor thickness
    # the umbrella's cylinders along its axis, from the tip up: (name, radius, z0, z1) in m
    PARTS = (("tip", 0.004, 0.0, 0.03), ("canopy", 0.03, 0.03, 0.16), ("shaft", 0.006, 0.16, 0.17),
             ("handle", 0.015, 0.17, 0.25))
    UMBRELLA_MASS = 0.25  # kg
    VOLUME_HALF = (0.04, 0.04, 0.05)  # m, the inner 8 x 8 x 10 cm volume
    VOLUME_Z = 0.15  # m, its centre above the table (the upper half of the inside)
    GRASP_BELOW_TOP = 0.025  # m, TCP below the handle's top end
    LIFT = 0.225  # m, the expert's lift (RLBench)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_actor_builder()
        sx, sy, sz = self.STAND_HALF
        w = self.WALL
        pieces = [((sx, sy, w / 2), [0.0, 0.0, w / 2]),  # floor
                  ((w / 2, sy, sz), [sx - w / 2, 0.0, sz]), ((w / 2, sy, sz), [-sx + w / 2, 0.0, sz]),
                  ((sx - w, w / 2, sz), [0.0, sy - w / 2, sz]), ((sx - w, w / 2, sz), [0.0, -sy + w / 2, sz])]
        grey = build.material((0.25, 0.3, 0.35))
        build.add_boxes(b, pieces, grey)
        b.initial_pose = sapien.Pose()
        self.stand = b.build_kinematic(name="umbrella_stand")
        # the umbrella, in its own frame: origin at the tip, axis along z
        u = self.scene.create_actor_builder()
        volume = sum(np.pi * r**2 * (z1 - z0) for _, r, z0, z1 in self.PARTS)
        grip = sapien.physx.PhysxMaterial(1.5, 1.5, 0.0)
        colors = {"tip": (0.7, 0.7, 0.7), "canopy": (0.1, 0.2, 0.55), "shaft": (0.7, 0.7, 0.7), "handle": (0.35, 0.2, 0.1)}
        for name, r, z0, z1 in self.PARTS:
            pose = sapien.Pose(p=[0.0, 0.0, (z0 + z1) / 2], q=build.AXIS_FRAME["z"])  # SAPIEN cylinders run along x
            u.add_cylinder_collision(pose=pose, radius=r, half_length=(z1 - z0) / 2,
                                     density=self.UMBRELLA_MASS / volume, material=grip)
            u.add_cylinder_visual(pose=pose, radius=r, half_length=(z1 - z0) / 2, material=build.material(colors[name]))
        u.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.1])
        self.umbrella = u.build(name="umbrella")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        # to the left or right of the resting hand (20 cm wide, over x 0.1, y 0), > 1 cm
        # clear of it at any yaw; near enough that the hand reaches the end of the lift
        # (stands ~0.75 m from the base left it short)
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        self.frame = sapien.Pose(p=[rng.uniform(-0.05, 0.12), side * rng.uniform(0.18, 0.23), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.pi / 4, np.pi / 4)))
        self.stand.set_pose(self.frame)
        # upright on the stand's floor, its axis through the stand's centre
        self.umbrella.set_pose(self.frame * sapien.Pose(p=[0.0, 0.0, self.WALL + 0.0005]))
        self.umbrella.set_linear_velocity(torch.zeros(1, 3))
        self.umbrella.set_angular_velocity(torch.zeros(1, 3))

    def _umbrella_local(self) -> sapien.Pose:
        p = self.umbrella.pose
        return self.frame.inv() * sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())

    def umbrella_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) corners of the umbrella's bounding box in the stand frame."""
        pose = self._umbrella_local()
        r = Rotation.from_quat([pose.q[1], pose.q[2], pose.q[3], pose.q[0]])
        axis = r.apply([0.0, 0.0, 1.0])
        lows, highs = [], []
        for _, radius, z0, z1 in self.PARTS:
            centre = np.asarray(pose.p) + r.apply([0.0, 0.0, (z0 + z1) / 2])
            # a cylinder's box: half its length along the axis plus its radius across it
            extent = (z1 - z0) / 2 * np.abs(axis) + radius * np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
            lows.append(centre - extent)
            highs.append(centre + extent)
        return np.min(lows, axis=0), np.max(highs, axis=0)

    def evaluate(self):
        low, high = self.umbrella_box()
        v_low = np.array([-self.VOLUME_HALF[0], -self.VOLUME_HALF[1], self.VOLUME_Z - self.VOLUME_HALF[2]])
        v_high = np.array([self.VOLUME_HALF[0], self.VOLUME_HALF[1], self.VOLUME_Z + self.VOLUME_HALF[2]])
        overlaps = bool(np.all(low <= v_high) and np.all(high >= v_low))
        return {"success": torch.tensor([not overlaps]), "umbrella_bottom": torch.tensor([float(low[2])])}

    def failure_detail(self) -> str:
        low, high = self.umbrella_box()
        return (f"umbrella box {np.round(low, 3).tolist()} - {np.round(high, 3).tolist()} (stand frame) overlaps the "
                f"stand's inner volume (top at z {self.VOLUME_Z + self.VOLUME_HALF[2]:.2f})")

    def expert(self):
        local = self._umbrella_local()
        top = np.asarray(local.p) + Rotation.from_quat([local.q[1], local.q[2], local.q[3], local.q[0]]).apply(
            [0.0, 0.0, self.PARTS[-1][3]])
        grasp = top - [0.0, 0.0, self.GRASP_BELOW_TOP]
        to_world = lambda p: build.pose_to_world(self.frame, p, TOP_DOWN)  # noqa: E731
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(to_world(grasp + [0.0, 0.0, 0.10]))
        yield expert.Line(to_world(grasp), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(to_world(grasp + [0.0, 0.0, self.LIFT]))
