"""open_oven (group B): open the oven door.

RLBench: body ~43 x 57 x 60 cm; a door on a bottom hinge, 0-90 degrees, starting closed; a
bar handle at z 0.40. Success: the door nearly fully open (it touches a zone low in front)
and the gripper empty. Expert: grasp the handle -> arc of radius ~0.30 m down ~50 degrees
-> release -> push the door down.

We replace the contact zone by its joint equivalent (door past 80 degrees) and give the
hinge a spring that holds the door near 45 degrees against gravity, so a released door
does not fall open by itself: the push is needed, as in RLBench. The handle is round and
caged by the fingers (the hand cannot turn with a door whose inner face ends pointing up).

Oven frame: origin on the table under the middle of the door's hinge line, x into the
oven (away from the robot), z up; the door opens towards the robot about -y.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# Hand approaching the door (oven +x) pitched 30 degrees down, fingers closing vertically.
GRASP_ROT = Rotation.from_euler("y", 30, degrees=True) * Rotation.from_matrix(
    [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
)
TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)


@register_task
class OpenOven(RigTask):
    NAME = "open_oven"
    GROUP = "B"
    VARIATIONS = (("open the oven", "open the oven door", "grasp the handle and open the oven door"),)
    CONTROL_STEP_BUDGET = 600
    MACRO_STEP_BUDGET = 21  # 1.5 x the most keyframes in 10 expert demos

    DEPTH, WIDTH, HEIGHT = 0.43, 0.57, 0.60  # m, body
    FOOT = 0.04  # m, the door's hinge line above the table
    DOOR_HEIGHT, DOOR_THICKNESS = 0.40, 0.02  # m
    HANDLE_Z = 0.40  # m above the table (RLBench)
    HANDLE_STANDOFF = 0.04  # m, bar axis in front of the door face
    HANDLE_RADIUS, HANDLE_HALF_LENGTH = 0.007, 0.15  # m
    CAGE_OPENNESS = 0.24
    PULL_ANGLE = np.deg2rad(52.0)  # the expert's arc
    SUCCESS_ANGLE = np.deg2rad(80.0)
    SPRING = 1.9  # N m / rad towards closed: with the ~1.1 kg door, balanced near 50 degrees
    HINGE_DAMPING = 1.0

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_articulation_builder()
        body = b.create_link_builder()
        body.set_name("oven_body")
        dark = (0.2, 0.2, 0.22)
        build.link_box(body, (self.DEPTH / 2, self.WIDTH / 2, self.HEIGHT / 2), dark,
                       sapien.Pose(p=[self.DOOR_THICKNESS + self.DEPTH / 2, 0.0, self.HEIGHT / 2]))
        door = b.create_link_builder(body)
        door.set_name("oven_door")
        door.set_joint_name("door_hinge")
        # joint about -y: positive angle tips the door's top towards the robot
        q = build.quat_wxyz(Rotation.from_euler("z", -90, degrees=True))
        door.set_joint_properties("revolute", limits=[[0.0, np.pi / 2]],
                                  pose_in_parent=sapien.Pose(p=[0.0, 0.0, self.FOOT], q=q), pose_in_child=sapien.Pose(q=q),
                                  friction=0.0, damping=self.HINGE_DAMPING)
        build.link_box(door, (self.DOOR_THICKNESS / 2, self.WIDTH / 2 - 0.01, self.DOOR_HEIGHT / 2), (0.5, 0.5, 0.52),
                       sapien.Pose(p=[self.DOOR_THICKNESS / 2, 0.0, self.DOOR_HEIGHT / 2]), density=250)
        hz = self.HANDLE_Z - self.FOOT
        bar = sapien.Pose(p=[-self.HANDLE_STANDOFF, 0.0, hz], q=build.AXIS_FRAME["y"])
        door.add_cylinder_collision(pose=bar, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, density=200)
        door.add_cylinder_visual(pose=bar, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, material=build.material((0.8, 0.8, 0.82)))
        for y in (-0.13, 0.13):
            build.link_box(door, (self.HANDLE_STANDOFF / 2, 0.006, 0.006), (0.8, 0.8, 0.82),
                           sapien.Pose(p=[-self.HANDLE_STANDOFF / 2, y, hz]), density=200)
        b.initial_pose = sapien.Pose()
        self.oven = b.build(name="oven", fix_root_link=True)
        self.hinge = self.oven.active_joints_map["door_hinge"]
        self.hinge.set_drive_properties(stiffness=self.SPRING, damping=self.HINGE_DAMPING)
        self.hinge.set_drive_target(0.0)
        self.door_link = self.oven.links_map["oven_door"]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.frame = sapien.Pose(p=[rng.uniform(0.26, 0.32), rng.uniform(-0.12, 0.12), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(15), np.deg2rad(15))))
        self.oven.set_pose(self.frame)
        self.oven.set_qpos(torch.zeros(1, 1))
        self.oven.set_qvel(torch.zeros(1, 1))

    def door_angle(self) -> float:
        return float(self.hinge.qpos[0])

    def evaluate(self):
        a = self.door_angle()
        # the contact query only where it decides (it costs more than the physics step)
        ok = a > self.SUCCESS_ANGLE and not bool(self.agent.is_grasping(self.door_link)[0])
        return {"success": torch.tensor([ok]), "door_angle": torch.tensor([a])}

    def failure_detail(self) -> str:
        return f"door at {np.rad2deg(self.door_angle()):.0f} deg (needs > 80 with the gripper empty)"

    def expert(self):
        handle = np.array([-self.HANDLE_STANDOFF, 0.0, self.HANDLE_Z])
        to_world = lambda p, r=GRASP_ROT: build.pose_to_world(self.frame, p, r)  # noqa: E731
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(to_world(handle + [-0.10, 0.0, 0.0]))
        yield expert.Line(to_world(handle), speed=expert.CONTACT_SPEED)
        yield expert.Grip(self.CAGE_OPENNESS)
        pivot = build.pose_to_world(self.frame, [0.0, 0.0, self.FOOT])[:3]
        axis = expert.rot(build.pose_to_world(self.frame, [0.0, 0.0, 0.0])).apply([0.0, -1.0, 0.0])
        yield expert.Arc(pivot=pivot, axis=axis, angle=self.PULL_ANGLE, hand_turn=0.0)
        yield expert.Grip(1.0)
        # out of the handle, back in front of the door's top edge, up, over the door, then
        # press its inner face down (explicit waypoints: a planned path from under the
        # handle tended to sweep the door shut)
        yield expert.Line(expert.retreat(self.tcp_pose(), 0.06))
        a = self.door_angle()
        h = self.DOOR_HEIGHT
        edge_x, edge_z = -h * np.sin(a), self.FOOT + h * np.cos(a)
        here = self.frame.inv() * sapien.Pose(p=self.tcp_pose()[:3])
        yield expert.Line(to_world([edge_x - 0.15, here.p[1], here.p[2]]))
        yield expert.Grip(0.0, steps=5)
        yield expert.Line(to_world([edge_x - 0.15, 0.0, edge_z + 0.15], TOP_DOWN))
        top = self.DOOR_HEIGHT - 0.16  # along the door, from the hinge: clear of its top edge
        press_local = lambda ang, lift: np.array([-top * np.sin(ang) + self.DOOR_THICKNESS * np.cos(ang), 0.0,  # noqa: E731
                                                  self.FOOT + top * np.cos(ang) + lift])
        yield expert.Line(to_world(press_local(a, 0.08), TOP_DOWN))
        yield expert.Line(to_world(press_local(a, 0.015), TOP_DOWN), speed=expert.CONTACT_SPEED)
        yield expert.Arc(pivot=pivot, axis=axis, angle=np.deg2rad(88.0) - a, hand_turn=0.0)
        yield expert.Line(self.tcp_pose() + np.r_[0.0, 0.0, 0.10, np.zeros(4)])
