"""The task suite's one source of truth: which tasks exist, their groups, variations and
env ids, and the disjoint seed ranges of training demos and test episodes."""

from __future__ import annotations

import importlib

# Seed ranges (EVALUATION.md: demos and test episodes never share a seed).
TRAIN_SEED_START = 0  # demos
VALID_SEED_START = 500_000  # validation split, drawn from the demo side
TEST_SEED_START = 1_000_000  # evaluation episodes

# task name -> module under tasks/ that defines and registers it (group B first, as built)
TASK_MODULES = {
    "wipe_desk": "tasks.wipe_desk",
    "open_fridge": "tasks.open_fridge",
    "put_cup_in_cabinet": "tasks.put_cup_in_cabinet",
    "open_oven": "tasks.open_oven",
    "close_door": "tasks.close_door",
    "open_box": "tasks.open_box",
    "unplug_charger": "tasks.unplug_charger",
    "take_frame_off_hanger": "tasks.take_frame_off_hanger",
    "put_books_on_bookshelf": "tasks.put_books_on_bookshelf",
    "take_shoes_out_of_box": "tasks.take_shoes_out_of_box",
    # group A (paper Table 1)
    "pick_and_lift": "tasks.pick_and_lift",
    "pick_up_cup": "tasks.pick_up_cup",
    "push_button": "tasks.push_button",
    "put_knife_on_chopping_board": "tasks.put_knife_on_chopping_board",
    "put_money_in_safe": "tasks.put_money_in_safe",
    "reach_target": "tasks.reach_target",
    "slide_block_to_target": "tasks.slide_block_to_target",
    "stack_wine": "tasks.stack_wine",
    "take_money_out_safe": "tasks.take_money_out_safe",
    "take_umbrella_out_of_umbrella_stand": "tasks.take_umbrella_out_of_umbrella_stand",
}


def env_id(task: str) -> str:
    return f"rlb_{task}-v0"


def task_class(task: str):
    """The task's env class (importing its module registers the env id)."""
    if task not in TASK_MODULES:
        raise KeyError(f"unknown task {task!r}; the suite has {sorted(TASK_MODULES)}")
    module = importlib.import_module(TASK_MODULES[task])
    return module.TASK


def make_env(task: str, obs_mode: str = "none", resolution: int | None = None, camera_perturb_seed=None, **kwargs):
    import gymnasium as gym

    from tasks import rig

    cls = task_class(task)
    return gym.make(
        env_id(task),
        obs_mode=obs_mode,
        resolution=resolution or rig.RESOLUTIONS["cpu"],
        camera_perturb_seed=camera_perturb_seed,
        **kwargs,
    ), cls


def check_variation(task: str, variation: int) -> None:
    cls = task_class(task)
    if not 0 <= variation < len(cls.VARIATIONS):
        raise ValueError(f"{task}: unknown variation {variation}; it has variations 0..{len(cls.VARIATIONS) - 1}")
