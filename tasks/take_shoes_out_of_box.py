"""take_shoes_out_of_box (group B): open the shoe box and take both shoes out.

RLBench's geometry was not found; our design: a shoe box 24 x 36 x 10 cm (depth x width x
height) with a lid hinged at its rear top edge (a round bar handle on its front edge, as in
open_box), two shoes (14 x 6 x 6 cm boxes, 0.15 kg) lying side by side inside. Success:
both shoes out of the box and resting on the table, the gripper empty. Expert: open the
lid by its edge (arc) -> lift each shoe out and place it on the table beside the box.

Box frame: origin on the table under the middle of the box's front face, x away from the
robot, z up; the hinge runs along y at the rear top edge.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

LID_GRASP = Rotation.from_euler("y", 40, degrees=True) * Rotation.from_matrix([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)  # fingers closing along world y


@register_task
class TakeShoesOutOfBox(RigTask):
    NAME = "take_shoes_out_of_box"
    GROUP = "B"
    VARIATIONS = (("take shoes out of box", "open the shoe box and take the shoes out", "put the shoes found inside the box on the table"),)
    CONTROL_STEP_BUDGET = 1500  # room for a second try at the lid
    MACRO_STEP_BUDGET = 42  # 1.5 x the most keyframes in 10 expert demos

    DEPTH, WIDTH, HEIGHT, WALL = 0.24, 0.36, 0.10, 0.008  # m
    LID_THICKNESS, LIP = 0.01, 0.01  # m
    HANDLE_STANDOFF, HANDLE_RADIUS, HANDLE_HALF_LENGTH = 0.025, 0.006, 0.05  # m
    CAGE_OPENNESS, HAND_TURN = 0.22, 0.15
    OPEN_ANGLE, MAX_ANGLE = np.deg2rad(115.0), np.deg2rad(150.0)
    SHOE_HALF = (0.07, 0.03, 0.03)  # m: length along the box depth (x), width, height
    SHOE_MASS = 0.15  # kg
    SHOE_Y = 0.07  # m, each shoe's centre off the box's middle
    ON_TABLE_Z = 0.05  # m, a shoe's centre below this rests on the table

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_articulation_builder()
        body = b.create_link_builder()
        body.set_name("shoebox")
        card = (0.85, 0.8, 0.7)
        d, w, h, t = self.DEPTH, self.WIDTH, self.HEIGHT, self.WALL
        build.link_box(body, (d / 2, w / 2, t / 2), card, sapien.Pose(p=[d / 2, 0, t / 2]))
        for x in (t / 2, d - t / 2):
            build.link_box(body, (t / 2, w / 2, h / 2), card, sapien.Pose(p=[x, 0, h / 2]))
        for y in (-w / 2 + t / 2, w / 2 - t / 2):
            build.link_box(body, (d / 2, t / 2, h / 2), card, sapien.Pose(p=[d / 2, y, h / 2]))
        lid = b.create_link_builder(body)
        lid.set_name("shoebox_lid")
        lid.set_joint_name("lid_hinge")
        in_parent, in_child = build.joint_frames([d, 0.0, h], "y")
        lid.set_joint_properties("revolute", limits=[[0.0, self.MAX_ANGLE]], pose_in_parent=in_parent,
                                 pose_in_child=in_child, friction=0.0, damping=0.2)
        lid_len = d + self.LIP
        build.link_box(lid, (lid_len / 2, w / 2, self.LID_THICKNESS / 2), (0.9, 0.3, 0.25),
                       sapien.Pose(p=[-lid_len / 2, 0.0, self.LID_THICKNESS / 2]), density=300)
        bar = sapien.Pose(p=[-lid_len - self.HANDLE_STANDOFF, 0.0, self.LID_THICKNESS / 2], q=build.AXIS_FRAME["y"])
        lid.add_cylinder_collision(pose=bar, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, density=200)
        lid.add_cylinder_visual(pose=bar, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, material=build.material((0.3, 0.3, 0.32)))
        for y in (-0.04, 0.04):
            build.link_box(lid, ((self.HANDLE_STANDOFF - 0.006) / 2, 0.005, 0.005), (0.3, 0.3, 0.32),
                           sapien.Pose(p=[-lid_len - (self.HANDLE_STANDOFF + 0.006) / 2, y, self.LID_THICKNESS / 2]), density=200)
        b.initial_pose = sapien.Pose()
        self.box = b.build(name="shoebox", fix_root_link=True)
        self.hinge = self.box.active_joints_map["lid_hinge"]
        self.shoes = [build.box_actor(self.scene, f"shoe_{i}", self.SHOE_HALF, (0.15, 0.15, 0.4 + 0.3 * i), mass=self.SHOE_MASS,
                                      friction=1.0, pose=sapien.Pose(p=[-1.0, i * 0.2, 0.1])) for i in range(2)]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.side = 1.0 if rng.uniform() < 0.5 else -1.0
        self.frame = sapien.Pose(p=[rng.uniform(-0.10, -0.06), self.side * rng.uniform(0.28, 0.31), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(10), np.deg2rad(10))))
        self.box.set_pose(self.frame)
        self.box.set_qpos(torch.zeros(1, 1))
        self.box.set_qvel(torch.zeros(1, 1))
        for i, shoe in enumerate(self.shoes):
            y = (1 if i == 0 else -1) * self.SHOE_Y
            local = [self.DEPTH / 2 + rng.uniform(-0.01, 0.01), y, self.WALL + self.SHOE_HALF[2] + 0.001]
            shoe.set_pose(self.frame * sapien.Pose(p=local, q=build.yaw_quat(rng.uniform(-0.1, 0.1))))
            shoe.set_linear_velocity(torch.zeros(1, 3))
            shoe.set_angular_velocity(torch.zeros(1, 3))

    def _local(self, actor) -> np.ndarray:
        p = actor.pose
        return np.asarray((self.frame.inv() * sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())).p, dtype=float)

    def shoe_out(self, i: int) -> bool:
        x, y, z = self._local(self.shoes[i])
        in_footprint = 0.0 <= x <= self.DEPTH and abs(y) <= self.WIDTH / 2
        return bool(not in_footprint and z < self.ON_TABLE_Z and not self.agent.is_grasping(self.shoes[i])[0])

    def evaluate(self):
        return {"success": torch.tensor([all(self.shoe_out(i) for i in range(2))])}

    def failure_detail(self) -> str:
        return f"lid at {np.rad2deg(float(self.hinge.qpos[0])):.0f} deg, shoes out: {[self.shoe_out(i) for i in range(2)]}"

    def expert(self):
        # 1. the lid, by its front handle, in an arc about the rear hinge
        bar = np.array([-self.LIP - self.HANDLE_STANDOFF, 0.0, self.HEIGHT + self.LID_THICKNESS / 2])
        to_world = lambda p, r=LID_GRASP: build.pose_to_world(self.frame, p, r)  # noqa: E731
        pivot = build.pose_to_world(self.frame, [self.DEPTH, 0.0, self.HEIGHT])[:3]
        axis = expert.rot(build.pose_to_world(self.frame, [0.0, 0.0, 0.0])).apply([0.0, 1.0, 0.0])
        yield from expert.open_caged_lid(self, lambda d: to_world(bar + d), pivot, axis, 0.06,
                                         lambda: float(self.hinge.qpos[0]) > np.deg2rad(90.0))
        # 2. each shoe, top-down across its width, out onto the table on the robot's side
        for i, shoe in enumerate(self.shoes):
            c = self._local(shoe)
            yaw = float(Rotation.from_quat(np.roll(shoe.pose.q[0].cpu().numpy(), -1)).as_euler("xyz")[2])
            frame_yaw = float(Rotation.from_quat(np.roll(np.asarray(self.frame.q), -1)).as_euler("xyz")[2])
            hand = Rotation.from_euler("z", yaw - frame_yaw) * TOP_DOWN
            grasp = np.array([c[0], c[1], c[2] + self.SHOE_HALF[2] - 0.02])
            put = np.array([0.10, -self.side * (self.WIDTH / 2 + 0.08 + 0.09 * i), self.SHOE_HALF[2] - 0.02 + 0.01])
            yield expert.Plan(to_world(grasp + [0.0, 0.0, 0.12], hand))
            yield expert.Line(to_world(grasp, hand), speed=expert.CONTACT_SPEED)
            yield expert.Grip(0.0)
            yield expert.Line(to_world(grasp + [0.0, 0.0, 0.14], hand))
            yield expert.Line(to_world(put + [0.0, 0.0, 0.14], TOP_DOWN))
            yield expert.Line(to_world(put, TOP_DOWN), speed=expert.CONTACT_SPEED)
            yield expert.Grip(1.0)
            yield expert.Line(to_world(put + [0.0, 0.0, 0.10], TOP_DOWN))
