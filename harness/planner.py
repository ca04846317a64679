"""mplib motion planning for the Panda (the planner of the `act3d_planner` baseline and of
the scripted experts' free moves). Poses given to the planner are in the robot base frame."""

from __future__ import annotations

import contextlib
import functools
import os
import sys

PLANNER_MOVE_GROUP = "panda_hand_tcp"


class PlanningFailure(Exception):
    """No motion to a pose: `reason` is "ik_failed" (no joint solution) or "planner_failed"
    (no collision-free path); both are episode failure reasons."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@functools.lru_cache(maxsize=1)
def panda_paths() -> tuple[str, str]:
    from mani_skill.agents.robots.panda.panda import Panda

    urdf = Panda.urdf_path
    return urdf, urdf.replace(".urdf", ".srdf")


def panda_planner(joint_vel_scale: float = 0.9, joint_acc_scale: float = 0.9):
    """An mplib Planner for ManiSkill's Panda (7 arm joints + 2 fingers)."""
    import mplib
    import numpy as np

    urdf, srdf = panda_paths()
    planner = mplib.Planner(urdf=urdf, srdf=srdf, move_group=PLANNER_MOVE_GROUP)
    planner.joint_vel_limits = np.asarray(planner.joint_vel_limits) * joint_vel_scale
    planner.joint_acc_limits = np.asarray(planner.joint_acc_limits) * joint_acc_scale
    return planner


@contextlib.contextmanager
def stdout_to_stderr():
    """mplib's C++ core prints to the process's stdout; send it to stderr so that `--json`
    output stays one JSON object."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def scene_obstacles(task, ignore=()):
    """(name, fcl geometry, world pose) for every collision shape in the scene except the
    robot's and those of entities (or articulations) whose name is in `ignore`."""
    import sapien.physx as physx
    from mplib.pymp.collision_detection import fcl

    import sapien

    robot_art = task.agent.robot._objs[0]
    objects = []
    for entity in task.scene.sub_scenes[0].entities:
        name = entity.name.split("_", 1)[1] if entity.name.startswith("scene-") else entity.name
        if name in ignore:
            continue
        for comp in entity.components:
            if not isinstance(comp, physx.PhysxRigidBaseComponent):
                continue
            if isinstance(comp, physx.PhysxArticulationLinkComponent) and comp.articulation == robot_art:
                continue
            if isinstance(comp, physx.PhysxArticulationLinkComponent) and comp.articulation.name.split("_", 1)[-1] in ignore:
                continue
            for i, shape in enumerate(comp.get_collision_shapes()):
                world = entity.pose * shape.local_pose
                if isinstance(shape, physx.PhysxCollisionShapeBox):
                    geom = fcl.Box(*(2 * shape.half_size))
                elif isinstance(shape, physx.PhysxCollisionShapeSphere):
                    geom = fcl.Sphere(shape.radius)
                elif isinstance(shape, physx.PhysxCollisionShapeCylinder):
                    # SAPIEN cylinders run along local x, fcl's along z
                    from scipy.spatial.transform import Rotation

                    geom = fcl.Cylinder(shape.radius, 2 * shape.half_length)
                    world = world * sapien.Pose(q=Rotation.from_euler("y", 90, degrees=True).as_quat()[[3, 0, 1, 2]])
                elif isinstance(shape, physx.PhysxCollisionShapeCapsule):
                    geom = fcl.Capsule(shape.radius, 2 * shape.half_length)
                else:
                    continue  # planes (the floor) and meshes are not obstacles here
                if name == "table":
                    # the Panda's base stands on the table: lower the planning copy of the
                    # table by 5 mm so the start state is not a collision
                    world = sapien.Pose(p=world.p - [0.0, 0.0, 0.005], q=world.q)
                objects.append((f"{name}/{i}", geom, world))
    return objects


def _prepare(planner, task, ignore=()):
    """Load the scene's obstacles into the planner (whose world is the robot base frame);
    returns the base pose in the world."""
    import sapien
    from mplib.pymp.collision_detection import fcl

    root = task.agent.robot.pose
    root = sapien.Pose(p=root.p[0].cpu().numpy(), q=root.q[0].cpu().numpy())
    for name in list(planner.planning_world.get_normal_object_names()):
        planner.remove_normal_object(name)
    for name, geom, world in scene_obstacles(task, ignore=tuple(ignore) + tuple(getattr(task, "PLANNER_IGNORE", ()))):
        p = root.inv() * world
        planner.set_normal_object(name, fcl.CollisionObject(geom, p.p, p.q))
    return root


def _in_base(root, pose_world):
    """A world TCP pose as the planner's base-frame vector (xyz + wxyz)."""
    import numpy as np
    import sapien

    p = root.inv() * sapien.Pose(p=pose_world[:3], q=pose_world[3:])
    return np.concatenate([p.p, p.q])


