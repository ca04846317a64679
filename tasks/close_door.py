"""close_door (group B): close the door that stands open.

RLBench: door 91 x 39 x 1.5 cm (height x width x thickness) on a vertical hinge, range
0-30 degrees, starting open; a lever handle. Success: the door joint moved > 25 degrees
(towards closed). Expert: grasp the handle -> arc of radius ~0.34 m about the hinge, 30 deg.

Door frame: origin on the table at the hinge-side bottom of the door opening, x away from
the robot, z up; the door panel extends along +y from the hinge when closed, and opens
towards the robot (positive joint angle about +z).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# The hand approaches the door face (door +x) pitched 20 degrees down, fingers closing
# vertically across the horizontal lever. Columns: the hand's x, y, z in the door frame.
GRASP_ROT = Rotation.from_euler("y", 20, degrees=True) * Rotation.from_matrix(
    [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
)


@register_task
class CloseDoor(RigTask):
    NAME = "close_door"
    GROUP = "B"
    VARIATIONS = (("close the door", "shut the door", "grasp the door handle and close the door"),)
    CONTROL_STEP_BUDGET = 500
    MACRO_STEP_BUDGET = 11  # 1.5 x the most keyframes in 10 expert demos

    HEIGHT, WIDTH, THICKNESS = 0.91, 0.39, 0.015  # m, door panel
    POST = 0.04  # m, frame post/beam cross-section
    MAX_ANGLE = np.deg2rad(30.0)
    SUCCESS_TURN = np.deg2rad(25.0)  # joint must move this far from its start
    LEVER_Z = 0.30  # m, lever height above the table
    LEVER_FROM_HINGE = 0.34  # m, where the hand grasps the lever (arc radius)
    LEVER_STANDOFF = 0.05  # m, lever bar in front of the door face
    LEVER_HALF = (0.0075, 0.06, 0.0075)  # m, horizontal bar along the door width
    HINGE_DAMPING = 0.3

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_articulation_builder()
        frame = b.create_link_builder()
        frame.set_name("frame")
        wood = (0.55, 0.4, 0.28)
        h, w, p = self.HEIGHT, self.WIDTH, self.POST
        for y in (-p / 2 - 0.003, w + p / 2 + 0.003):  # two posts beside the opening
            build.link_box(frame, (p / 2, p / 2, (h + p) / 2), wood, sapien.Pose(p=[p / 2, y, (h + p) / 2]))
        build.link_box(frame, (p / 2, (w + 2 * p) / 2 + 0.003, p / 2), wood, sapien.Pose(p=[p / 2, w / 2, h + p / 2 + 0.003]))
        door = b.create_link_builder(frame)
        door.set_name("door")
        door.set_joint_name("door_hinge")
        in_parent, in_child = build.joint_frames([0.0, 0.0, 0.0], "z")
        door.set_joint_properties("revolute", limits=[[0.0, self.MAX_ANGLE]], pose_in_parent=in_parent,
                                  pose_in_child=in_child, friction=0.0, damping=self.HINGE_DAMPING)
        build.link_box(door, (self.THICKNESS / 2, w / 2 - 0.002, h / 2 - 0.003), (0.8, 0.7, 0.55),
                       sapien.Pose(p=[self.THICKNESS / 2, w / 2, h / 2 + 0.003]), density=200)
        metal = (0.3, 0.3, 0.32)
        ly = self.LEVER_FROM_HINGE - 0.01
        build.link_box(door, self.LEVER_HALF, metal, sapien.Pose(p=[-self.LEVER_STANDOFF, ly, self.LEVER_Z]), density=200)
        build.link_box(door, ((self.LEVER_STANDOFF - 0.0075) / 2, 0.008, 0.008), metal,
                       sapien.Pose(p=[-(self.LEVER_STANDOFF + 0.0075) / 2, ly + self.LEVER_HALF[1] - 0.008, self.LEVER_Z]), density=200)
        b.initial_pose = sapien.Pose()
        self.door = b.build(name="door", fix_root_link=True)
        self.hinge = self.door.active_joints_map["door_hinge"]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.frame = sapien.Pose(p=[rng.uniform(0.31, 0.35), rng.uniform(-0.52, -0.47), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(10), np.deg2rad(10))))
        self.door.set_pose(self.frame)
        self.start_angle = float(rng.uniform(np.deg2rad(27), self.MAX_ANGLE))
        self.door.set_qpos(torch.tensor([[self.start_angle]]))
        self.door.set_qvel(torch.zeros(1, 1))

    def door_angle(self) -> float:
        return float(self.hinge.qpos[0])

    def evaluate(self):
        moved = getattr(self, "start_angle", 0.0) - self.door_angle()
        return {"success": torch.tensor([moved > self.SUCCESS_TURN]), "door_angle": torch.tensor([self.door_angle()])}

    def failure_detail(self) -> str:
        return f"door moved {np.rad2deg(self.start_angle - self.door_angle()):.0f} deg (needs > 25)"

    def expert(self):
        a = self.door_angle()
        door_pose = self.frame * sapien.Pose(q=build.yaw_quat(a))  # the door's frame as it stands
        grasp_local = np.array([-self.LEVER_STANDOFF, self.LEVER_FROM_HINGE, self.LEVER_Z])
        to_world = lambda p: build.pose_to_world(door_pose, p, GRASP_ROT)  # noqa: E731
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(to_world(grasp_local + [-0.10, 0.0, 0.0]))
        yield expert.Line(to_world(grasp_local), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Arc(pivot=np.asarray(self.frame.p, dtype=float), axis=np.array([0.0, 0.0, 1.0]), angle=-(a + np.deg2rad(1.0)))
        yield expert.Grip(1.0)
        yield expert.Line(expert.retreat(self.tcp_pose(), 0.08))
