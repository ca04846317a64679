"""put_cup_in_cabinet (group B): slide the cabinet's door open and put the cup inside.

RLBench "slide_cabinet_open_and_place_cups", 2 variations (left/right); its geometry was
not found, so this is our design: a cabinet 60 x 24 x 30 cm (width x depth x height) open
at the front, split into two compartments by a divider, each closed by a sliding door on a
prismatic joint along the front; a vertical bar handle on each door's inner edge; a cup
(cylinder 6 cm diameter, 8 cm tall, 0.1 kg) on the table in front. The compartments are
wide enough (29 cm) for the Panda's 20 cm hand to carry the cup in sideways-on.
Success: the cup inside the chosen compartment, the gripper not holding it, and that
compartment's door slid open > 6 cm. Expert: grasp the handle -> slide the door open ->
grasp the cup -> place it inside -> open.

Cabinet frame: origin on the table at the middle of the cabinet's front opening, x into
the cabinet (away from the robot), y to the robot's left, z up.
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

# Front approach pitched 35 degrees down (a flatter hand cannot reach this low), fingers closing horizontally (frame y).
# Columns: the hand's x, y, z in the cabinet frame.
FRONT_GRASP = build.front_grasp(np.deg2rad(35.0))
# The cup is grasped from the front like the handle, with the hand rolled 180 degrees from the
# handle's grasp: always that roll, so that every demo teaches one rotation for the grasp (the
# expert once took whichever roll had more room, and on the right side the two differ by
# hundredths of a radian, so its demos asked a keypose head for two rotations 180 degrees apart;
# results/lead/NOTES.md). At the cup this roll has at least as much room as the other in 38 of
# the first 40 scenes (within 0.05 rad in the other two). Pitched 35 degrees unless the arm
# reaches that with little room (a far, low cup leaves the wrist near its joint limit, and the
# pose controller then drifts off the approach line and pushes the cup away), then 45 degrees
# (which the insertion tolerates less well, so it is not the default).
def cup_grasp(pitch_deg: float) -> Rotation:
    return build.front_grasp(np.deg2rad(pitch_deg)) * Rotation.from_euler("z", np.pi)


CUP_GRASP_PITCHES = (35.0, 45.0)  # degrees, in order of preference
CUP_GRASP_MIN_MARGIN = 0.4  # rad to the nearest joint limit, to take the preferred pitch
SIDES = ("left", "right")  # variation index -> compartment (left = +y)


@register_task
class PutCupInCabinet(RigTask):
    NAME = "put_cup_in_cabinet"
    GROUP = "B"
    VARIATIONS = tuple(
        (f"put the cup in the {s} cabinet", f"slide the {s} cabinet door open and put the cup inside",
         f"open the {s} sliding door and place the cup in the {s} cabinet")
        for s in SIDES
    )
    CONTROL_STEP_BUDGET = 900
    MACRO_STEP_BUDGET = 35  # 1.5 x the most keyframes in 10 expert demos

    WIDTH, DEPTH, HEIGHT = 0.60, 0.24, 0.30  # m, cabinet outside
    BOARD = 0.01  # m, panel thickness
    DOOR_THICKNESS = 0.01  # m
    DOOR_TRAVEL = 0.27  # m, joint upper limit
    SLIDE = 0.26  # m, the expert's slide
    SUCCESS_SLIDE = 0.06  # m
    HANDLE_RADIUS, HANDLE_HALF_LENGTH = 0.0075, 0.06  # m, vertical round bar
    HANDLE_STANDOFF = 0.035  # m, bar axis in front of the door
    HANDLE_INSET = 0.035  # m, bar from the door's inner edge
    HANDLE_Z = 0.20  # m
    CUP_RADIUS, CUP_HALF_HEIGHT, CUP_MASS = 0.03, 0.04, 0.1
    # m above the table: high on the cup, so the pitched palm passes over its rim
    CUP_GRASP_Z = 0.062

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_articulation_builder()
        body = b.create_link_builder()
        body.set_name("cabinet")
        wood = (0.6, 0.42, 0.3)
        w, d, h, t = self.WIDTH, self.DEPTH, self.HEIGHT, self.BOARD
        build.link_box(body, (d / 2, w / 2, t / 2), wood, sapien.Pose(p=[d / 2, 0, t / 2]))  # floor
        build.link_box(body, (d / 2, w / 2, t / 2), wood, sapien.Pose(p=[d / 2, 0, h - t / 2]))  # top
        build.link_box(body, (t / 2, w / 2, h / 2), wood, sapien.Pose(p=[d - t / 2, 0, h / 2]))  # back
        for y in (-w / 2 + t / 2, 0.0, w / 2 - t / 2):  # sides and the divider
            build.link_box(body, (d / 2, t / 2, h / 2), wood, sapien.Pose(p=[d / 2, y, h / 2]))
        self.door_joints = {}
        for side, sign in (("left", 1.0), ("right", -1.0)):
            door = b.create_link_builder(body)
            door.set_name(f"{side}_door")
            door.set_joint_name(f"{side}_slide")
            # prismatic along +y for the left door, -y for the right: both open outwards
            q = build.AXIS_FRAME["y"] if sign > 0 else build.quat_wxyz(Rotation.from_euler("z", -90, degrees=True))
            door.set_joint_properties("prismatic", limits=[[0.0, self.DOOR_TRAVEL]],
                                      pose_in_parent=sapien.Pose(p=[-self.DOOR_THICKNESS / 2 - 0.002, 0, 0], q=q),
                                      pose_in_child=sapien.Pose(q=q), friction=0.0, damping=2.0)
            half_w = w / 4
            build.link_box(door, (self.DOOR_THICKNESS / 2, half_w, (h - 0.01) / 2), (0.75, 0.6, 0.45),
                           sapien.Pose(p=[0.0, sign * half_w, h / 2]), density=300)
            bar = sapien.Pose(p=[-self.HANDLE_STANDOFF, sign * self.HANDLE_INSET, self.HANDLE_Z], q=build.AXIS_FRAME["z"])
            door.add_cylinder_collision(pose=bar, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, density=200)
            door.add_cylinder_visual(pose=bar, radius=self.HANDLE_RADIUS, half_length=self.HANDLE_HALF_LENGTH, material=build.material((0.3, 0.3, 0.32)))
            for dz in (-0.05, 0.05):
                build.link_box(door, (self.HANDLE_STANDOFF / 2, 0.005, 0.005), (0.3, 0.3, 0.32),
                               sapien.Pose(p=[-self.HANDLE_STANDOFF / 2, sign * self.HANDLE_INSET, self.HANDLE_Z + dz]), density=200)
        b.initial_pose = sapien.Pose()
        self.cabinet = b.build(name="cabinet", fix_root_link=True)
        self.door_joints = {s: self.cabinet.active_joints_map[f"{s}_slide"] for s in SIDES}
        c = self.scene.create_actor_builder()
        upright = sapien.Pose(q=build.AXIS_FRAME["z"])  # SAPIEN cylinders run along x
        volume = np.pi * self.CUP_RADIUS**2 * 2 * self.CUP_HALF_HEIGHT
        c.add_cylinder_collision(pose=upright, radius=self.CUP_RADIUS, half_length=self.CUP_HALF_HEIGHT,
                                 density=self.CUP_MASS / volume, material=sapien.physx.PhysxMaterial(1.0, 1.0, 0.0))
        c.add_cylinder_visual(pose=upright, radius=self.CUP_RADIUS, half_length=self.CUP_HALF_HEIGHT, material=build.material((0.9, 0.9, 0.95)))
        c.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.1])
        self.cup = c.build(name="cup")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.side = SIDES[self.variation]
        self.frame = sapien.Pose(p=[rng.uniform(0.24, 0.28), rng.uniform(-0.05, 0.05), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(8), np.deg2rad(8))))
        self.cabinet.set_pose(self.frame)
        self.cabinet.set_qpos(torch.zeros(1, 2))
        self.cabinet.set_qvel(torch.zeros(1, 2))
        # the cup in front of the chosen side's outer half, clear of the resting hand
        sign = 1.0 if self.side == "left" else -1.0
        cup_local = [rng.uniform(-0.16, -0.12), sign * rng.uniform(0.20, 0.26), self.CUP_HALF_HEIGHT + 0.001]
        self.cup.set_pose(self.frame * sapien.Pose(p=cup_local))
        self.cup.set_linear_velocity(torch.zeros(1, 3))
        self.cup.set_angular_velocity(torch.zeros(1, 3))

    def _cup_local(self) -> np.ndarray:
        p = self.cup.pose
        return np.asarray((self.frame.inv() * sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())).p, dtype=float)

    def slide(self, side: str) -> float:
        return float(self.door_joints[side].qpos[0])

    def evaluate(self):
        x, y, z = self._cup_local()
        sign = 1.0 if self.side == "left" else -1.0
        inside = (self.BOARD <= x <= self.DEPTH - self.BOARD) and (self.BOARD / 2 < sign * y < self.WIDTH / 2 - self.BOARD) \
            and (self.BOARD <= z <= self.HEIGHT - self.BOARD)
        # the contact query last, only where it decides (it costs more than the physics step)
        ok = inside and self.slide(self.side) > self.SUCCESS_SLIDE and not bool(self.agent.is_grasping(self.cup)[0])
        return {"success": torch.tensor([ok])}

    def failure_detail(self) -> str:
        x, y, z = self._cup_local()
        return f"cup at {np.round([x, y, z], 3).tolist()} in the cabinet frame, {self.side} door slid {self.slide(self.side):.3f} m"

    def expert(self):
        sign = 1.0 if self.side == "left" else -1.0
        to_world = lambda p: build.pose_to_world(self.frame, p, FRONT_GRASP)  # noqa: E731
        handle = np.array([-self.DOOR_THICKNESS - 0.002 - self.HANDLE_STANDOFF, sign * self.HANDLE_INSET, self.HANDLE_Z])
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(to_world(handle + [-0.10, 0.0, 0.0]))
        yield expert.Line(to_world(handle), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(to_world(handle + [0.0, sign * self.SLIDE, 0.0]), speed=expert.CONTACT_SPEED)
        yield expert.Grip(1.0)
        yield expert.Line(to_world(handle + [-0.08, sign * self.SLIDE, 0.0]))
        cup = self._cup_local()
        grasp = np.array([cup[0] - 0.005, cup[1], self.CUP_GRASP_Z])
        for pitch in CUP_GRASP_PITCHES:
            best = cup_grasp(pitch)
            if reach_margin(self, build.pose_to_world(self.frame, grasp, best)) >= CUP_GRASP_MIN_MARGIN:
                break
        to_world = lambda p: build.pose_to_world(self.frame, p, best)  # noqa: E731
        yield expert.Plan(to_world(grasp + [-0.10, 0.0, 0.06]))  # high: planned paths near the table drag
        yield expert.Line(to_world(grasp + [-0.10, 0.0, 0.0]))  # down in front of the cup, then in level
        yield expert.Line(to_world(grasp), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(to_world(grasp + [0.0, 0.0, 0.03]))
        if not bool(self.agent.is_grasping(self.cup)[0]):
            # missed (the cup slid away from the fingers): back off and grasp it where it is now
            yield expert.Grip(1.0)
            yield expert.Line(to_world(grasp + [-0.10, 0.0, 0.06]))
            cup = self._cup_local()
            grasp = np.array([cup[0] - 0.005, cup[1], self.CUP_GRASP_Z])
            yield expert.Line(to_world(grasp + [-0.10, 0.0, 0.0]))
            yield expert.Line(to_world(grasp), speed=expert.CONTACT_SPEED)
            yield expert.Grip(0.0)
            yield expert.Line(to_world(grasp + [0.0, 0.0, 0.03]))
        # into the middle of the compartment, just above its floor, then down and release
        # (y: the hand, 20 cm wide, keeps 2 cm from the divider and the slid door; z: the
        # cup's bottom clears the floor's front edge by 3.5 cm even if it sags in the grip)
        inside = np.array([0.12, sign * (self.WIDTH / 4 - 0.01), self.BOARD + self.CUP_GRASP_Z + 0.035])
        yield expert.Line(to_world([-0.10, inside[1], inside[2]]))
        yield expert.Line(to_world(inside), speed=expert.CONTACT_SPEED)
        yield expert.Line(to_world(inside - [0.0, 0.0, 0.032]), speed=expert.CONTACT_SPEED)
        yield expert.Grip(1.0)
        yield expert.Line(to_world([-0.12, inside[1], inside[2]]))
