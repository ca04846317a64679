"""The open-front safe with shelves and the stack of bank notes, shared by
put_money_in_safe and take_money_out_safe (one source of truth for their geometry).

RLBench: safe 29 x 23.6 x 49.4 cm (width x depth x height) with boards at z 0.01 / 0.156 /
0.311 / 0.482; a note stack 12.6 x 5.3 x 3.2 cm, 0.5 kg; a 20 x 20 cm success zone on each
shelf. We read the four heights as the floor's and the two shelves' top faces and the
roof's underside, with 1 cm boards (the roof 1.2 cm, up to 49.4 cm).

Safe frame: origin on the table at the middle of the safe's open front, x into the safe
(away from the robot), y to the robot's left, z up. A stack's own frame: x along its
length, z up through its thickness.

The hand holds a stack by its near end ("pitched grasp of the stack edge"), pitched 55
degrees down with the fingers closing across the stack's width; it keeps that pitch while
carrying, so the stack stays level. At 45 degrees the Panda's wrist joint nears its limit
at the low poses in front of the bottom shelf and on the table; at 60 the pitched hand no
longer fits the bottom compartment (13.6 cm clear) with the TCP 3 cm inside. The palm
clears the stack's near end when the fingers grip 2.5 cm from it.
"""

from __future__ import annotations

import numpy as np
import sapien
from scipy.spatial.transform import Rotation

from harness.planner import reach_margin
from tasks import build

WIDTH, DEPTH, HEIGHT = 0.29, 0.236, 0.494  # m, safe outside (y, x, z)
BOARD = 0.01  # m, walls, floor and shelves
SHELF_TOPS = (0.01, 0.156, 0.311)  # m, top faces of the floor and the two shelves
ROOF_BOTTOM = 0.482  # m, underside of the roof
SHELVES = ("bottom", "middle", "top")  # variation index -> shelf
ZONE_HALF = (0.10, 0.10)  # m, the 20 x 20 cm zone on a shelf (x, y), centred in the compartment

STACK_HALF = (0.063, 0.0265, 0.016)  # m: length (x), width (y), thickness (z)
STACK_MASS = 0.5  # kg
STACK_FRICTION = 1.0
STACK_RGB = (0.45, 0.62, 0.42)  # bank-note green
SAFE_RGB = (0.32, 0.34, 0.37)

GRASP_PITCH = np.deg2rad(55.0)
GRASP_FROM_END = 0.025  # m, TCP behind the stack's near end, along its length
GRASP_ABOVE = 0.003  # m, TCP above the stack's mid-thickness (fingertips clear the floor)
# The hand in a stack's frame: approach along the stack's +x pitched down, fingers closing
# along its y. Columns: the hand's x, y, z in the stack frame.
GRASP_ROT = build.front_grasp(GRASP_PITCH)
GRASP_ROLLS = (GRASP_ROT, GRASP_ROT * Rotation.from_euler("z", np.pi))  # the same grasp, hand rolled either way
GRASP_OFFSET = np.array([-STACK_HALF[0] + GRASP_FROM_END, 0.0, GRASP_ABOVE])  # TCP in the stack's frame


def shelf_floor(shelf: int) -> float:
    return SHELF_TOPS[shelf]


def shelf_ceiling(shelf: int) -> float:
    """Underside of the board above a shelf."""
    return SHELF_TOPS[shelf + 1] - BOARD if shelf + 1 < len(SHELF_TOPS) else ROOF_BOTTOM


def zone_centre(shelf: int) -> np.ndarray:
    """Middle of a shelf's zone footprint, on the shelf (safe frame)."""
    inner_depth = DEPTH - BOARD
    return np.array([inner_depth / 2, 0.0, shelf_floor(shelf)])


