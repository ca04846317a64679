"""The task suite's one source of truth: which tasks exist, their groups, variations and
env ids, and the disjoint seed ranges of training demos and test episodes."""

from __future__ import annotations

import importlib

# Seed ranges (EVALUATION.md: demos and test episodes never share a seed).
TRAIN_SEED_START = 0  # demos
VALID_SEED_START = 500_000  # validation split, drawn from the demo side
TEST_SEED_START = 1_000_000  # evaluation episodes

# every task, by name; the module tasks/<name>.py defines it and registers it (register_task); group B first
TASKS = (
    "wipe_desk",
    "open_fridge",
    "put_cup_in_cabinet",
    "open_oven",
    "close_door",
    "open_box",
    "unplug_charger",
    "take_frame_off_hanger",
    "put_books_on_bookshelf",
    "take_shoes_out_of_box",
    # group A (paper Table 1)
    "pick_and_lift",
    "pick_up_cup",
    "push_button",
    "put_knife_on_chopping_board",
    "put_money_in_safe",
    "reach_target",
    "slide_block_to_target",
    "stack_wine",
    "take_money_out_safe",
    "take_umbrella_out_of_umbrella_stand",
)


def env_id(task: str) -> str:
    return f"rlb_{task}-v0"


_CLASSES: dict = {}  # name -> task class, filled by register_task as the modules are imported


def register_task(cls):
    """Class decorator of a task: registers it with ManiSkill under env_id(cls.NAME), its
    episode limit its CONTROL_STEP_BUDGET (each fact stated once, in the class)."""
    from mani_skill.utils.registration import register_env

    _CLASSES[cls.NAME] = cls
    return register_env(env_id(cls.NAME), max_episode_steps=cls.CONTROL_STEP_BUDGET)(cls)


def task_class(task: str):
    """The task's env class (importing its module registers the env id)."""
    if task not in TASKS:
        raise KeyError(f"unknown task {task!r}; the suite has {sorted(TASKS)}")
    importlib.import_module(f"tasks.{task}")
    if task not in _CLASSES:
        raise KeyError(f"tasks/{task}.py registers no task named {task!r} (its class needs NAME = {task!r} and @register_task)")
    return _CLASSES[task]


def make_env(task: str, obs_mode: str = "none", resolution: int | None = None, camera_perturb_seed=None, **kwargs):
    import gymnasium as gym

    from tasks import rig

    cls = task_class(task)
    return gym.make(
        env_id(task),
        obs_mode=obs_mode,
        resolution=resolution or rig.DEFAULT_RESOLUTION,
        camera_perturb_seed=camera_perturb_seed,
        **kwargs,
    ), cls


def task_source(task: str) -> str:
    """A short hash of tasks/<task>.py, the file that holds the task's scene and expert:
    demo files record it, so demos of another version of the task are not mixed with
    today's (harness.demos.record refuses them). Edits elsewhere (tasks/base.py, the
    planner) are not covered: they change every task at once."""
    import hashlib
    from pathlib import Path

    task_class(task)  # an unknown task: the registry's own message
    source = Path(__file__).with_name(f"{task}.py")
    return hashlib.sha256(source.read_bytes()).hexdigest()[:12]


def demo_sources(task: str) -> tuple[str, ...]:
    """The task_source hashes whose demos are today's: this version's, then the earlier
    versions its class declares equal (RigTask.DEMOS_SAME_AS)."""
    return (task_source(task), *task_class(task).DEMOS_SAME_AS)


def check_variation(task: str, variation: int) -> None:
    cls = task_class(task)
    if not 0 <= variation < len(cls.VARIATIONS):
        raise ValueError(f"{task}: unknown variation {variation}; it has variations 0..{len(cls.VARIATIONS) - 1}")
