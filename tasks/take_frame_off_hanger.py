"""take_frame_off_hanger (group B): take the picture frame off its hanger and lay it down.

RLBench: a wall; a rod 1 cm x 15 cm; a frame ~20 x 23 cm hanging by a hook. Success: the
frame off the rod, inside a 10 cm box on the table, gripper empty. Expert: grasp the edge
-> slide 14 cm off the rod -> rotate 90 degrees flat -> lower, open.

Our frame hangs by a small loop on its top bar through which the rod passes; "inside a
10 cm box" is tested as the frame's centre within a 10 x 10 cm square target on the table
(marked) and below 5 cm, i.e. lying on the table. Hanger frame: origin at the foot of the
wall under the rod, x into the wall (away from the robot), z up.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from harness.planner import reach_margin
from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

PITCH = np.deg2rad(30.0)
# Front approach pitched down, fingers closing along frame y on the frame's side bar.
# Columns: the hand's x, y, z in the hanger frame.
SIDE_GRASP = build.front_grasp(PITCH)


@register_task
class TakeFrameOffHanger(RigTask):
    NAME = "take_frame_off_hanger"
    GROUP = "B"
    VARIATIONS = (("take frame off hanger", "slide the photo off of the hanger and set it down on the table",
                   "take the picture frame off the wall and put it down"),)
    CONTROL_STEP_BUDGET = 700
    MACRO_STEP_BUDGET = 15  # 1.5 x the most keyframes in 10 expert demos

    ROD_Z = 0.42  # m
    ROD_RADIUS, ROD_LENGTH = 0.005, 0.15  # m
    FRAME_W, FRAME_H, FRAME_T, BAR = 0.20, 0.23, 0.015, 0.02  # m: width, height, thickness, bar width
    LOOP_INNER = 0.03  # m, the loop's opening around the rod
    FRAME_MASS = 0.15  # kg (a light frame: RLBench's is a thin mesh)
    HANG_OFFSET = 0.03  # m, frame plane in front of the wall when hanging
    SLIDE = 0.20  # m, the expert's slide: off the rod's 15 cm with room to turn the frame
    TARGET_HALF = 0.05  # m, the 10 cm target square
    LYING_Z = 0.05  # m

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_actor_builder()
        wall = sapien.Pose(p=[0.02, 0.0, 0.3])
        b.add_box_collision(pose=wall, half_size=[0.02, 0.35, 0.3])
        b.add_box_visual(pose=wall, half_size=[0.02, 0.35, 0.3], material=build.material((0.8, 0.82, 0.85)))
        rod = sapien.Pose(p=[-self.ROD_LENGTH / 2, 0.0, self.ROD_Z])  # SAPIEN cylinders run along x: the rod's axis
        b.add_cylinder_collision(pose=rod, radius=self.ROD_RADIUS, half_length=self.ROD_LENGTH / 2)
        b.add_cylinder_visual(pose=rod, radius=self.ROD_RADIUS, half_length=self.ROD_LENGTH / 2, material=build.material((0.6, 0.6, 0.62)))
        b.initial_pose = sapien.Pose()
        self.hanger = b.build_kinematic(name="hanger")
        # the picture frame, in its own frame: centre of the rectangle, plane y-z, normal x
        f = self.scene.create_actor_builder()
        w, h, t, bar = self.FRAME_W, self.FRAME_H, self.FRAME_T, self.BAR
        gold, canvas = build.material((0.75, 0.6, 0.2)), build.material((0.95, 0.95, 0.9))
        parts = [((t / 2, w / 2, bar / 2), [0, 0, h / 2 - bar / 2]), ((t / 2, w / 2, bar / 2), [0, 0, -h / 2 + bar / 2]),
                 ((t / 2, bar / 2, h / 2), [0, w / 2 - bar / 2, 0]), ((t / 2, bar / 2, h / 2), [0, -w / 2 + bar / 2, 0])]
        loop_i, lb = self.LOOP_INNER, 0.006
        loop_z0 = h / 2  # the loop stands on the top bar
        parts += [((t / 2, lb / 2, loop_i / 2), [0, -(loop_i + lb) / 2, loop_z0 + loop_i / 2]),
                  ((t / 2, lb / 2, loop_i / 2), [0, (loop_i + lb) / 2, loop_z0 + loop_i / 2]),
                  ((t / 2, (loop_i + 2 * lb) / 2, lb / 2), [0, 0, loop_z0 + loop_i + lb / 2])]
        volume = sum(8 * np.prod(hs) for hs, _ in parts)
        # the side bars grip well (the fingers hold them); the loop slides on the rod
        grip, slide = sapien.physx.PhysxMaterial(1.5, 1.5, 0.0), sapien.physx.PhysxMaterial(0.3, 0.3, 0.0)
        for i, (hs, p) in enumerate(parts):
            mat = grip if i in (2, 3) else slide
            f.add_box_collision(pose=sapien.Pose(p=p), half_size=list(hs), density=self.FRAME_MASS / volume, material=mat)
            f.add_box_visual(pose=sapien.Pose(p=p), half_size=list(hs), material=gold)
        f.add_box_visual(half_size=[t / 4, w / 2 - bar, h / 2 - bar], material=canvas)
        f.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.3])
        self.frame_actor = f.build(name="picture_frame")
        self.target_marker = build.visual_box(self.scene, "target", (self.TARGET_HALF, self.TARGET_HALF, 0.0005), (0.1, 0.7, 0.2))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.frame = sapien.Pose(p=[rng.uniform(0.30, 0.34), rng.uniform(-0.12, 0.12), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(10), np.deg2rad(10))))
        self.hanger.set_pose(self.frame)
        # hanging: the loop's top bar resting on the rod
        centre_z = self.ROD_Z + self.ROD_RADIUS - self.FRAME_H / 2 - self.LOOP_INNER - 0.0005
        self.frame_actor.set_pose(self.frame * sapien.Pose(p=[-self.HANG_OFFSET, 0.0, centre_z]))
        self.frame_actor.set_linear_velocity(torch.zeros(1, 3))
        self.frame_actor.set_angular_velocity(torch.zeros(1, 3))
        # the target square on the table, in front of the wall to the robot's right or left
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        self.target_local = np.array([-0.32, side * rng.uniform(0.10, 0.16), 0.0])
        self.target_marker.set_pose(self.frame * sapien.Pose(p=list(self.target_local + [0, 0, 0.0005])))

    def _frame_local(self) -> np.ndarray:
        p = self.frame_actor.pose
        return np.asarray((self.frame.inv() * sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())).p, dtype=float)

    def evaluate(self):
        c = self._frame_local()
        in_square = np.all(np.abs(c[:2] - self.target_local[:2]) <= self.TARGET_HALF)
        lying = c[2] < self.LYING_Z
        # the contact query only where it decides (it costs more than the physics step)
        ok = bool(in_square and lying) and not bool(self.agent.is_grasping(self.frame_actor)[0])
        return {"success": torch.tensor([ok])}

    def failure_detail(self) -> str:
        c = self._frame_local()
        return f"frame centre {np.round(c, 3).tolist()}, target {np.round(self.target_local, 3).tolist()} (hanger frame)"

    def expert(self):
        c = self._frame_local()
        bar_y = self.FRAME_W / 2 - self.BAR / 2  # the side bar nearer the target
        sign = np.sign(self.target_local[1])
        grasp = np.array([c[0] + 0.003, sign * bar_y, c[2]])
        held = self.target_local + [0.0, sign * bar_y, 0.0]  # the bar over the target: the centre lands on it
        # The hand rolled either way holds the bar alike; take the roll whose grasp and
        # whose flipped pose over the target the arm both reaches best.
        def margin(r):
            flat_r = Rotation.from_euler("y", np.pi / 2) * r
            return min(reach_margin(self, build.pose_to_world(self.frame, grasp, r)),
                       reach_margin(self, build.pose_to_world(self.frame, held + [0.0, 0.0, 0.16], flat_r)))

        hand = max([SIDE_GRASP, SIDE_GRASP * Rotation.from_euler("z", np.pi)], key=margin)
        to_world = lambda p, r=hand: build.pose_to_world(self.frame, p, r)  # noqa: E731
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(to_world(grasp + [-0.10, 0.0, 0.0]))
        yield expert.Line(to_world(grasp), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        if not bool(self.agent.is_grasping(self.frame_actor)[0]):  # missed the bar: back off, try once more
            yield expert.Grip(1.0)
            yield expert.Line(to_world(grasp + [-0.10, 0.0, 0.0]))
            c = self._frame_local()
            grasp = np.array([c[0] + 0.003, sign * bar_y, c[2]])
            yield expert.Line(to_world(grasp), speed=expert.CONTACT_SPEED)
            yield expert.Grip(0.0)
        yield expert.Line(to_world(grasp + [-self.SLIDE, 0.0, 0.01]), speed=expert.CONTACT_SPEED)
        # turn the frame flat: 90 degrees about the frame's y axis, hand ending pointing down
        flat = Rotation.from_euler("y", np.pi / 2) * hand
        # planned, not straight: a straight Cartesian turn this large ran the wrist into its limits
        yield expert.Plan(to_world(held + [0.0, 0.0, 0.16], flat), ignore=("picture_frame",), speed_scale=0.4)
        yield expert.Line(to_world(held + [0.0, 0.0, self.FRAME_T / 2 + 0.012], flat), speed=expert.CONTACT_SPEED)
        yield expert.Grip(1.0)
        yield expert.Line(to_world(held + [0.0, 0.0, 0.12], flat))
