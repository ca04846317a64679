"""pick_up_cup (group A): pick up the cup of the named colour.

RLBench: two cups 9.4 cm in diameter and 14 cm tall, 0.157 kg, on a spawn boundary at
least 0.1 m apart; 20 colour variations (the target cup's colour), the other cup takes
another colour. A proximity sensor, a 5 x 5 x 2.5 cm box, marks the target's start.
Success: the target grasped and no longer detected by that sensor. Expert: over the
rim -> straight down until the fingers are 2 cm below the rim, pinching the wall ->
close -> lift to 0.38 m.

Departures:
- Colours: the target takes build.COLORS in order (variation i = colour i); the other
  cup takes another colour of that list, drawn per episode.
- The cup is built from primitives: a wall of N_SEGMENTS boxes in a ring (5 mm thick)
  around a cylindrical bottom disc, the mass spread over them by volume; RLBench's mesh
  cup has a handle-less, slightly tapered shape of the same size.
- The boundary's size was not found: ours is 20 x 32 cm, centred on the task frame; the
  cups' centres are >= 0.20 m apart (RLBench's 0.1 m minimum distance between the
  cups' bounding boxes, and room for the open fingers beside a wall).
- "Not detected" is exact: none of the target's collision shapes intersects the start
  zone, a 5 x 5 x 2.5 cm box on the table under the cup's start centre (FCL tests, as a
  proximity sensor sees any part of the cup); "grasped" is ManiSkill's `is_grasping`.
- The expert pinches the wall on the side facing the robot, at the middle of the ring
  segment nearest that direction (the finger pads lie flat on one box).

Task frame: origin on the table at the boundary's centre, x away from the robot, z up.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert, rig
from tasks.base import RigTask
from tasks.registry import register_task

COLOR_NAMES = tuple(build.COLORS)  # variation i -> target colour i
TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)  # TCP z down, fingers closing along world y



@register_task
class PickUpCup(RigTask):
    NAME = "pick_up_cup"
    GROUP = "A"
    VARIATIONS = tuple(
        (f"pick up the {c} cup", f"grasp the {c} cup and lift it", f"lift the {c} cup",
         f"pick the {c} cup up off the table")
        for c in COLOR_NAMES
    )
    CONTROL_STEP_BUDGET = 300
    MACRO_STEP_BUDGET = 8  # 1.5 x the most keyframes (5) in 10 expert demos

    CUP_RADIUS = 0.047  # m, outside (9.4 cm diameter)
    CUP_HEIGHT = 0.14  # m
    WALL = 0.005  # m, wall thickness
    BOTTOM = 0.008  # m, bottom disc thickness
    N_SEGMENTS = 24  # boxes in the wall's ring
    CUP_MASS = 0.157  # kg
    BOUNDARY_HALF = (0.10, 0.16)  # m (x, y), the spawn boundary in the task frame
    MIN_SPACING = 0.20  # m between the cups' centres
    ZONE_HALF = (0.025, 0.025, 0.0125)  # m, the 5 x 5 x 2.5 cm start zone, on the table
    PINCH_DEPTH = 0.02  # m, TCP below the rim when pinching
    ABOVE_RIM = 0.06  # m, TCP above the rim before going down
    LIFT_Z = 0.38  # m, TCP height after the lift (RLBench)

    # -- scene -------------------------------------------------------------------------
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.cups = [self._build_cup(name) for name in ("target_cup", "distractor_cup")]
        self.target = self.cups[0]
        self.distractor = self.cups[1]
        self._zone_shapes = self._fcl_shapes(self.target)

    def _build_cup(self, name):
        b = self.scene.create_actor_builder()
        r_mid = self.CUP_RADIUS - self.WALL / 2
        seg_half = (self.WALL / 2, self.CUP_RADIUS * np.tan(np.pi / self.N_SEGMENTS), self.CUP_HEIGHT / 2)
        disc_r = self.CUP_RADIUS - self.WALL / 2  # reaches halfway into the wall
        volume = self.N_SEGMENTS * 8 * np.prod(seg_half) + np.pi * disc_r**2 * self.BOTTOM
        density = self.CUP_MASS / volume
        mat = sapien.physx.PhysxMaterial(1.0, 1.0, 0.0)
        look = build.material((1.0, 1.0, 1.0), roughness=0.4)
        for i in range(self.N_SEGMENTS):
            a = self.segment_angle(i)
            pose = sapien.Pose(p=[r_mid * np.cos(a), r_mid * np.sin(a), self.CUP_HEIGHT / 2], q=build.yaw_quat(a))
            b.add_box_collision(pose=pose, half_size=list(seg_half), material=mat, density=density)
            b.add_box_visual(pose=pose, half_size=list(seg_half), material=look)
        disc = sapien.Pose(p=[0.0, 0.0, self.BOTTOM / 2], q=build.AXIS_FRAME["z"])  # SAPIEN cylinders run along x
        b.add_cylinder_collision(pose=disc, radius=disc_r, half_length=self.BOTTOM / 2, material=mat, density=density)
        b.add_cylinder_visual(pose=disc, radius=disc_r, half_length=self.BOTTOM / 2, material=look)
        b.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.1])
        return b.build(name=name)

    def segment_angle(self, i: int) -> float:
        """Direction (cup frame) of the middle of wall segment i."""
        return 2 * np.pi * i / self.N_SEGMENTS

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.frame = sapien.Pose(p=[rng.uniform(-0.04, 0.04), rng.uniform(-0.05, 0.05), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(15), np.deg2rad(15))))
        self.color_name = COLOR_NAMES[self.variation]
        others = [c for c in COLOR_NAMES if c != self.color_name]
        self.distractor_color = others[int(rng.integers(len(others)))]
        points = build.spread_points(rng, len(self.cups), self.BOUNDARY_HALF, self.MIN_SPACING)
        for cup, name, xy in zip(self.cups, (self.color_name, self.distractor_color), points):
            cup.set_pose(self.frame * sapien.Pose(p=[*xy, 0.0], q=build.yaw_quat(rng.uniform(-np.pi, np.pi))))
            cup.set_linear_velocity(torch.zeros(1, 3))
            cup.set_angular_velocity(torch.zeros(1, 3))
            build.set_color(cup, build.COLORS[name])
        # the sensor: a box on the table under the target's start centre, turned with it
        start = self.target.pose
        self.zone = sapien.Pose(p=[*start.p[0].cpu().numpy()[:2], self.ZONE_HALF[2]], q=start.q[0].cpu().numpy())

    # -- success -----------------------------------------------------------------------
    @staticmethod
    def _fcl_shapes(actor):
        """(fcl geometry, pose in the actor's frame) of each collision shape of `actor`."""
        import sapien.physx as physx
        from mplib.pymp.collision_detection import fcl

        comp = actor._objs[0].find_component_by_type(physx.PhysxRigidDynamicComponent)
        out = []
        for shape in comp.get_collision_shapes():
            if isinstance(shape, physx.PhysxCollisionShapeBox):
                out.append((fcl.Box(*(2 * np.asarray(shape.half_size))), shape.local_pose))
            elif isinstance(shape, physx.PhysxCollisionShapeCylinder):
                # SAPIEN cylinders run along local x, fcl's along z
                along_z = sapien.Pose(q=build.quat_wxyz(Rotation.from_euler("y", 90, degrees=True)))
                out.append((fcl.Cylinder(shape.radius, 2 * shape.half_length), shape.local_pose * along_z))
            else:
                raise TypeError(f"{actor.name}: no exact test for collision shape {type(shape).__name__}")
        return out

    def in_zone(self) -> bool:
        """Any part of the target cup inside its start zone (what the RLBench sensor detects)."""
        from mplib.pymp.collision_detection import fcl

        zone = fcl.CollisionObject(fcl.Box(*(2 * np.asarray(self.ZONE_HALF))), self.zone.p, self.zone.q)
        p = self.target.pose
        cup = sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())
        request = fcl.CollisionRequest()
        for geom, local in self._zone_shapes:
            w = cup * local
            if fcl.collide(zone, fcl.CollisionObject(geom, w.p, w.q), request).is_collision():
                return True
        return False

    def grasped(self) -> bool:
        return bool(self.agent.is_grasping(self.target)[0])

    def evaluate(self):
        inside = self.in_zone()
        # the contact query only where it decides (it costs more than the physics step)
        return {"success": torch.tensor([not inside and self.grasped()]), "in_start_zone": torch.tensor([inside])}

    def failure_detail(self) -> str:
        p = self.target.pose.p[0].cpu().numpy()
        moved = np.linalg.norm(p[:2] - self.zone.p[:2])
        return (f"{self.color_name} cup {'grasped' if self.grasped() else 'not grasped'}, "
                f"{'still in' if self.in_zone() else 'off'} its start zone: bottom at z {p[2]:.3f}, "
                f"{moved:.3f} m from the start centre")

    # -- expert ------------------------------------------------------------------------
    def pinch(self, cup=None):
        """(wall point at rim height, hand rotation) on `cup` (default: the target): the
        middle of the wall segment facing the robot, fingers closing across the wall."""
        cup = self.target if cup is None else cup
        p, q = cup.pose.p[0].cpu().numpy(), cup.pose.q[0].cpu().numpy()
        yaw = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_euler("xyz")[2]
        toward = np.arctan2(0.0 - p[1], rig.ROBOT_BASE_X - p[0])  # towards the robot's base
        step = 2 * np.pi / self.N_SEGMENTS
        phi = yaw + np.round((toward - yaw) / step) * step  # world direction of that segment's middle
        r_mid = self.CUP_RADIUS - self.WALL / 2
        wall = np.array([p[0] + r_mid * np.cos(phi), p[1] + r_mid * np.sin(phi), p[2] + self.CUP_HEIGHT])
        # hand y (the closing axis) along the radius; of the two such yaws, the one within 90 degrees of rest
        theta = (phi + np.pi / 2 + np.pi / 2) % np.pi - np.pi / 2
        return wall, Rotation.from_euler("z", theta) * TOP_DOWN

    def expert(self):
        rim, hand = self.pinch()
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(expert.with_rotation(rim + [0.0, 0.0, self.ABOVE_RIM], hand))
        yield expert.Line(expert.with_rotation(rim - [0.0, 0.0, self.PINCH_DEPTH], hand), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0, steps=15)
        yield expert.Line(expert.with_rotation([rim[0], rim[1], self.LIFT_Z], hand))
