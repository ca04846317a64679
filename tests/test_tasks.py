"""The success tests are not loose: for every task the initial state fails, a scripted
near miss fails, and the state just past the threshold passes (so the test can pass).
States are set directly and judged with the task's own `evaluate()`."""

import numpy as np
import pytest
import sapien
from task_states import SEED, place, reset, set_joint

from tasks import registry

ALL_TASKS = list(registry.TASKS)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_initial_state_fails(envs, task):
    for variation in range(len(registry.task_class(task).VARIATIONS)):
        t = reset(envs, task, variation)
        assert not t.is_success(), f"{task} variation {variation} succeeds in its initial state"
        assert isinstance(t.instruction, str) and t.instruction


@pytest.mark.parametrize("task", ALL_TASKS)
def test_initial_state_is_a_function_of_variation_and_seed(envs, task):
    def snapshot():
        t = envs(task).unwrapped
        parts = [a.pose.raw_pose[0].cpu().numpy() for a in t.scene.actors.values()]
        for art in t.scene.articulations.values():
            parts += [art.pose.raw_pose[0].cpu().numpy(), art.get_qpos()[0].cpu().numpy()]
        return np.concatenate(parts)

    reset(envs, task)
    a = snapshot()
    reset(envs, task)
    b = snapshot()
    np.testing.assert_allclose(a, b, atol=1e-6)
    envs(task).reset(seed=SEED + 1, options={"variation": 0})
    assert not np.allclose(a, snapshot(), atol=1e-4), f"{task}: a different seed gave the same scene"


def test_wipe_desk(envs):
    t = reset(envs, "wipe_desk")
    # spots are wiped after a control step (ManiSkill's hook), never by evaluate(), which only reads
    t.sponge.set_pose(sapien.Pose(p=[*t.spot_xy[0], t.SPONGE_HALF[2]]))
    t.evaluate()
    assert t.wiped.sum() == 0
    # near miss: the sponge swept over every spot, but lifted 1 cm off the desk
    for xy in t.spot_xy:
        t.sponge.set_pose(sapien.Pose(p=[xy[0], xy[1], t.SPONGE_HALF[2] + 0.010]))
        t._after_control_step()
    assert t.wiped.sum() == 0 and not t.is_success()
    # near miss: on the desk over all spots but one
    for xy in t.spot_xy[1:]:
        t.sponge.set_pose(sapien.Pose(p=[xy[0], xy[1], t.SPONGE_HALF[2]]))
        t._after_control_step()
    assert t.wiped.sum() == t.N_SPOTS - 1 and not t.is_success()
    x, y = (t.spot_xy[0] - t.area_center[:2]) * 100.0
    assert t.failure_detail() == f"49/50 spots wiped; left at (cm from the area's centre) ({x:+.1f}, {y:+.1f})"
    t.sponge.set_pose(sapien.Pose(p=[*t.spot_xy[0], t.SPONGE_HALF[2]]))
    t._after_control_step()
    assert t.is_success()


@pytest.mark.parametrize(
    "task, articulation, short, enough",
    [
        ("open_fridge", "fridge", 60.0, 72.0),  # 10 degrees short of the 70 degree threshold
        ("open_box", "box", 80.0, 95.0),  # 10 short of 90
    ],
)
def test_hinged_parts(envs, task, articulation, short, enough):
    t = reset(envs, task)
    art = getattr(t, articulation)
    n = art.get_qpos().shape[1]
    set_joint(art, [np.deg2rad(short)] + [0.0] * (n - 1))
    assert not t.is_success()
    set_joint(art, [np.deg2rad(enough)] + [0.0] * (n - 1))
    assert t.is_success()


def test_close_door(envs):
    t = reset(envs, "close_door")
    set_joint(t.door, [t.start_angle - np.deg2rad(20.0)])  # moved 20 of the 25 degrees needed
    assert not t.is_success()
    set_joint(t.door, [max(t.start_angle - np.deg2rad(26.0), 0.0)])
    assert t.is_success()


