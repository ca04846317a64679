"""Multi-task sweeps (`multi_task = true`): one model per method for all the spec's tasks,
trained on their demos together and evaluated on each task."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from harness import results as store

HARNESS = [sys.executable, "-m", "harness.cli"]
TASKS = ["close_door", "push_button"]  # two quick experts

SPEC = """name = "multi"
preset = "smoke"
tasks = {tasks}
methods = {methods}
train_seeds = [0]
episodes = {episodes}
cameras = ["default"]
demos = 1
macro_budget = 2
out = "{out}"
workers = 2
multi_task = true
steps = {{ act3d_planner = 4, chained_diffuser = 2 }}
"""


def write_spec(path: Path, out: Path, methods=("chained_diffuser", "act3d_planner", "expert"), episodes=1, extra="") -> Path:
    path.write_text(SPEC.format(tasks=json.dumps(TASKS), methods=json.dumps(list(methods)), episodes=episodes,
                                out=out) + extra)
    return path


def test_a_multi_task_plan_trains_one_model_per_method_on_every_tasks_demos_and_evaluates_it_on_each(tmp_path):
    from harness import sweep_plan

    out = tmp_path / "out"
    jobs = {j.name: j for j in sweep_plan.plan(sweep_plan.Spec.load(write_spec(tmp_path / "s.toml", out)))}
    trains = [j for j in jobs.values() if j.kind == "train"]
    assert sorted(j.name for j in trains) == ["train multi_task act3d_planner seed0", "train multi_task chained_diffuser seed0"]
    head, cd = jobs["train multi_task act3d_planner seed0"], jobs["train multi_task chained_diffuser seed0"]
    assert head.args["demos"] == [str(out / "demos" / t) for t in TASKS]
    assert head.after == [f"demos {t}" for t in TASKS]
    assert cd.args["init_from"] == head.args["out"] == str(out / "checkpoints" / "multi_task" / "act3d_planner" / "seed0")
    assert cd.after == [f"demos {t}" for t in TASKS] + [head.name]
    for task in TASKS:
        ev = jobs[f"eval {task} chained_diffuser seed0 default"]
        assert ev.args["task"] == task and ev.args["checkpoint"] == cd.args["out"] and ev.after == [cd.name]
        assert jobs[f"eval {task} expert default"].after == []


def test_a_multi_task_spec_refuses_what_would_make_it_several_models(tmp_path):
    from harness import sweep, sweep_plan

    out = tmp_path / "out"
    for extra, message in [('task_steps = { close_door = { act3d_planner = 8 } }\n', "no task_steps or task_overrides"),
                           ('[task_overrides.close_door.act3d_planner]\n"ghost.language_layers" = 2\n', "no task_steps"),
                           ]:
        with pytest.raises(ValueError, match=message):
            sweep_plan.Spec.load(write_spec(tmp_path / "bad.toml", out, extra=extra))
    bad = write_spec(tmp_path / "bad.toml", out).read_text().replace("multi_task = true", "multi_task = 1")
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(ValueError, match="multi_task: expected true or false"):
        sweep_plan.Spec.load(tmp_path / "bad.toml")
    spec_path = write_spec(tmp_path / "s.toml", out)
    with pytest.raises(ValueError, match="fewer tasks make another model: give --out too"):
        sweep.restrict(sweep_plan.Spec.load(spec_path), tasks=["push_button"])
    narrowed = sweep_plan.Spec.load(spec_path)
    sweep.restrict(narrowed, tasks=["push_button"], out=str(tmp_path / "one"))
    assert narrowed.tasks == ["push_button"]
    sweep.restrict(sweep_plan.Spec.load(spec_path), tasks=list(reversed(TASKS)))  # all of them: the same model
    ablation = tmp_path / "ab.toml"
    ablation.write_text(f'name = "ab"\nbase = "{spec_path}"\ntasks = ["close_door"]\nmethod = "chained_diffuser"\n'
                        f'factor = "diffuser.blend_ends"\nvalues = [false, true]\ndefault = false\nepisodes = 1\n'
                        f'out = "{tmp_path / "ab"}"\n')
    with pytest.raises(ValueError, match="trains one multi-task model; an ablation varies per-task models"):
        sweep_plan.load(ablation)


def test_a_multi_task_sweep_trains_on_both_tasks_demos_and_evaluates_the_one_checkpoint_on_each(tmp_path):
    out = tmp_path / "out"
    spec = write_spec(tmp_path / "s.toml", out, methods=["act3d_planner"])
    r = subprocess.run(HARNESS + ["sweep", str(spec), "--json"], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["ok"] == summary["jobs"] == 5 and not summary["failed"]  # 2 demos, 1 training, 2 evaluations
    meta = json.loads((out / "checkpoints" / "multi_task" / "act3d_planner" / "seed0" / "config.json").read_text())
    assert meta["data"]["folders"] == [str(out / "demos" / t) for t in TASKS] and meta["data"]["episodes"] == 2
    assert meta["steps_done"] == 4
    rows = store.rows(out / "results.sqlite")
    assert sorted(row["task"] for row in rows) == TASKS
    assert len({row["checkpoint_hash"] for row in rows}) == 1  # one model answered both tasks


def test_a_spec_extends_another_taking_its_recipe_for_its_own_tasks_and_methods(tmp_path):
    from harness import sweep_plan

    lead, multi = sweep_plan.Spec.load("benchmarks/lead.toml"), sweep_plan.Spec.load("benchmarks/multitask.toml")
    assert multi.multi_task and multi.tasks == ["open_fridge", "push_button"] and multi.demos == 20
    # the lead recipe, for the methods it keeps; pick_and_lift's own tables dropped with the task
    assert multi.method_overrides == {m: lead.method_overrides[m] for m in multi.methods}
    assert (multi.demo_perturbation, multi.demo_keyframe_views) == (lead.demo_perturbation, lead.demo_keyframe_views)
    assert multi.task_steps == multi.task_overrides == {} and lead.task_overrides
    assert multi.steps == {"act3d_planner": 2 * lead.steps["act3d_planner"], "chained_diffuser": 2 * lead.steps["chained_diffuser"]}
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(f'extends = "{b}"\nname = "a"\n')
    b.write_text(f'extends = "{a}"\nname = "b"\n')
    with pytest.raises(ValueError, match="not one that extends it back"):
        sweep_plan.Spec.load(a)
    b.write_text('name = "b"\nbase = "benchmarks/lead.toml"\nfactor = "diffuser.blend_ends"\n')
    with pytest.raises(ValueError, match="an ablation spec; a benchmark spec extends a benchmark spec"):
        sweep_plan.Spec.load(a)
