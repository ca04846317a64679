"""open_box (group B): open the box's lid.

RLBench: box 35 x 25 x 15 cm; lid hinged at the rear top edge, starting closed.
Success: lid joint moved > 90 degrees. Expert: grasp the lid's front edge -> arc of radius
~0.25 m about the hinge, ~100 degrees, the gripper rotating with the lid. We give the front
edge a round bar handle (RLBench's box is a mesh): a bare 12 mm lip slipped out of the
pitched grasp this reach needs, and a hand turning the full 100 degrees with the lid ends
pointing back at the robot, out of the Panda's reach. The fingers cage the bar instead,
and the hand turns 15% of the lid's rotation while the bar turns between them.

Box frame: origin on the table under the middle of the box's front face, x away from the
robot (the box's depth), y along its 35 cm width, z up. The hinge runs along y at the
rear top edge; opening lifts the front edge up and over (positive angle about +y).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# Hand approaching the box front (box +x) pitched 40 degrees down (less leaves the lip out
# of reach for some yaws), fingers closing
# vertically on the lid's lip. Columns: the hand's x, y, z in the box frame.
GRASP_ROT = Rotation.from_euler("y", 40, degrees=True) * Rotation.from_matrix(
    [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
)


@register_task
class OpenBox(RigTask):
    NAME = "open_box"
    GROUP = "B"
    VARIATIONS = (("open box", "open the box lid", "open the box", "grasp the lid and open the box"),)
    CONTROL_STEP_BUDGET = 700  # room for a second try at the lid
    MACRO_STEP_BUDGET = 15  # 1.5 x the most keyframes in 10 expert demos

    DEPTH, WIDTH, HEIGHT = 0.25, 0.35, 0.15  # m, box body
    WALL = 0.01  # m
    LID_THICKNESS = 0.012  # m
    LIP = 0.01  # m, the lid overhangs the front wall by this much
    HANDLE_STANDOFF = 0.025  # m, bar axis in front of the lid's edge
    HANDLE_RADIUS, HANDLE_HALF_LENGTH = 0.006, 0.06  # m, round bar along the lid's width
    CAGE_OPENNESS = 0.22  # finger gap ~ 17.6 mm around the 12 mm bar
    HAND_TURN = 0.15
    SUCCESS_ANGLE = np.deg2rad(90.0)
    OPEN_ANGLE = np.deg2rad(110.0)  # the expert's arc
    MAX_ANGLE = np.deg2rad(150.0)
    HINGE_DAMPING = 0.2

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_articulation_builder()
        body = b.create_link_builder()
        body.set_name("box_body")
        brown = (0.62, 0.45, 0.25)
        d, w, h, t = self.DEPTH, self.WIDTH, self.HEIGHT, self.WALL
        build.link_box(body, (d / 2, w / 2, t / 2), brown, sapien.Pose(p=[d / 2, 0, t / 2]))  # floor
        for x in (t / 2, d - t / 2):  # front and back walls
            build.link_box(body, (t / 2, w / 2, h / 2), brown, sapien.Pose(p=[x, 0, h / 2]))
        for y in (-w / 2 + t / 2, w / 2 - t / 2):  # side walls
            build.link_box(body, (d / 2, t / 2, h / 2), brown, sapien.Pose(p=[d / 2, y, h / 2]))
        lid = b.create_link_builder(body)
        lid.set_name("lid")
        lid.set_joint_name("lid_hinge")
        hinge = [d, 0.0, h]
        in_parent, in_child = build.joint_frames(hinge, "y")
        lid.set_joint_properties("revolute", limits=[[0.0, self.MAX_ANGLE]], pose_in_parent=in_parent,
                                 pose_in_child=in_child, friction=0.0, damping=self.HINGE_DAMPING)
        # lid in the hinge frame: it extends towards the robot (-x), lying on the walls
        lid_len = d + self.LIP
        build.link_box(lid, (lid_len / 2, w / 2, self.LID_THICKNESS / 2), (0.7, 0.52, 0.3),
                       sapien.Pose(p=[-lid_len / 2, 0.0, self.LID_THICKNESS / 2]), density=300)
        bar_x = -lid_len - self.HANDLE_STANDOFF
        metal = (0.3, 0.3, 0.32)
        bar_pose = sapien.Pose(p=[bar_x, 0.0, self.LID_THICKNESS / 2], q=build.AXIS_FRAME["y"])  # cylinder along y
        lid.add_cylinder_collision(pose=bar_pose, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, density=200)
        lid.add_cylinder_visual(pose=bar_pose, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, material=build.material(metal))
        for y in (-0.05, 0.05):
            build.link_box(lid, ((self.HANDLE_STANDOFF - 0.006) / 2, 0.005, 0.005), metal,
                           sapien.Pose(p=[-lid_len - (self.HANDLE_STANDOFF + 0.006) / 2, y, self.LID_THICKNESS / 2]), density=200)
        b.initial_pose = sapien.Pose()
        self.box = b.build(name="box", fix_root_link=True)
        self.hinge = self.box.active_joints_map["lid_hinge"]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        # beside the resting hand and close to the robot: the handle's arc ends ~0.3 m
        # above and beyond the hinge, which must stay within the Panda's reach
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        self.frame = sapien.Pose(p=[rng.uniform(-0.10, -0.05), side * rng.uniform(0.26, 0.30), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(15), np.deg2rad(15))))
        self.box.set_pose(self.frame)
        self.box.set_qpos(torch.zeros(1, 1))
        self.box.set_qvel(torch.zeros(1, 1))

    def lid_angle(self) -> float:
        return float(self.hinge.qpos[0])

    def evaluate(self):
        a = self.lid_angle()
        return {"success": torch.tensor([a > self.SUCCESS_ANGLE]), "lid_angle": torch.tensor([a])}

    def failure_detail(self) -> str:
        return f"lid at {np.rad2deg(self.lid_angle()):.0f} deg (needs > 90)"

    def expert(self):
        # the middle of the handle bar, in the box frame
        lip = np.array([-self.LIP - self.HANDLE_STANDOFF, 0.0, self.HEIGHT + self.LID_THICKNESS / 2])
        to_world = lambda p: build.pose_to_world(self.frame, p, GRASP_ROT)  # noqa: E731
        pivot = build.pose_to_world(self.frame, [self.DEPTH, 0.0, self.HEIGHT])[:3]
        axis = build.pose_to_world(self.frame, [0.0, 0.0, 0.0], Rotation.identity())
        axis = expert.rot(axis).apply([0.0, 1.0, 0.0])
        yield from expert.open_caged_lid(self, lambda d: to_world(lip + d), pivot, axis, 0.08, self.is_success)
