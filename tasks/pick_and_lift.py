"""pick_and_lift (group A): pick up the cube of the named colour and lift it to the target.

RLBench: a 5 cm target cube and two 5 cm distractor cubes on a spawn boundary, at least
0.1 m from each other and from the success detector, whose xy is sampled on the same
boundary; 20 colour variations (the target's colour), the distractors take two other
colours. The detector is a proximity sensor, a 90-degree cone 5 cm long pointing down
from its apex 0.248 m above the table, shown as a green sphere 8 cm in diameter at
~0.23 m. Success: the target grasped and detected by the sensor. Expert: top-down
pre-grasp 4.3 cm above the grasp -> down to the grasp -> close -> lift -> move to the
marker.

Departures:
- Colours: the target takes build.COLORS in order (variation i = colour i); the two
  distractors take two other colours of that list, drawn per episode.
- The boundary's size was not found: ours is 24 x 36 cm, centred on the task frame,
  which is placed so that every spawn point is within 0.72 m of the Panda's base (a
  top-down grasp on the table is comfortable there).
- "Detected" is exact: the target's collision box intersects the cone (the sensor's
  volume), tested with FCL (any part of the cube inside, as a proximity sensor sees it);
  "grasped" is ManiSkill's `is_grasping` (both finger pads pressing on the cube).
- The lift after the grasp (10 cm straight up, then a planned move that puts the cube's
  centre on the marker's centre) is our choice: the RLBench lift height was not found.
- The marker is visual only (RLBench's sensor visual is not collidable), so the planner
  and the cubes pass through it.

Task frame: origin on the table at the boundary's centre, x away from the robot, z up.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

COLOR_NAMES = tuple(build.COLORS)  # variation i -> target colour i
TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)  # TCP z down, fingers closing along world y
MARKER_RGB = (0.0, 1.0, 0.0)



@register_task
class PickAndLift(RigTask):
    NAME = "pick_and_lift"
    GROUP = "A"
    VARIATIONS = tuple(
        (f"pick up the {c} block and lift it up to the target", f"grasp the {c} block to the target",
         f"lift the {c} block up to the target", f"pick up the {c} cube and raise it to the green sphere")
        for c in COLOR_NAMES
    )
    CONTROL_STEP_BUDGET = 300
    MACRO_STEP_BUDGET = 9  # 1.5 x the most keyframes (6) in 10 expert demos

    CUBE_HALF = 0.025  # m (5 cm cube)
    CUBE_MASS = 0.1  # kg
    N_DISTRACTORS = 2
    BOUNDARY_HALF = (0.12, 0.18)  # m (x, y), the spawn boundary in the task frame
    MIN_SPACING = 0.10  # m between cube centres, and from the detector's xy (RLBench min_distance)
    MARKER_RADIUS = 0.04  # m (8 cm sphere)
    MARKER_Z = 0.23  # m, sphere centre above the table
    CONE_APEX_Z = 0.248  # m, the sensor's apex; the cone points down from it
    CONE_LENGTH = 0.05  # m
    CONE_RADIUS = 0.05  # m at its base: a 90-degree cone (45-degree half angle), 5 cm long
    PRE_GRASP = 0.043  # m above the grasp (RLBench)
    LIFT = 0.10  # m, the straight lift after the grasp

    # -- scene -------------------------------------------------------------------------
    def _load_scene(self, options: dict):
        super()._load_scene(options)
        half = [self.CUBE_HALF] * 3
        self.target = build.box_actor(self.scene, "target_cube", half, (1.0, 1.0, 1.0), mass=self.CUBE_MASS, friction=1.0)
        self.distractors = [
            build.box_actor(self.scene, f"distractor_cube_{i}", half, (1.0, 1.0, 1.0), mass=self.CUBE_MASS, friction=1.0)
            for i in range(self.N_DISTRACTORS)
        ]
        b = self.scene.create_actor_builder()
        b.add_sphere_visual(radius=self.MARKER_RADIUS, material=build.material(MARKER_RGB, roughness=0.4))
        b.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.5])
        self.marker = b.build_kinematic(name="success_marker")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.frame = sapien.Pose(p=[rng.uniform(-0.05, 0.03), rng.uniform(-0.04, 0.04), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(15), np.deg2rad(15))))
        self.color_name = COLOR_NAMES[self.variation]
        others = [c for c in COLOR_NAMES if c != self.color_name]
        self.distractor_colors = [others[i] for i in rng.choice(len(others), size=self.N_DISTRACTORS, replace=False)]
        # the detector first, then the cubes, each >= MIN_SPACING from all drawn before
        points = build.spread_points(rng, 2 + self.N_DISTRACTORS, self.BOUNDARY_HALF, self.MIN_SPACING)
        self.marker_world = build.pose_to_world(self.frame, [*points[0], self.MARKER_Z])[:3]
        self.marker.set_pose(sapien.Pose(p=self.marker_world.tolist()))
        for cube, name, xy in zip([self.target, *self.distractors], [self.color_name, *self.distractor_colors], points[1:]):
            yaw = rng.uniform(-np.pi / 4, np.pi / 4)
            cube.set_pose(self.frame * sapien.Pose(p=[*xy, self.CUBE_HALF], q=build.yaw_quat(yaw)))
            cube.set_linear_velocity(torch.zeros(1, 3))
            cube.set_angular_velocity(torch.zeros(1, 3))
            build.set_color(cube, build.COLORS[name])

    # -- success -----------------------------------------------------------------------
    def _target_pose(self):
        p = self.target.pose
        return p.p[0].cpu().numpy().astype(np.float64), p.q[0].cpu().numpy().astype(np.float64)

    def in_cone(self) -> bool:
        """The target's box intersects the sensor's cone (apex up at CONE_APEX_Z, opening down)."""
        from mplib.pymp.collision_detection import fcl

        pos, q = self._target_pose()
        cube = fcl.CollisionObject(fcl.Box(*([2 * self.CUBE_HALF] * 3)), pos, q)
        # an fcl cone is centred on its axis' midpoint with the apex at +z: upright = apex up
        centre = np.array([*self.marker_world[:2], self.CONE_APEX_Z - self.CONE_LENGTH / 2])
        cone = fcl.CollisionObject(fcl.Cone(self.CONE_RADIUS, self.CONE_LENGTH), centre, np.array([1.0, 0.0, 0.0, 0.0]))
        return bool(fcl.collide(cube, cone, fcl.CollisionRequest()).is_collision())

    def grasped(self) -> bool:
        return bool(self.agent.is_grasping(self.target)[0])

    def evaluate(self):
        inside = self.in_cone()
        # the contact query only where it decides (it costs more than the physics step)
        return {"success": torch.tensor([inside and self.grasped()]), "in_cone": torch.tensor([inside])}

    def failure_detail(self) -> str:
        pos, _ = self._target_pose()
        off = np.linalg.norm(pos[:2] - self.marker_world[:2])
        return (f"{self.color_name} cube {'grasped' if self.grasped() else 'not grasped'}, "
                f"{'touching' if self.in_cone() else 'outside'} the sensor cone: centre {off:.3f} m from its axis at "
                f"z {pos[2]:.3f} (cone z {self.CONE_APEX_Z - self.CONE_LENGTH:.3f}-{self.CONE_APEX_Z})")

    # -- expert ------------------------------------------------------------------------
    def grasp_rotation(self, q_wxyz) -> Rotation:
        """Top-down, fingers closing across a pair of the cube's faces: of the four such
        hands, the one whose yaw is nearest the resting hand's (|yaw| <= 45 degrees)."""
        yaw = Rotation.from_quat([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]]).as_euler("xyz")[2]
        yaw = (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
        return Rotation.from_euler("z", yaw) * TOP_DOWN

    def expert(self):
        pos, q = self._target_pose()
        hand = self.grasp_rotation(q)
        grasp = np.array([pos[0], pos[1], pos[2]])  # TCP at the cube's centre
        yield expert.Grip(1.0, steps=3)
        yield expert.Plan(expert.with_rotation(grasp + [0.0, 0.0, self.PRE_GRASP], hand))
        yield expert.Line(expert.with_rotation(grasp, hand), speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(expert.with_rotation(grasp + [0.0, 0.0, self.LIFT], hand))
        # the cube's centre (= the TCP) to the sphere's centre, inside the cone
        yield expert.Plan(expert.with_rotation([*self.marker_world[:2], self.MARKER_Z], hand), ignore=("target_cube",))
