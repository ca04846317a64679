"""open_fridge (group B): open the fridge's top door.

RLBench: body 24.6 x 34.6 x 95.6 cm (depth x width x height); a top door 54.5 cm tall and
a bottom door, on vertical hinges with range 0-90 degrees; vertical bar handles.
Success: top door opened > 70 degrees. Expert: grasp the top handle -> arc of radius
~0.32 m about the hinge, ~80 degrees, the hand's yaw following the door.

Fridge frame: origin on the table under the middle of the door plane, x into the fridge
(away from the robot), z up; the hinges run along the fridge's -y edge.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# The hand approaches along fridge +x pitched 20 degrees down (a level approach at this
# height puts the Panda's wrist joint at its limit), fingers closing along fridge y.
# Matrix columns: the hand's x, y, z axes in the fridge frame.
GRASP_ROT = build.front_grasp(np.deg2rad(20.0))


@register_task
class OpenFridge(RigTask):
    NAME = "open_fridge"
    GROUP = "B"
    VARIATIONS = (("open the fridge", "grip the handle and slide the fridge door open", "open the fridge door"),)
    CONTROL_STEP_BUDGET = 700
    MACRO_STEP_BUDGET = 14  # 1.5 x the most keyframes in 10 expert demos

    DEPTH, WIDTH, HEIGHT = 0.246, 0.346, 0.956  # m, body
    TOP_DOOR_HEIGHT = 0.545  # m
    DOOR_THICKNESS = 0.02  # m
    DOOR_GAP = 0.005  # m between the doors
    HANDLE_HALF = (0.0075, 0.0075, 0.11)  # m, vertical bar
    HANDLE_STANDOFF = 0.05  # m, bar centre in front of the door face
    HANDLE_FROM_HINGE = 0.32  # m, bar axis from the hinge line (the arc radius)
    HANDLE_Z = 0.56  # m, bar centre above the table (middle-low on the top door)
    SUCCESS_ANGLE = np.deg2rad(70.0)
    OPEN_ANGLE = np.deg2rad(82.0)  # the expert's arc
    HINGE_DAMPING = 0.3

    # -- scene -------------------------------------------------------------------------
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_articulation_builder()
        body = b.create_link_builder()
        body.set_name("body")
        white = (0.92, 0.92, 0.95)
        build.link_box(body, (self.DEPTH / 2, self.WIDTH / 2, self.HEIGHT / 2), white,
                       sapien.Pose(p=[self.DEPTH / 2, 0.0, self.HEIGHT / 2]))
        bottom_height = self.HEIGHT - self.TOP_DOOR_HEIGHT - self.DOOR_GAP
        for name, z0, h in (("top", bottom_height + self.DOOR_GAP, self.TOP_DOOR_HEIGHT), ("bottom", 0.0, bottom_height)):
            door = b.create_link_builder(body)
            door.set_name(f"{name}_door")
            door.set_joint_name(f"{name}_door_hinge")
            hinge = [-self.DOOR_THICKNESS, -self.WIDTH / 2, 0.0]  # front-left edge, seen from the robot
            in_parent, in_child = build.joint_frames(hinge, "z")
            door.set_joint_properties("revolute", limits=[[0.0, np.pi / 2]], pose_in_parent=in_parent,
                                      pose_in_child=in_child, friction=0.0, damping=self.HINGE_DAMPING)
            # door plate, in the hinge frame (x into the fridge, y along the door)
            build.link_box(door, (self.DOOR_THICKNESS / 2, self.WIDTH / 2, h / 2), white,
                           sapien.Pose(p=[self.DOOR_THICKNESS / 2, self.WIDTH / 2, z0 + h / 2]), density=200)
            hz = self.HANDLE_Z if name == "top" else bottom_height - 0.15
            hy = self.HANDLE_FROM_HINGE
            gray = (0.35, 0.35, 0.38)
            build.link_box(door, self.HANDLE_HALF, gray, sapien.Pose(p=[-self.HANDLE_STANDOFF, hy, hz]), density=200)
            for dz in (-0.085, 0.085):  # the bar's two posts
                build.link_box(door, ((self.HANDLE_STANDOFF - 0.0075) / 2, 0.006, 0.006), gray,
                               sapien.Pose(p=[-(self.HANDLE_STANDOFF + 0.0075) / 2, hy, hz + dz]), density=200)
        b.initial_pose = sapien.Pose()
        self.fridge = b.build(name="fridge", fix_root_link=True)
        self.top_hinge = self.fridge.active_joints_map["top_door_hinge"]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        x, y = rng.uniform(0.20, 0.26), rng.uniform(-0.05, 0.12)  # clear of the resting hand
        yaw = rng.uniform(-np.deg2rad(15), np.deg2rad(15))
        self.frame = sapien.Pose(p=[x, y, 0.0], q=build.yaw_quat(yaw))
        self.fridge.set_pose(self.frame)
        self.fridge.set_qpos(torch.zeros(1, 2))
        self.fridge.set_qvel(torch.zeros(1, 2))

    # -- success -----------------------------------------------------------------------
    def door_angle(self) -> float:
        return float(self.top_hinge.qpos[0])

    def evaluate(self):
        angle = self.door_angle()
        return {"success": torch.tensor([angle > self.SUCCESS_ANGLE]), "door_angle": torch.tensor([angle])}

    def failure_detail(self) -> str:
        return f"top door at {np.rad2deg(self.door_angle()):.0f} deg (needs > {np.rad2deg(self.SUCCESS_ANGLE):.0f})"

    # -- expert ------------------------------------------------------------------------
    def expert(self):
        handle = np.array([-self.DOOR_THICKNESS - self.HANDLE_STANDOFF, -self.WIDTH / 2 + self.HANDLE_FROM_HINGE, self.HANDLE_Z])
        hinge = np.array([-self.DOOR_THICKNESS, -self.WIDTH / 2, 0.0])
        to_world = lambda p: build.pose_to_world(self.frame, p, GRASP_ROT)  # noqa: E731
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(to_world(handle + [-0.10, 0.0, 0.0]))
        yield expert.Line(to_world(handle), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        pivot = build.pose_to_world(self.frame, hinge)[:3]
        yield expert.Arc(pivot=pivot, axis=np.array([0.0, 0.0, 1.0]), angle=self.OPEN_ANGLE)
        yield expert.Grip(1.0)
        yield expert.Line(expert.retreat(self.tcp_pose(), 0.08))