def test_open_oven(envs):
    t = reset(envs, "open_oven")
    set_joint(t.oven, [np.deg2rad(70.0)])  # 10 degrees short
    assert not t.is_success()
    set_joint(t.oven, [np.deg2rad(85.0)])
    assert t.is_success()


def test_unplug_charger(envs):
    t = reset(envs, "unplug_charger")
    body = t.BODY_HALF[0]
    place(t, t.charger, [-body - 0.05, 0.0, 0.0])  # pulled only 5 cm
    assert not t.is_success()
    place(t, t.charger, [-body - 0.11, 0.04, 0.0])  # far enough, but 4 cm to the side
    assert not t.is_success()
    place(t, t.charger, [-body - 0.11, 0.0, 0.0])
    assert t.is_success()


def test_put_cup_in_cabinet(envs):
    for variation, sign in ((0, 1.0), (1, -1.0)):
        t = reset(envs, "put_cup_in_cabinet", variation)
        joints = {"left": 0, "right": 1}
        opened = [0.0, 0.0]
        opened[joints[t.side]] = 0.12
        inside = [0.12, sign * 0.15, t.BOARD + t.CUP_HALF_HEIGHT]
        place(t, t.cup, inside)
        set_joint(t.cabinet, [0.04 if i == joints[t.side] else 0.0 for i in range(2)])  # door slid 4 of 6 cm
        assert not t.is_success()
        set_joint(t.cabinet, opened)
        place(t, t.cup, [0.12, -sign * 0.15, t.BOARD + t.CUP_HALF_HEIGHT])  # the other compartment
        assert not t.is_success()
        place(t, t.cup, [-0.05, sign * 0.15, t.CUP_HALF_HEIGHT])  # just in front of the opening
        assert not t.is_success()
        place(t, t.cup, inside)
        assert t.is_success()


def test_take_frame_off_hanger(envs):
    t = reset(envs, "take_frame_off_hanger")
    flat = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]
    target = t.target_local + [0.0, 0.0, t.FRAME_T / 2]
    place(t, t.frame_actor, target + [0.07, 0.0, 0.0], flat)  # 7 cm off the 10 cm square's centre
    assert not t.is_success()
    place(t, t.frame_actor, target + [0.0, 0.0, 0.10], flat)  # over the target, held up
    assert not t.is_success()
    place(t, t.frame_actor, target, flat)
    assert t.is_success()


def test_put_books_on_bookshelf(envs):
    t = reset(envs, "put_books_on_bookshelf", variation=1)  # two books
    on_top = lambda y: [0.055, y, t.TOP_FLOOR + t.BOOK_HALF[2]]  # noqa: E731
    place(t, t.books[0], on_top(0.09))
    assert not t.is_success()  # only the first of two
    place(t, t.books[1], [0.055, -0.09, t.BOARD + t.BOOK_HALF[2]])  # the bottom shelf
    assert not t.is_success()
    place(t, t.books[1], on_top(0.0))
    assert t.is_success()


def test_take_shoes_out_of_box(envs):
    t = reset(envs, "take_shoes_out_of_box")
    out = [[-0.12, 0.0, t.SHOE_HALF[2]], [-0.12, 0.15, t.SHOE_HALF[2]]]
    place(t, t.shoes[0], out[0])
    assert not t.is_success()  # one shoe still inside
    place(t, t.shoes[1], [out[1][0], out[1][1], 0.2])  # out of the box but in the air
    assert not t.is_success()
    place(t, t.shoes[1], out[1])
    assert t.is_success()


def test_unknown_task_and_variation_say_what_exists():
    with pytest.raises(KeyError, match="open_fridge"):
        registry.task_class("open_the_fridge")
    with pytest.raises(ValueError, match="0..1"):
        registry.check_variation("put_cup_in_cabinet", 5)


def test_reset_rejects_unknown_variation(envs):
    env = envs("put_cup_in_cabinet")
    with pytest.raises(ValueError, match="variations 0..1"):
        env.reset(seed=SEED, options={"variation": 2})
