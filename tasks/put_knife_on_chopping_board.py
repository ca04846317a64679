"""put_knife_on_chopping_board (group A): take the knife out of its block and lay it on the board.

RLBench: a chopping board 26 x 20 x 1.5 cm; a knife block ~8 x 5 x 15.5 cm tilted 5
degrees; the knife upright in a slot of the block (blade 1 mm x 3.9 x 13.9 cm, handle
~1.5 x 3 x 8.6 cm). Success: the knife on the board (a 25 x 20 cm zone over it), then the
gripper empty. Expert: side grasp of the handle -> 15 cm straight up -> turn 90 degrees
flat -> place, open.

Our block (a mesh in RLBench) is a box on a flat foot, leaning 5 degrees away from the
robot, with one slot 6 mm x 4.5 cm running 14.3 cm down from its top; the knife hangs in
it by its handle, which rests on the block's top, its flat faces towards the robot. The
side grasp comes from the robot's side at the handle's flat face, the fingers closing
across its 3 cm width, pitched 30 degrees below level (a level hand this low sits at the
Panda's joint limits). "15 cm up" is along the slot, since a lift straight up in the world
would drag the tilted blade through the slot's walls. The 90-degree turn is about the
knife's width: it lays the knife flat, blade towards the robot, under a hand that points
down (tilted back 25 degrees, as the grasp was pitched). The turn is planned in joint
space, as a straight Cartesian turn runs the wrist into its limits. The knife is placed
as it is actually held (read off the simulation after the turn), its middle over the
board's centre, and let go just above the board. The block stays within ~0.6 m of the
robot's base: the turned hand above it is out of the Panda's reach further away.
The success test is exact on the knife's pose: its middle over the board's 25 x 20 cm
zone, its bounding box resting on the board (its lowest point no more than 3 mm under
the board's top, its highest no more than 5 cm above: lying, not standing), and the
gripper not holding it.

Task frame: origin on the table between the block and the board, x away from the robot,
z up; the block stands to its left (+y), the board to its right, both square to it.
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

TILT = np.deg2rad(5.0)
# The block leans its top away from the robot: a turn about the frame's y.
TILT_ROT = Rotation.from_euler("y", TILT)
# Side grasp in the block's (tilted) frame: the hand points along +x at the handle's
# flat face, fingers closing along y (the knife's width), the hand's x down the knife.
# Columns: the hand's x, y, z in the block frame.
SIDE_GRASP = Rotation.from_matrix([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
# pitched 25 degrees further down (30 below level)
GRASP_ROT = Rotation.from_euler("y", 25, degrees=True) * SIDE_GRASP
# The 90-degree turn flat: about the knife's width (the hand's y), hand ending pointing down.
TURN = Rotation.from_euler("y", np.pi / 2)


@register_task
class PutKnifeOnChoppingBoard(RigTask):
    NAME = "put_knife_on_chopping_board"
    GROUP = "A"
    VARIATIONS = (("put the knife on the chopping board", "slide the knife out of the knife block and put it down on the chopping board",
                   "place the knife onto the chopping board", "pick up the knife and leave it on the chopping board",
                   "move the knife from the holder to the chopping board"),)
    CONTROL_STEP_BUDGET = 700
    MACRO_STEP_BUDGET = 17  # 1.5 x the most keyframes (11) in 10 expert demos

    BOARD_HALF = (0.13, 0.10, 0.0075)  # m, 26 x 20 x 1.5 cm (long side along x)
    ZONE_HALF = (0.125, 0.10)  # m, the 25 x 20 cm success zone over the board
    BLOCK_HALF = (0.025, 0.04, 0.0775)  # m, 5 (x) x 8 (y) x 15.5 cm, in its tilted frame
    FOOT_HALF = (0.035, 0.045, 0.004)  # m, the flat foot it stands on
    SLOT_HALF = (0.003, 0.0225)  # m, the slot's opening (x, y)
    SLOT_FLOOR = 0.012  # m above the block's bottom
    BLADE_HALF = (0.0005, 0.0195, 0.0695)  # m: 1 mm thick (x), 3.9 wide (y), 13.9 long (z)
    HANDLE_HALF = (0.0075, 0.015, 0.043)  # m: 1.5 thick, 3 wide, 8.6 long
    KNIFE_MASS = 0.1  # kg
    FINGERTIP_REACH, FINGER_HALF_WIDTH = 0.0095, 0.011  # m, the Panda's finger pads beyond the TCP and across
    FINGERTIP_CLEARANCE = 0.004  # m, fingertips above the board when the knife is let go
    LIFT = 0.15  # m, along the slot (RLBench)
    PRE_GRASP_RISE = 0.06  # m, the free move ends this far above the pre-grasp
    LYING_HEIGHT = 0.05  # m, the knife's top at most this far above the board
    SINK = 0.003  # m, the knife's bottom at most this far below the board's top

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        wood = build.material((0.35, 0.22, 0.12))  # dark wood: the block stands out from the table
        self.board = build.box_actor(self.scene, "chopping_board", self.BOARD_HALF, (0.93, 0.9, 0.82), kind="kinematic")
        # the block: a foot on the table and the tilted body around one slot
        b = self.scene.create_actor_builder()
        b.add_box_collision(pose=sapien.Pose(p=[0.0, 0.0, self.FOOT_HALF[2]]), half_size=list(self.FOOT_HALF))
        b.add_box_visual(pose=sapien.Pose(p=[0.0, 0.0, self.FOOT_HALF[2]]), half_size=list(self.FOOT_HALF), material=wood)
        bx, by, bz = self.BLOCK_HALF
        sx, sy = self.SLOT_HALF
        top, floor = 2 * bz, self.SLOT_FLOOR
        wall_h = (top - floor) / 2
        pieces = [((bx, by, floor / 2), [0.0, 0.0, floor / 2]),  # under the slot
                  (((bx - sx) / 2, by, wall_h), [-(bx + sx) / 2, 0.0, floor + wall_h]),  # in front of it
                  (((bx - sx) / 2, by, wall_h), [(bx + sx) / 2, 0.0, floor + wall_h]),  # behind it
                  ((sx, (by - sy) / 2, wall_h), [0.0, (by + sy) / 2, floor + wall_h]),  # beside it
                  ((sx, (by - sy) / 2, wall_h), [0.0, -(by + sy) / 2, floor + wall_h])]
        # the body's frame: tilted, and raised so that its lowest edge meets the foot's top
        self.block_tilt = sapien.Pose(p=[0.0, 0.0, 2 * self.FOOT_HALF[2] + bx * np.sin(TILT)], q=build.quat_wxyz(TILT_ROT))
        for half, p in pieces:
            pose = self.block_tilt * sapien.Pose(p=p)
            b.add_box_collision(pose=pose, half_size=list(half))
            b.add_box_visual(pose=pose, half_size=list(half), material=wood)
        b.initial_pose = sapien.Pose()
        self.block = b.build_kinematic(name="knife_block")
        # the knife, in its own frame: origin where blade meets handle, z along the knife
        # (handle up), x across its thickness, y across its width
        k = self.scene.create_actor_builder()
        volume = 8 * np.prod(self.BLADE_HALF) + 8 * np.prod(self.HANDLE_HALF)
        grip = sapien.physx.PhysxMaterial(1.5, 1.5, 0.0)
        blade = sapien.Pose(p=[0.0, 0.0, -self.BLADE_HALF[2]])
        handle = sapien.Pose(p=[0.0, 0.0, self.HANDLE_HALF[2]])
        k.add_box_collision(pose=blade, half_size=list(self.BLADE_HALF), density=self.KNIFE_MASS / volume, material=grip)
        k.add_box_visual(pose=blade, half_size=list(self.BLADE_HALF), material=build.material((0.55, 0.57, 0.6), roughness=0.2))
        k.add_box_collision(pose=handle, half_size=list(self.HANDLE_HALF), density=self.KNIFE_MASS / volume, material=grip)
        k.add_box_visual(pose=handle, half_size=list(self.HANDLE_HALF), material=build.material((0.1, 0.1, 0.1)))
        k.initial_pose = sapien.Pose(p=[-1.0, 0.0, 0.1])
        self.knife = k.build(name="knife")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        # near enough to the robot that the hand, turned with the knife above the block,
        # stays within reach (docstring)
        self.frame = sapien.Pose(p=[rng.uniform(-0.05, 0.03), rng.uniform(-0.04, 0.04), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(10), np.deg2rad(10))))
        # the block to the left, clear of the resting hand; the board to the right
        self.block_local = np.array([rng.uniform(-0.02, 0.01), rng.uniform(0.17, 0.20), 0.0])
        self.board_local = np.array([rng.uniform(-0.04, 0.0), rng.uniform(-0.14, -0.10), self.BOARD_HALF[2]])
        self.block_pose = self.frame * sapien.Pose(p=list(self.block_local))
        self.block.set_pose(self.block_pose)
        self.board.set_pose(self.frame * sapien.Pose(p=list(self.board_local)))
        # hanging in the slot, the handle's bottom face on the block's top
        self.knife.set_pose(self.block_pose * self.block_tilt * sapien.Pose(p=[0.0, 0.0, 2 * self.BLOCK_HALF[2] + 0.0005]))
        self.knife.set_linear_velocity(torch.zeros(1, 3))
        self.knife.set_angular_velocity(torch.zeros(1, 3))

    # -- success -----------------------------------------------------------------------
    def _knife_local(self) -> sapien.Pose:
        p = self.knife.pose
        return self.frame.inv() * sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())

    def knife_box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre, low, high): the knife's middle and its bounding box, in the task frame."""
        pose = self._knife_local()
        r = Rotation.from_quat([pose.q[1], pose.q[2], pose.q[3], pose.q[0]])
        m = np.abs(r.as_matrix())
        lows, highs = [], []
        for half, z in ((self.BLADE_HALF, -self.BLADE_HALF[2]), (self.HANDLE_HALF, self.HANDLE_HALF[2])):
            c = np.asarray(pose.p) + r.apply([0.0, 0.0, z])
            e = m @ np.asarray(half)
            lows.append(c - e)
            highs.append(c + e)
        centre = np.asarray(pose.p) + r.apply([0.0, 0.0, self.HANDLE_HALF[2] - self.BLADE_HALF[2]])
        return centre, np.min(lows, axis=0), np.max(highs, axis=0)

    def evaluate(self):
        centre, low, high = self.knife_box()
        board_top = 2 * self.BOARD_HALF[2]
        over = bool(np.all(np.abs(centre[:2] - self.board_local[:2]) <= self.ZONE_HALF))
        resting = bool(low[2] >= board_top - self.SINK and high[2] <= board_top + self.LYING_HEIGHT)
        # the contact query only where it decides (it costs more than the physics step)
        ok = over and resting and not bool(self.agent.is_grasping(self.knife)[0])
        return {"success": torch.tensor([ok])}

    def failure_detail(self) -> str:
        centre, low, high = self.knife_box()
        held = "held" if bool(self.agent.is_grasping(self.knife)[0]) else "not held"
        return (f"knife centre {np.round(centre, 3).tolist()}, height {low[2]:.3f} - {high[2]:.3f}, {held}; "
                f"board centre {np.round(self.board_local[:2], 3).tolist()}, top at {2 * self.BOARD_HALF[2]:.3f} (task frame)")

    # -- expert ------------------------------------------------------------------------
    def _pose(self, entity_pose) -> sapien.Pose:
        return sapien.Pose(p=entity_pose.p[0].cpu().numpy(), q=entity_pose.q[0].cpu().numpy())

    def _place_pose(self, hand: sapien.Pose, knife: sapien.Pose) -> np.ndarray:
        """The hand pose that lays the knife, held as it is now (`hand`, `knife` in the
        world), flat on the board: its middle over the board's centre, the handle's lower
        face 2 mm above the board, raised if the fingertips would touch the board."""
        board_top = 2 * self.BOARD_HALF[2]
        middle = self.HANDLE_HALF[2] - self.BLADE_HALF[2]  # along the knife's z from its origin
        # flat: the knife's z along the frame's x (handle away from the robot), its x down
        origin = self.board_local + [-middle, 0.0, board_top + self.HANDLE_HALF[0] + 0.002 - self.board_local[2]]
        knife_goal = self.frame * sapien.Pose(p=list(origin), q=build.quat_wxyz(TURN))
        goal = knife_goal * (knife.inv() * hand)
        r = Rotation.from_quat(goal.q[[1, 2, 3, 0]])
        # the fingertips' lowest corner: along the approach and across the finger's width
        low = goal.p[2] - self.FINGERTIP_REACH * abs(r.apply([0, 0, 1])[2]) - self.FINGER_HALF_WIDTH * abs(r.apply([1, 0, 0])[2])
        world_board_top = self.frame.p[2] + board_top
        lift = max(0.0, world_board_top + self.FINGERTIP_CLEARANCE - low)
        return np.concatenate([goal.p + [0.0, 0.0, lift], goal.q if goal.q[0] >= 0 else -goal.q])

    def expert(self):
        tilted = self.block_pose * self.block_tilt  # the block's tilted frame
        handle = np.array([0.0, 0.0, 2 * self.BLOCK_HALF[2] + self.HANDLE_HALF[2]])  # its middle, in the block's frame
        up = handle + [0.0, 0.0, self.LIFT]
        # the hand rolled either way grips the handle alike: take the roll whose grasp,
        # lift and turn the arm reaches best
        rolls = [GRASP_ROT, GRASP_ROT * Rotation.from_euler("z", np.pi)]
        margin = lambda r: min(reach_margin(self, build.pose_to_world(tilted, p, q))  # noqa: E731
                               for p, q in ((handle, r), (up, r), (up, TURN * r)))
        hand = max(rolls, key=margin)
        grasp = build.pose_to_world(tilted, handle, hand)
        yield expert.Grip(1.0, steps=3)
        pre = expert.retreat(grasp, 0.10)
        # from above: a free move straight to the pre-grasp can sweep the fingers through the handle
        yield expert.Plan(pre + np.array([0.0, 0.0, self.PRE_GRASP_RISE, 0.0, 0.0, 0.0, 0.0]))
        yield expert.Line(pre)
        yield expert.Line(grasp, speed=expert.CONTACT_SPEED)
        yield expert.Grip(0.0)
        yield expert.Line(build.pose_to_world(tilted, up, hand), speed=expert.CONTACT_SPEED)
        # planned, not straight: a straight Cartesian turn this large can run the wrist
        # into its limits (the controller then drifts off the line)
        yield expert.Plan(build.pose_to_world(tilted, up, TURN * hand), ignore=("knife",), speed_scale=0.4)
        # place the knife as it is held now (it may have turned a little in the fingers)
        place = self._place_pose(self._pose(self.agent.tcp.pose), self._pose(self.knife.pose))
        above = place + np.array([0.0, 0.0, 0.08, 0.0, 0.0, 0.0, 0.0])
        yield expert.Plan(above, ignore=("knife",), speed_scale=0.5)
        yield expert.Line(place, speed=expert.CONTACT_SPEED)
        yield expert.Grip(1.0)
        yield expert.Line(above)
