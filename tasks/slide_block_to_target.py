"""slide_block_to_target (group A): slide the block onto the target square.

RLBench: a block, a 5.6 cm cube of 0.356 kg, and a flat target square 10 x 10 cm 0.175 m
away from it. Success: the block overlaps a 1 cm box at the target's centre. Expert:
half-closed gripper behind the block -> a 27 cm straight push in contact.

Departures:
- The 1 cm box is a cube standing on the table at the target's centre; overlap is an exact
  oriented-box test (separating axes) between it and the block.
- The 27 cm push starts PUSH_RUN_UP behind the point where the fingers touch the block, so
  that it ends with the block centred on the target (0.175 m of the 0.27 m in contact).

Task frame: origin on the table under the block's start centre, x along the push (block
to target), z up; the frame's yaw is drawn per episode.
"""

from __future__ import annotations

import itertools

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)  # TCP z down, fingers opening along the frame's y


def boxes_overlap(c1, r1: Rotation, h1, c2, r2: Rotation, h2) -> bool:
    """Whether two oriented boxes (centre, rotation, half sizes) intersect: no separating
    axis among the 3 + 3 face normals and the 9 edge cross products."""
    a1, a2 = r1.as_matrix().T, r2.as_matrix().T  # rows: each box's axes in the world
    d = np.asarray(c2, float) - np.asarray(c1, float)
    axes = [*a1, *a2] + [np.cross(u, v) for u, v in itertools.product(a1, a2)]
    for axis in axes:
        n = np.linalg.norm(axis)
        if n < 1e-9:
            continue  # parallel edges: covered by the face normals
        axis = axis / n
        r = np.sum(np.abs(a1 @ axis) * h1) + np.sum(np.abs(a2 @ axis) * h2)
        if abs(d @ axis) > r:
            return False
    return True


@register_task
class SlideBlockToTarget(RigTask):
    NAME = "slide_block_to_target"
    GROUP = "A"
    VARIATIONS = ((
        "slide the block to target", "slide the block onto the target",
        "push the block until it is sitting on top of the target", "slide the block towards the green target",
        "cover the target with the block by pushing the block in its direction",
    ),)
    CONTROL_STEP_BUDGET = 300
    MACRO_STEP_BUDGET = 9  # 1.5 x the most keyframes (6) in 10 expert demos

    BLOCK_HALF = 0.028  # m, 5.6 cm cube
    BLOCK_MASS = 0.356  # kg
    TARGET_HALF = 0.05  # m, the 10 x 10 cm square
    TARGET_DISTANCE = 0.175  # m, block start to target centre
    SUCCESS_HALF = 0.005  # m, the 1 cm box at the target's centre
    PUSH = 0.27  # m, the expert's straight push
    FINGER_HALF_DEPTH = 0.011  # m, finger half-thickness along the push (ManiSkill's Panda)
    PUSH_TCP_Z = 0.02  # m, TCP height in the push: finger ends 1 cm above the table
    APPROACH_Z = 0.10  # m, TCP height above the run-up point before going down
    GRIP_HALF_CLOSED = 0.5  # openness
    # m, world x of the block's start: nearer the robot the run-up point folds the elbow to
    # within 0.2 rad of its limit, where pd_ee_pose drifts off the push line (94% -> see
    # results/expert_check.md); from -0.04 every approach keeps >= 0.38 rad (reach_margin)
    FRAME_X = (-0.04, 0.08)
    PUSH_RUN_UP = PUSH - TARGET_DISTANCE  # m of the push before the fingers touch the block

    # -- scene -------------------------------------------------------------------------
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        h = self.BLOCK_HALF
        self.block = build.box_actor(self.scene, "block", (h, h, h), (0.85, 0.1, 0.1), mass=self.BLOCK_MASS,
                                     pose=sapien.Pose(p=[-1.0, 0.0, h]))
        self.target = build.visual_box(self.scene, "target", (self.TARGET_HALF, self.TARGET_HALF, 0.0005), (0.1, 0.7, 0.2))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.yaw = rng.uniform(-np.deg2rad(40), np.deg2rad(40))
        self.frame = sapien.Pose(p=[rng.uniform(*self.FRAME_X), rng.uniform(-0.15, 0.15), 0.0], q=build.yaw_quat(self.yaw))
        self.block.set_pose(self.frame * sapien.Pose(p=[0.0, 0.0, self.BLOCK_HALF]))
        self.block.set_linear_velocity(torch.zeros(1, 3))
        self.block.set_angular_velocity(torch.zeros(1, 3))
        self.target.set_pose(self.frame * sapien.Pose(p=[self.TARGET_DISTANCE, 0.0, 0.0005]))

    # -- success -----------------------------------------------------------------------
    def _block_pose(self):
        p = self.block.pose
        q = p.q[0].cpu().numpy().astype(np.float64)
        return p.p[0].cpu().numpy().astype(np.float64), Rotation.from_quat([q[1], q[2], q[3], q[0]])

    def _success_box(self):
        """Centre and rotation of the 1 cm box on the table at the target's centre."""
        world = build.pose_to_world(self.frame, [self.TARGET_DISTANCE, 0.0, self.SUCCESS_HALF])
        return world[:3], Rotation.from_quat([world[4], world[5], world[6], world[3]])

    def evaluate(self):
        p, r = self._block_pose()
        c, rc = self._success_box()
        ok = boxes_overlap(p, r, np.full(3, self.BLOCK_HALF), c, rc, np.full(3, self.SUCCESS_HALF))
        return {"success": torch.tensor([ok]), "distance": torch.tensor([float(np.linalg.norm(p[:2] - c[:2]))])}

    def failure_detail(self) -> str:
        p, _ = self._block_pose()
        local = np.asarray((self.frame.inv() * sapien.Pose(p=p.tolist())).p)
        off = local - [self.TARGET_DISTANCE, 0.0, self.BLOCK_HALF]
        return (f"block centre {np.round(off, 3).tolist()} m from the target centre (task frame); "
                f"it must overlap the 1 cm box there")

    # -- expert ------------------------------------------------------------------------
    def expert(self):
        hand = Rotation.from_euler("z", self.yaw) * TOP_DOWN
        to_world = lambda p: expert.with_rotation(build.pose_to_world(self.frame, p)[:3], hand)  # noqa: E731
        touch = -self.BLOCK_HALF - self.FINGER_HALF_DEPTH  # TCP x where the fingers meet the block's back face
        start = touch - self.PUSH_RUN_UP
        yield expert.Grip(self.GRIP_HALF_CLOSED)
        yield expert.Plan(to_world([start, 0.0, self.APPROACH_Z]))
        yield expert.Line(to_world([start, 0.0, self.PUSH_TCP_Z]))
        yield expert.Line(to_world([start + self.PUSH, 0.0, self.PUSH_TCP_Z]), speed=expert.CONTACT_SPEED)
