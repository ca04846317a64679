"""stack_wine (group A): put the wine bottle into the wine rack's top slot.

RLBench: a wine bottle (body 6 cm diameter x 18 cm, neck 2.4 cm diameter x 7.3 cm,
1.085 kg) stands upright beside a wine rack whose rods (1.3 cm diameter) form two layers;
base yaw within +-45 degrees. Success (a proximity sensor in RLBench): the bottle lying in
the top-layer slot. Expert: side grasp of the neck -> lift -> rotate to horizontal ->
slide 20 cm into the rack -> open.

The rack's mesh was not found; our design keeps RLBench's rods and two layers: each layer
is a cradle of two rods (1.3 cm diameter, 22 cm long, axes 5 cm apart) running along the
slot, carried by two end frames of 1.2 cm bars; a bottle lying in a cradle rests with its
axis 2.7 cm above the rods' axes, its body sunk between them (3.7 cm apart). The layers
are 8 cm apart, so a bottle in the bottom slot would clear the top rods. The rack opens
away from the robot, and the bottle goes in bottom first, towards the robot.
Success, exact: the bottle's body centre within 3 cm (along the slot), 1.2 cm (across)
and 8 mm (height) of where it rests fully inserted on the top rods, and its axis within
10 degrees of the slot's, neck towards the opening.

Departure in the expert, and why: RLBench's gripper holds a grasped object rigidly; the
Panda's fingers in PhysX hold the 1.085 kg bottle by its neck against gravity's pull along
them, but not the ~1.5 N m that a level bottle puts about their closing axis (measured:
the hand turned 63 degrees, the bottle only 21, i.e. they resist ~0.5 N m). So the
fingers act as a pin on the neck, and the bottle is turned flat with its weight shared by
the rack: side grasp of the neck (hand pitched 60 degrees down) -> lift, the bottle
hanging -> carry it over the top slot and stand it on the rods near the opening ->
"rotate to horizontal": roll it over the rim resting on the rods while the hand turns to
pointing down -> slide it ~19.5 cm along the rods (not 20: it starts on the rods) -> open.

Rack frame: origin on the table at the middle of the rack's back end (the end near the
robot), x along the slots towards their opening (away from the robot), y to the robot's
left, z up. The bottle's own frame: origin at its bottom centre, z along its axis.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# Side grasp of the upright neck, approaching along rack +x (away from the robot) pitched
# 60 degrees down (flatter hands need the Panda's wrist near its limit this close to the
# base), fingers closing along rack y. Base columns: the hand's x, y, z in the rack frame.
GRASP_PITCH = np.deg2rad(60.0)
SIDE_GRASP = build.front_grasp(GRASP_PITCH)


@register_task
class StackWine(RigTask):
    NAME = "stack_wine"
    GROUP = "A"
    VARIATIONS = (("stack wine bottle", "slide the bottle onto the wine rack", "put the wine away",
                   "leave the wine on the shelf", "grasp the bottle and put it away",
                   "place the wine bottle on the wine rack"),)
    CONTROL_STEP_BUDGET = 650
    MACRO_STEP_BUDGET = 23  # 1.5 x the most keyframes (15) in 10 expert demos

    BODY_RADIUS, BODY_LENGTH = 0.03, 0.18  # m
    NECK_RADIUS, NECK_LENGTH = 0.012, 0.073  # m
    BOTTLE_MASS = 1.085  # kg
    BOTTLE_FRICTION = 1.0
    ROD_RADIUS = 0.0065  # m (1.3 cm rods)
    ROD_Y = 0.025  # m, each rod's axis off the slot's centre line
    RACK_DEPTH = 0.22  # m, rod length along the slot
    LAYER_Z = (0.04, 0.12)  # m, rod axes of the bottom and top layer above the table
    POST_Y, BAR = 0.06, 0.012  # m, end-frame posts off the centre line; bar thickness
    RACK_HEIGHT = 0.16  # m, top of the posts
    INSERTED_BOTTOM_X = 0.005  # m, the bottle's bottom when fully inserted
    GRASP_ON_NECK = 0.8  # TCP on the neck, as a fraction of its length from the shoulder
    CARRY_CLEARANCE = 0.03  # m, the hanging bottle's bottom above the rack while carried
    STAND_X = 0.188  # m, where the hanging bottle is stood on the top rods before turning flat
    FLAT_CLEARANCE = 0.003  # m, the held neck's axis above its resting height once flat
    PRESS = 0.003  # m, the turning path's bias behind and below the bottle's rigid roll
    RACK_FRICTION = 1.0
    YAW_RANGE = np.deg2rad(45.0)  # rack yaw, either way (RLBench)
    # the resting hand's centre (x, y) and the bottle's nearest allowed centre off it (its
    # half footprint, 3 x 10 cm, + the bottle's radius + 1.5 cm)
    REST_HAND_XY = np.array([0.095, 0.0])
    REST_HAND_CLEAR = (0.075, 0.145)
    SUCCESS_HALF = (0.03, 0.012, 0.008)  # m, body centre off its resting place (along, across, up)
    SUCCESS_ANGLE = np.deg2rad(10.0)  # axis off the slot's

    @property
    def rest_z(self) -> float:
        """Height of a cradled bottle's axis in the top slot."""
        r = self.BODY_RADIUS + self.ROD_RADIUS
        return self.LAYER_Z[1] + float(np.sqrt(r**2 - self.ROD_Y**2))

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_actor_builder()
        wood = build.material((0.55, 0.36, 0.2))
        grip = sapien.physx.PhysxMaterial(self.RACK_FRICTION, self.RACK_FRICTION, 0.0)
        d, r, t = self.RACK_DEPTH, self.ROD_RADIUS, self.BAR
        for z in self.LAYER_Z:  # the rods, along the slot (SAPIEN cylinders run along x)
            for y in (-self.ROD_Y, self.ROD_Y):
                pose = sapien.Pose(p=[d / 2, y, z])
                b.add_cylinder_collision(pose=pose, radius=r, half_length=d / 2, material=grip)
                b.add_cylinder_visual(pose=pose, radius=r, half_length=d / 2, material=wood)
        boxes = []
        for x in (t / 2, d - t / 2):  # the two end frames: posts and a bar under each layer
            boxes += [((t / 2, t / 2, self.RACK_HEIGHT / 2), [x, y, self.RACK_HEIGHT / 2]) for y in (-self.POST_Y, self.POST_Y)]
            boxes += [((t / 2, self.POST_Y, t / 2), [x, 0.0, z - r - t / 2]) for z in self.LAYER_Z]
        build.add_boxes(b, boxes, wood)
        b.initial_pose = sapien.Pose()
        self.rack = b.build_kinematic(name="wine_rack")
        # the bottle: body and neck, uniform density giving RLBench's mass
        c = self.scene.create_actor_builder()
        parts = [(self.BODY_RADIUS, self.BODY_LENGTH, self.BODY_LENGTH / 2),
                 (self.NECK_RADIUS, self.NECK_LENGTH, self.BODY_LENGTH + self.NECK_LENGTH / 2)]
        density = self.BOTTLE_MASS / sum(np.pi * rad**2 * length for rad, length, _ in parts)
        glass = sapien.physx.PhysxMaterial(self.BOTTLE_FRICTION, self.BOTTLE_FRICTION, 0.0)
        green = build.material((0.1, 0.35, 0.15), roughness=0.3)
        for rad, length, z in parts:
            pose = sapien.Pose(p=[0.0, 0.0, z], q=build.AXIS_FRAME["z"])
            c.add_cylinder_collision(pose=pose, radius=rad, half_length=length / 2, density=density, material=glass)
            c.add_cylinder_visual(pose=pose, radius=rad, half_length=length / 2, material=green)
        c.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.1])
        self.bottle = c.build(name="wine_bottle")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.frame = sapien.Pose(p=[rng.uniform(-0.22, -0.17), rng.uniform(-0.12, -0.04), 0.0],
                                 q=build.yaw_quat(rng.uniform(-self.YAW_RANGE, self.YAW_RANGE)))
        self.rack.set_pose(self.frame)
        # the bottle upright on the rack's left, beyond its opening, clear of the resting hand
        for _ in range(1000):
            local = [rng.uniform(0.30, 0.42), rng.uniform(0.16, 0.26), 0.0005]
            pose = self.frame * sapien.Pose(p=local, q=build.yaw_quat(rng.uniform(-np.pi, np.pi)))
            off = np.asarray(pose.p[:2]) - self.REST_HAND_XY
            if abs(off[0]) >= self.REST_HAND_CLEAR[0] or abs(off[1]) >= self.REST_HAND_CLEAR[1]:
                break
        else:
            raise RuntimeError(f"{self.NAME}: no bottle place clear of the resting hand (seed {self.episode_seed})")
        self.bottle.set_pose(pose)
        self.bottle.set_linear_velocity(torch.zeros(1, 3))
        self.bottle.set_angular_velocity(torch.zeros(1, 3))

    # -- success -----------------------------------------------------------------------
    def bottle_local(self) -> sapien.Pose:
        """The bottle's pose (bottom centre, z along the axis) in the rack frame."""
        p = self.bottle.pose
        return self.frame.inv() * sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())

    def _offsets(self):
        pose = self.bottle_local()
        axis = Rotation.from_quat(pose.q[[1, 2, 3, 0]]).apply([0.0, 0.0, 1.0])
        centre = np.asarray(pose.p) + axis * self.BODY_LENGTH / 2
        rest = np.array([self.INSERTED_BOTTOM_X + self.BODY_LENGTH / 2, 0.0, self.rest_z])
        angle = float(np.arccos(np.clip(axis[0], -1.0, 1.0)))
        return centre - rest, angle

    def evaluate(self):
        off, angle = self._offsets()
        inside = bool(np.all(np.abs(off) <= self.SUCCESS_HALF))
        return {"success": torch.tensor([inside and angle <= self.SUCCESS_ANGLE])}

    def failure_detail(self) -> str:
        off, angle = self._offsets()
        return (f"bottle body centre {np.round(off, 3).tolist()} m off its place in the top slot (allowed "
                f"{list(self.SUCCESS_HALF)}), axis {np.rad2deg(angle):.0f} deg off the slot's (allowed "
                f"{np.rad2deg(self.SUCCESS_ANGLE):.0f})")

    # -- expert ------------------------------------------------------------------------
    def _world(self, local_p, local_r: Rotation) -> np.ndarray:
        return build.pose_to_world(self.frame, local_p, local_r)

    def _local_tcp(self) -> sapien.Pose:
        tcp = self.tcp_pose()
        return self.frame.inv() * sapien.Pose(p=tcp[:3], q=tcp[3:])

    def expert(self):
        grip_h = self.BODY_LENGTH + self.GRASP_ON_NECK * self.NECK_LENGTH  # TCP from the bottom, along the axis
        start = self.bottle_local()
        neck = np.array([start.p[0], start.p[1], grip_h])
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(expert.retreat(self._world(neck, SIDE_GRASP), 0.10))
        yield expert.Line(self._world(neck, SIDE_GRASP), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        # lift: the bottle hangs from the fingers, which hold it like a pin on the neck
        carry_z = self.RACK_HEIGHT + self.CARRY_CLEARANCE + grip_h
        yield expert.Line(self._world([neck[0], neck[1], carry_z], SIDE_GRASP), speed=expert.CONTACT_SPEED)
        yield expert.Line(self._world([self.STAND_X, 0.0, carry_z], SIDE_GRASP), speed=expert.CONTACT_SPEED)
        # stand the hanging bottle on the top rods, its bottom centre at STAND_X (2 mm lower
        # than touching: its weight rests on the rods, not in the fingers)
        bottom = np.asarray(self.bottle_local().p)
        tcp = np.asarray(self._local_tcp().p)
        rod_top = self.LAYER_Z[1] + self.ROD_RADIUS
        stand = tcp - bottom + [self.STAND_X, 0.0, rod_top - 0.002]
        yield expert.Line(self._world(stand, SIDE_GRASP), speed=expert.CONTACT_SPEED)
        # Turn it flat: the bottle rolls over the rim that rests on the rods (where the rim
        # crosses them, `reach` ahead of its axis) while the hand turns from its pitch to
        # pointing straight down, the bottle turning in the fingers' pin. The path follows
        # the rigid roll, biased PRESS behind and below it so the bottle stays pressed on the
        # rods and never slides off their front ends.
        reach = float(np.sqrt(self.BODY_RADIUS**2 - self.ROD_Y**2))
        bottom = np.asarray(self.bottle_local().p)
        tcp = np.asarray(self._local_tcp().p)
        rim = bottom + [reach, 0.0, 0.0]
        hand_turn = (np.pi / 2 - GRASP_PITCH) / (np.pi / 2)
        roll = []
        for th in np.linspace(0.0, np.pi / 2, 19)[1:]:
            turn = Rotation.from_euler("y", th)
            p = rim + turn.apply(tcp - rim) - self.PRESS * np.sin(th) * np.array([1.0, 0.0, 1.0])
            roll.append(self._world(p, Rotation.from_euler("y", th * hand_turn) * SIDE_GRASP))
        yield expert.Path(roll, speed=expert.CONTACT_SPEED)
        # the neck up to the cradled height: the bottle lies on the top rods, held level
        flat = rim + Rotation.from_euler("y", np.pi / 2).apply(tcp - rim)
        flat[2] = self.rest_z + self.FLAT_CLEARANCE
        down = Rotation.from_euler("y", np.pi / 2 * hand_turn) * SIDE_GRASP
        yield expert.Line(self._world(flat, down), speed=expert.CONTACT_SPEED)
        # slide it along the rods until its bottom is at its inserted place
        bottom_x = float(self.bottle_local().p[0])
        tcp = np.asarray(self._local_tcp().p)
        inserted = [tcp[0] - (bottom_x - self.INSERTED_BOTTOM_X), 0.0, self.rest_z + self.FLAT_CLEARANCE]
        yield expert.Line(self._world(inserted, down), speed=expert.CONTACT_SPEED)
        yield expert.Grip(1.0)
        yield expert.Line(expert.retreat(self.tcp_pose(), 0.10))