def _collides(planner, joint_path) -> bool:
    """Whether any arm configuration of the path is in collision."""
    import numpy as np

    for q in joint_path:
        planner.planning_world.set_qpos_all(np.asarray(q, dtype=np.float64))
        if planner.planning_world.collide_full():
            return True
    return False


def _ranked_solutions(planner, root, pose_world, qpos):
    """IK solutions for a TCP pose in the world (many restarts, 2 mm tolerance: the
    controller closes the rest; the first restart from `qpos`), best first: the nearest to
    `qpos` among those with room to move (a far one swings the wrist through turns that
    fling a held object); with no such solution, the most room. Raises
    PlanningFailure('ik_failed')."""
    import numpy as np


    status, solutions = solve_ik(planner, _in_base(root, pose_world), qpos, n_starts=40, threshold=2e-3)
    if not solutions:
        raise PlanningFailure("ik_failed", f"no joint solution for {np.round(pose_world, 3).tolist()}: {status}")
    arm = len(planner.move_group_joint_indices)

    def score(s):
        roomy = joint_margin(planner, s) >= ROOMY_JOINT_MARGIN
        return (roomy, -np.linalg.norm(np.asarray(s)[:arm] - qpos[:arm]) if roomy else joint_margin(planner, s))

    return sorted(solutions, key=score, reverse=True)


def ik_near(planner, task, pose_world, posture, allow_touching=None):
    """A joint configuration of the arm (and fingers, as `posture`) reaching the TCP pose
    `pose_world`, found by CLIK from `posture` (so the one nearest that posture, roughly),
    collision-free against the scene; None when that search finds none within 2 mm.
    `allow_touching` (a joint configuration): the scene's shapes the robot collides with in
    that configuration are no obstacles (e.g. the handle a closed gripper holds)."""
    root = _prepare(planner, task)
    if allow_touching is not None:
        for name in touched_obstacles(planner, allow_touching):
            planner.remove_normal_object(name)
    _, solutions = solve_ik(planner, _in_base(root, pose_world), posture, n_starts=1, threshold=2e-3)
    return solutions[0] if solutions else None


def touched_obstacles(planner, qpos) -> set[str]:
    """The names of the planning world's scene obstacles the robot collides with at `qpos`
    (arm and fingers)."""
    import numpy as np

    planner.robot.set_qpos(np.asarray(qpos, dtype=np.float64), True)
    planner.planning_world.set_qpos_all(np.asarray(qpos, dtype=np.float64)[planner.move_group_joint_indices])
    names = set(planner.planning_world.get_normal_object_names())
    return {n for c in planner.planning_world.collide_full() for n in (c.object_name1, c.object_name2) if n in names}


def _tcp_poses(planner, root, qpos, positions, goal_world):
    """World TCP poses (xyz + wxyz, w >= 0) of a joint path by forward kinematics, the last
    replaced by the requested goal (FK of the last joint state is within IK tolerance)."""
    import numpy as np
    import sapien

    model = planner.robot.get_pinocchio_model()
    full = np.array(qpos, dtype=np.float64)
    poses = []
    for q in positions:
        full[: len(q)] = q
        model.compute_forward_kinematics(full)
        p = model.get_link_pose(planner.move_group_link_id)  # base frame, xyz + wxyz
        w = root * sapien.Pose(p=p[:3], q=p[3:])
        poses.append(np.concatenate([w.p, w.q if w.q[0] >= 0 else -w.q]))
    if poses:
        poses[-1] = np.asarray(goal_world, dtype=np.float64)
    return poses


def plan_to_pose(planner, task, qpos, goal_world, dt: float, ignore=(), posture=None, kinds=None):
    """A collision-aware joint path from `qpos` to the TCP pose `goal_world`, returned as
    TCP poses in the world (one per control step). The goal configuration is the IK
    solution nearest to `posture` (default `qpos`; a perturbed posture gives the same hand
    pose in another arm configuration). A pure function of its inputs (see rrt_plan).
    `kinds` (a collections.Counter, optional) counts the kind of plan made: "straight",
    "rrt" or "screw". Raises PlanningFailure('planner_failed')."""
    import numpy as np


    root = _prepare(planner, task, ignore)
    solutions = _ranked_solutions(planner, root, goal_world, qpos if posture is None else posture)
    # the straight joint-space line to the best solution when that is collision-free, else
    # RRTConnect in joint space (seeded: reproducible), else a screw motion
    with stdout_to_stderr():
        result, kind = straight_joint_plan(planner, qpos, solutions[0], dt), "straight"
        # RRTConnect to the best solution first: given several goals it reaches whichever its
        # random trees meet first, and every later Cartesian move inherits that arm posture
        if result["status"] != "Success":
            result, kind = rrt_plan(planner, solutions[:1], qpos, dt), "rrt"
        if result["status"] != "Success" and len(solutions) > 1:
            result, kind = rrt_plan(planner, solutions[1:5], qpos, dt), "rrt"
        if result["status"] != "Success":
            result, kind = planner.plan_screw(_in_base(root, goal_world), qpos, time_step=dt), "screw"
        if result["status"] != "Success":
            raise PlanningFailure("planner_failed", f"no plan to {np.round(goal_world, 3).tolist()}: {result['status']}")
    if kinds is not None:
        kinds[kind] += 1
    return _tcp_poses(planner, root, qpos, result["position"], goal_world)


