"""unplug_charger (group B): pull the charger out of the wall socket.

RLBench: a wall with a socket plate with two 1 cm holes; the charger is a 5 x 5 x 2.5 cm
body with two 4 cm prongs in the holes. Success: the charger pulled back ~11 cm, into a
5 cm box. Expert: grasp the body from the side -> straight pull of 11.7 cm along the socket
axis, against the prongs' contact with the holes.

Socket frame: origin at the centre of the socket's front face, x into the wall (away
from the robot), z up. The socket is a 4.5 cm deep block so the prongs sit inside it.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# From the front, pitched 45 degrees down, fingers closing on the body's sides (socket y);
# a top-down hand would hit the wall. Columns: the hand's x, y, z in the socket frame. The
# hand's x points up as in the Panda's rest posture (wrist joint 7 near its middle); with it
# pointing down and a 30-degree pitch, joints 6 and 7 reached their limits in the pull and
# the controller drifted 4 cm off the pull line (47/50). Pitch 45 at SOCKET_Z 0.25 keeps
# >= 0.43 rad to every limit over the pull (16 seeds; the 50-seed rate is in results/expert_check.md).
GRASP_ROT = Rotation.from_euler("y", 45, degrees=True) * Rotation.from_matrix(
    [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]
)


@register_task
class UnplugCharger(RigTask):
    NAME = "unplug_charger"
    GROUP = "B"
    VARIATIONS = (("unplug charger", "remove the charger from the mains", "pull the charger out of the wall"),)
    CONTROL_STEP_BUDGET = 400
    MACRO_STEP_BUDGET = 8  # 1.5 x the most keyframes in 10 expert demos

    SOCKET_HALF = (0.0225, 0.04, 0.04)  # m, the socket block (x depth)
    HOLE_HALF = 0.005  # m, 1 cm square holes
    HOLE_SPACING = 0.02  # m between hole centres (y)
    BODY_HALF = (0.0125, 0.025, 0.025)  # m, charger body (2.5 deep, 5 wide, 5 tall)
    PRONG_HALF = (0.02, 0.0032, 0.0032)  # m, 4 cm prongs, 6.4 mm square
    CHARGER_MASS = 0.1  # kg
    SOCKET_Z = 0.25  # m, socket centre above the table (see GRASP_ROT)
    PULL = 0.117  # m, the expert's pull (RLBench)
    SUCCESS_OFFSET = 0.11  # m, centre of the success box in front of the plugged position
    SUCCESS_HALF = 0.025  # m, the 5 cm success box

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        # the wall with the socket block in front of it, built around the two holes
        b = self.scene.create_actor_builder()
        white = build.material((0.9, 0.9, 0.88))
        wall = sapien.Pose(p=[2 * self.SOCKET_HALF[0] + 0.02, 0.0, 0.25 - self.SOCKET_Z])  # table to 0.5 m
        b.add_box_collision(pose=wall, half_size=[0.02, 0.3, 0.25])
        b.add_box_visual(pose=wall, half_size=[0.02, 0.3, 0.25], material=build.material((0.75, 0.78, 0.8)))
        sx, sy, sz = self.SOCKET_HALF
        h, s = self.HOLE_HALF, self.HOLE_SPACING / 2
        pieces = [  # (y centre, z centre, y half, z half), relative to the socket centre
            (0.0, (sz + h) / 2, sy, (sz - h) / 2),  # above the holes
            (0.0, -(sz + h) / 2, sy, (sz - h) / 2),  # below
            ((sy + s + h) / 2, 0.0, (sy - s - h) / 2, h),  # beside, +y
            (-(sy + s + h) / 2, 0.0, (sy - s - h) / 2, h),  # beside, -y
            (0.0, 0.0, s - h, h),  # between the holes
        ]
        for py, pz, hy, hz in pieces:
            pose = sapien.Pose(p=[sx, py, pz])
            b.add_box_collision(pose=pose, half_size=[sx, hy, hz])
            b.add_box_visual(pose=pose, half_size=[sx, hy, hz], material=white)
        b.initial_pose = sapien.Pose()
        self.socket = b.build_kinematic(name="socket")
        # the charger: body in front of the socket, prongs reaching into the holes
        c = self.scene.create_actor_builder()
        bx = self.BODY_HALF[0]
        c.add_box_collision(half_size=list(self.BODY_HALF), density=self.CHARGER_MASS / (8 * np.prod(self.BODY_HALF)))
        c.add_box_visual(half_size=list(self.BODY_HALF), material=build.material((0.15, 0.15, 0.15)))
        for y in (-s, s):
            pose = sapien.Pose(p=[bx + self.PRONG_HALF[0], y, 0.0])
            c.add_box_collision(pose=pose, half_size=list(self.PRONG_HALF), density=500)
            c.add_box_visual(pose=pose, half_size=list(self.PRONG_HALF), material=build.material((0.8, 0.7, 0.3)))
        c.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.1])
        self.charger = c.build(name="charger")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        yaw = rng.uniform(-np.deg2rad(15), np.deg2rad(15))
        self.frame = sapien.Pose(p=[rng.uniform(0.27, 0.33), rng.uniform(-0.15, 0.15), self.SOCKET_Z], q=build.yaw_quat(yaw))
        self.socket.set_pose(self.frame)
        # plugged: body touching the socket face, prongs fully in
        self.plugged = self.frame * sapien.Pose(p=[-self.BODY_HALF[0] - 0.0005, 0.0, -(self.HOLE_HALF - self.PRONG_HALF[1]) + 0.0002])
        self.charger.set_pose(self.plugged)
        self.charger.set_linear_velocity(torch.zeros(1, 3))
        self.charger.set_angular_velocity(torch.zeros(1, 3))

    def _charger_in_socket_frame(self) -> np.ndarray:
        p = self.charger.pose
        world = sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())
        return np.asarray((self.frame.inv() * world).p, dtype=float)

    def evaluate(self):
        local = self._charger_in_socket_frame()
        target = np.array([-self.BODY_HALF[0] - self.SUCCESS_OFFSET, 0.0, 0.0])
        inside = bool(np.all(np.abs(local - target) <= self.SUCCESS_HALF))
        return {"success": torch.tensor([inside]), "pulled": torch.tensor([-local[0] - self.BODY_HALF[0]])}

    def failure_detail(self) -> str:
        local = self._charger_in_socket_frame()
        return (f"charger body centre {-local[0] - self.BODY_HALF[0]:.3f} m out of the socket, {local[1]:+.3f} m aside, "
                f"{local[2]:+.3f} m up (needs {self.SUCCESS_OFFSET} out, each within +- {self.SUCCESS_HALF})")

    def expert(self):
        # TCP 1 cm inside the body's front face: the finger pads cover its sides
        grasp = np.array([-2 * self.BODY_HALF[0] + 0.01, 0.0, 0.0])
        to_world = lambda p: build.pose_to_world(self.frame, p, GRASP_ROT)  # noqa: E731
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(to_world(grasp + [-0.10, 0.0, 0.0]))
        yield expert.Line(to_world(grasp), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(to_world(grasp + [-self.PULL, 0.0, 0.0]), speed=expert.CONTACT_SPEED)