def in_shelf_zone(local_p, shelf: int) -> bool:
    """A point (safe frame) inside a shelf's 20 x 20 cm zone, between the shelf and the board above."""
    x, y, z = (float(v) for v in local_p)
    c = zone_centre(shelf)
    return bool(abs(x - c[0]) <= ZONE_HALF[0] and abs(y - c[1]) <= ZONE_HALF[1] and shelf_floor(shelf) < z < shelf_ceiling(shelf))


def draw_frame(rng) -> sapien.Pose:
    """The safe's pose for an episode: on the robot's right, far enough out that the low
    pitched poses in front of its bottom shelf leave the Panda's wrist joint room (it nears
    its limit closer in), turned by up to 10 degrees."""
    return sapien.Pose(p=[rng.uniform(0.25, 0.29), rng.uniform(-0.15, -0.09), 0.0],
                       q=build.yaw_quat(rng.uniform(-np.deg2rad(10), np.deg2rad(10))))


def build_safe(scene, name: str = "safe"):
    """The safe as one kinematic actor (origin = safe frame), open at the front."""
    b = scene.create_actor_builder()
    mat = build.material(SAFE_RGB, roughness=0.4)
    w, d, t = WIDTH, DEPTH, BOARD
    boards = [((d / 2, w / 2, z1 / 2 - z0 / 2), [d / 2, 0.0, (z0 + z1) / 2])
              for z0, z1 in [(top - t, top) for top in SHELF_TOPS[1:]] + [(0.0, SHELF_TOPS[0]), (ROOF_BOTTOM, HEIGHT)]]
    boards += [((d / 2, t / 2, HEIGHT / 2), [d / 2, y, HEIGHT / 2]) for y in (-w / 2 + t / 2, w / 2 - t / 2)]  # sides
    boards += [((t / 2, w / 2, HEIGHT / 2), [d - t / 2, 0.0, HEIGHT / 2])]  # back
    build.add_boxes(b, boards, mat)
    b.initial_pose = sapien.Pose()
    return b.build_kinematic(name=name)


def build_stack(scene, name: str, rgb=STACK_RGB):
    """A stack of bank notes (a box, 0.5 kg), parked off the table until placed."""
    return build.box_actor(scene, name, STACK_HALF, rgb, mass=STACK_MASS, friction=STACK_FRICTION,
                           pose=sapien.Pose(p=[-1.0, 0.0, 0.1]))


def actor_pose(actor) -> sapien.Pose:
    p = actor.pose
    return sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())


def local_pose(frame: sapien.Pose, actor) -> sapien.Pose:
    """An actor's pose in a task frame."""
    return frame.inv() * actor_pose(actor)


def yaw_of(pose: sapien.Pose) -> float:
    """Rotation about z of a pose (its x axis projected on the horizontal plane)."""
    q = pose.q
    x_axis = Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply([1.0, 0.0, 0.0])
    return float(np.arctan2(x_axis[1], x_axis[0]))


def grasp_pose(frame: sapien.Pose, centre, yaw: float, hand: Rotation = GRASP_ROT) -> np.ndarray:
    """World TCP pose that holds a level stack whose centre is at `centre` (in `frame`),
    turned by `yaw` about z, by its near end."""
    stack = sapien.Pose(p=list(centre), q=build.yaw_quat(yaw))
    return build.pose_to_world(frame * stack, GRASP_OFFSET, hand)


def best_roll(task, holds) -> Rotation:
    """The hand roll (of the two equivalent ones) the arm reaches best at every hold, each
    (frame, stack centre in that frame, stack yaw): its worst joint-limit margin over them."""
    def margin(r):
        return min(reach_margin(task, grasp_pose(frame, c, yaw, r)) for frame, c, yaw in holds)

    return max(GRASP_ROLLS, key=margin)


def moved(pose_world: np.ndarray, frame: sapien.Pose, delta) -> np.ndarray:
    """A world pose translated by `delta` given in the axes of `frame` (orientation kept)."""
    q = frame.q
    shift = Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply(np.asarray(delta, dtype=float))
    return np.concatenate([pose_world[:3] + shift, pose_world[3:]])