def plan_via_pose(planner, task, qpos, via_world, goal_world, dt: float, ignore=()):
    """A free move to `goal_world` that passes through the TCP pose `via_world` without
    stopping there: one time-parametrised joint spline through the start, an IK solution of
    the via pose and one of the goal (each the best by the ranking above, the goal's taken
    relative to the via's). Used for demonstrations with two path modes (a detour to either
    side, `harness demos record --detour`). Raises PlanningFailure('planner_failed') when a
    leg is blocked: the caller decides whether to fall back to `plan_to_pose`."""
    import numpy as np


    root = _prepare(planner, task, ignore)
    arm = planner.move_group_joint_indices
    q_via = _ranked_solutions(planner, root, via_world, qpos)[0]
    q_goal = _ranked_solutions(planner, root, goal_world, q_via)[0]
    q0 = np.asarray(qpos, dtype=np.float64)[arm]
    knots = np.stack([q0, np.asarray(q_via)[arm], np.asarray(q_goal)[arm]])
    with stdout_to_stderr():
        _, position, _, _, _ = planner.TOPP(knots, dt)
    # the spline bends away from the two joint-space lines: check what will be executed
    if _collides(planner, position):
        raise PlanningFailure("planner_failed", f"the detour through {np.round(via_world[:3], 3).tolist()} is blocked")
    return _tcp_poses(planner, root, qpos, position, goal_world)


RRT_PLANNING_TIME = 2.0  # s, the wall-clock budget of one RRTConnect query (mplib has no iteration limit)


@functools.lru_cache(maxsize=1)
def _ompl_set_seed():
    """OMPL's `ompl::RNG::setSeed`, from the libompl that mplib's extension links (mplib
    0.1.1 does not expose it). It reseeds the generator from which every new OMPL random
    number generator takes its seed; mplib builds a new RRTConnect (and so a new state
    sampler) for each query, so seeding right before a query fixes every sample it draws."""
    import ctypes
    import glob

    import mplib.pymp  # noqa: F401  (loads libompl: the library opened below is that one)

    folder = os.path.join(os.path.dirname(os.path.dirname(mplib.__file__)), "mplib.libs")
    libs = sorted(glob.glob(os.path.join(folder, "libompl*.so*")))
    symbol = "_ZN4ompl3RNG7setSeedEm"  # ompl::RNG::setSeed(std::uint_fast32_t)
    try:
        set_seed = getattr(ctypes.CDLL(libs[0]), symbol)
    except (IndexError, OSError, AttributeError) as e:
        raise RuntimeError(f"reproducible planning needs OMPL's RNG::setSeed from the libompl bundled with mplib "
                           f"(looked in {folder}: {e or 'no libompl'}); install mplib as requirements.lock pins it") from None
    set_seed.argtypes, set_seed.restype = [ctypes.c_ulong], None
    return set_seed


def plan_seed(qpos, goals) -> int:
    """The OMPL seed of an RRTConnect query: a checksum of its start and goal configurations,
    so that the same query always draws the same samples (and an episode, whose queries are
    a pure function of its key, plans the same motions in every process)."""
    import zlib

    import numpy as np

    data = b"".join(np.ascontiguousarray(q, dtype=np.float64).tobytes() for q in [qpos, *goals])
    return zlib.crc32(data) or 1  # OMPL refuses the seed 0


def rrt_plan(planner, goals, qpos, dt: float) -> dict:
    """mplib's RRTConnect query (joint space, to whichever of `goals` its trees meet first),
    seeded by plan_seed. Reproducible whenever the query ends before RRT_PLANNING_TIME (the
    experts' queries took 0.2-0.6 s each on a 2-core machine, results/planning); a query that
    needs the whole budget could still end differently on a slower or busier machine."""
    _ompl_set_seed()(plan_seed(qpos, goals))
    return planner.plan_qpos_to_qpos(goals, qpos, time_step=dt, planning_time=RRT_PLANNING_TIME)


