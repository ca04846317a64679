"""`harness tasks ...` end to end, as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tasks import registry

HARNESS = [sys.executable, "-m", "harness.cli"]


def run(*args, timeout=600):
    return subprocess.run(HARNESS + list(args), capture_output=True, text=True, timeout=timeout)


def test_tasks_list_json():
    out = run("tasks", "list", "--json")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    assert [r["name"] for r in rows] == list(registry.TASKS)
    by_name = {r["name"]: r for r in rows}
    assert by_name["put_cup_in_cabinet"]["group"] == "B"
    assert len(by_name["put_cup_in_cabinet"]["variations"]) == 2


@pytest.mark.render
def test_tasks_check_runs_the_expert_and_writes_frames(tmp_path: Path):
    out = run("tasks", "check", "--task", "close_door", "--episodes", "2", "--json", "--render-out", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout)  # stdout is exactly one JSON object
    assert summary["task"] == "close_door" and summary["episodes"] == 2
    # the counts are coherent; the expert's success rate itself is measured over 50 seeds
    # per task in results/expert_check.md (a 2-episode test cannot pin a 95-100% rate)
    episodes = summary["per_episode"]
    assert summary["successes"] == sum(e["success"] for e in episodes) >= 1, episodes
    assert summary["success_rate"] == summary["successes"] / 2
    assert sum(summary["failures"].values()) == 2 - summary["successes"], episodes
    assert all(e["failure_reason"] in (None, "not_solved", "planner_failed", "ik_failed", "timeout") for e in episodes), episodes
    assert summary["seconds_per_episode"] > 0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pngs) == 8 and "close_door_first_front.png" in pngs and "close_door_last_wrist.png" in pngs


def test_tasks_check_unknown_task_lists_the_suite():
    out = run("tasks", "check", "--task", "open_fridges", "--episodes", "1")
    assert out.returncode == 2
    assert "unknown task 'open_fridges'" in out.stderr and "open_fridge" in out.stderr


def test_tasks_check_unknown_variation():
    out = run("tasks", "check", "--task", "open_fridge", "--episodes", "1", "--variation", "3")
    assert out.returncode == 2 and "variations 0..0" in out.stderr


def test_bench_control_splits_a_control_step_into_its_parts():
    out = run("bench", "control", "--tasks", "reach_target", "put_cup_in_cabinet", "--steps", "5", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert "cores" in result["machine"]
    # both controllers, side by side, task by task
    assert [(r["task"], r["controller"]) for r in result["rows"]] == [
        ("reach_target", "pd_ee_pose"), ("reach_target", "pd_joint_pos"),
        ("put_cup_in_cabinet", "pd_ee_pose"), ("put_cup_in_cabinet", "pd_joint_pos")]
    for r in result["rows"]:
        assert r["steps"] == 5 and r["substeps"] == 5
        assert 0 < r["physics_ms"] and 0 < r["success_test_ms"] and 0 < r["action_ms"]
        assert r["env_step_ms"] >= r["controller_and_rest_ms"] > 0
        assert r["control_step_ms"] >= r["env_step_ms"]
    bad = run("bench", "control", "--tasks", "nope")
    assert bad.returncode == 2 and "unknown task 'nope'" in bad.stderr
    bad = run("bench", "control", "--tasks", "reach_target", "--controllers", "pd_magic")
    assert bad.returncode == 2 and "unknown controller 'pd_magic'" in bad.stderr


def test_bench_tracking_replays_the_experts_commands_under_the_joint_controller():
    out = run("bench", "tracking", "--tasks", "reach_target", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    (r,) = json.loads(out.stdout)["rows"]
    assert r["task"] == "reach_target" and r["controller"] == "pd_joint_pos" and r["steps"] > 10
    assert r["reference_solved"] and r["replay_solved"]
    assert r["position_mm_median"] < 3.0 and r["rotation_deg_median"] < 1.0
    bad = run("bench", "tracking", "--tasks", "reach_target", "--controller", "pd_magic")
    assert bad.returncode == 2 and "unknown controller" in bad.stderr