ROOMY_JOINT_MARGIN = 0.3  # rad to the nearest joint limit: a goal configuration with room to move
IK_RESTART_SEED = 0  # the restarts are the same every call: planning is reproducible
STRAIGHT_PATH_CHECK_RAD = 0.01  # largest joint change between collision checks on a line


def solve_ik(planner, goal_base, qpos, n_starts: int, threshold: float):
    """Inverse kinematics for the planner's TCP at `goal_base` (base frame, xyz + wxyz):
    CLIK from `qpos`, then from `n_starts - 1` joint configurations drawn uniformly within
    the joint limits by a fixed-seed generator. Returns (status, solutions): the distinct
    (> 0.1 rad apart) collision-free solutions within `threshold` of the goal. mplib's own
    `Planner.IK` does the same with restarts from an unseeded generator, which made the
    scripted experts (and so the demos and expert checks) differ from run to run."""
    import numpy as np

    rng = np.random.default_rng(IK_RESTART_SEED)
    link = planner.link_name_2_idx[planner.move_group]
    arm = planner.move_group_joint_indices
    limits = np.asarray(planner.joint_limits, dtype=np.float64)
    model = planner.pinocchio_model
    goal_base = np.asarray(goal_base, dtype=np.float64)
    start = np.array(qpos, dtype=np.float64)
    planner.robot.set_qpos(start, True)
    solutions, nearest = [], np.inf
    for _ in range(n_starts):
        q = np.array(model.compute_IK_CLIK(link, goal_base, start, [])[0], dtype=np.float64)
        if planner.wrap_joint_limit(q):
            planner.planning_world.set_qpos_all(q[arm])
            if not planner.planning_world.collide_full():
                model.compute_forward_kinematics(q)
                pose = model.get_link_pose(link)
                distance = planner.distance_6D(goal_base[:3], goal_base[3:], pose[:3], pose[3:])
                nearest = min(nearest, distance)
                if distance < threshold and all(np.linalg.norm(s[arm] - q[arm]) >= 0.1 for s in solutions):
                    solutions.append(q)
        start = rng.uniform(limits[: len(start), 0], limits[: len(start), 1])
    if solutions:
        return "Success", solutions
    if np.isfinite(nearest):
        return f"IK failed: the nearest collision-free solution is {nearest:.4f} from the goal (threshold {threshold})", []
    return "IK failed: no collision-free solution", []


def straight_joint_plan(planner, qpos, goal_qpos, dt: float) -> dict:
    """The straight line in joint space from `qpos` to `goal_qpos`, time-parametrised like
    mplib's plans, when every configuration on it (checked every 0.01 rad) is collision-free;
    else {"status": "blocked"}. Deterministic, unlike RRTConnect, and what RRTConnect plus
    path simplification returns anyway when nothing is in the way."""
    import numpy as np

    arm = planner.move_group_joint_indices
    q0 = np.asarray(qpos, dtype=np.float64)[arm]
    q1 = np.asarray(goal_qpos, dtype=np.float64)[arm]
    checks = max(2, int(np.ceil(np.max(np.abs(q1 - q0)) / STRAIGHT_PATH_CHECK_RAD)) + 1)
    if _collides(planner, q0 + np.linspace(0.0, 1.0, checks)[1:, None] * (q1 - q0)):
        return {"status": "blocked"}
    path = q0 + np.linspace(0.0, 1.0, 8)[:, None] * (q1 - q0)
    _, position, _, _, duration = planner.TOPP(path, dt)
    return {"status": "Success", "position": position, "duration": duration}


def joint_margin(planner, qpos) -> float:
    """Distance (radians) from a joint configuration to the nearest joint limit of the arm."""
    import numpy as np

    arm = len(planner.move_group_joint_indices)
    q = np.asarray(qpos)[:arm]
    lim = np.asarray(planner.joint_limits)[:arm]
    return float(np.min(np.minimum(q - lim[:, 0], lim[:, 1] - q)))


@functools.lru_cache(maxsize=1)
def _shared_planner():
    return panda_planner()


def reach_margin(task, pose_world) -> float:
    """How comfortably the Panda reaches a TCP pose: the largest distance to the nearest
    joint limit (radians) over the IK solutions found, or -inf when none is found. Experts
    use it to pick between equivalent grasps (e.g. a hand rolled by 180 degrees)."""
    import numpy as np

    planner = _shared_planner()
    root = task.agent.robot.pose
    goal = np.asarray(pose_world, dtype=np.float64).copy()
    goal[:3] -= root.p[0].cpu().numpy()  # the robot base is not rotated in any task
    qpos = task.agent.robot.get_qpos()[0].cpu().numpy()
    _, solutions = solve_ik(planner, goal, qpos, n_starts=30, threshold=2e-3)
    if not solutions:
        return -np.inf
    return max(joint_margin(planner, s) for s in solutions)
