"""Ablation sweeps end to end at the smoke preset: an inference factor (the same checkpoint
at two ghost-point counts) and a training factor (a second checkpoint trained with a shorter
segment), each reported as its own table with every arm paired with the default."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from harness import results as store
from harness import sweep_plan

ROOT = Path(__file__).resolve().parents[1]

BASE = """name = "base"
preset = "smoke"
tasks = ["close_door"]
methods = ["chained_diffuser", "act3d_planner"]
train_seeds = [0]
episodes = 1
cameras = ["default"]
demos = 2
macro_budget = 2
out = "{out}"
workers = 1
steps = {{ act3d_planner = 10, chained_diffuser = 5 }}
"""


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _harness(*args):
    return subprocess.run([sys.executable, "-m", "harness.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=1800)


@pytest.mark.render
def test_inference_and_training_ablations_run_and_report(tmp_path):
    base = _write(tmp_path, "base.toml", BASE.format(out=tmp_path / "base"))
    ghost = _write(tmp_path, "ghost.toml", f"""name = "ghost"
base = "{base}"
tasks = ["close_door"]
method = "chained_diffuser"
factor = "ghost.inference_points"
values = [[64, 32, 32], [256, 128, 128]]
default = [256, 128, 128]
episodes = 2
out = "{tmp_path / 'ghost'}"
""")
    out = _harness("sweep", str(ghost), "--json")
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    rows = store.rows(tmp_path / "ghost" / "results.sqlite")
    arms = {r["method"] for r in rows}
    assert arms == {"chained_diffuser ghost.inference_points=[64,32,32]", "chained_diffuser ghost.inference_points=[256,128,128]"}
    assert len({r["checkpoint_hash"] for r in rows}) == 1  # one checkpoint, two settings
    assert len(rows) == 4
    rep = _harness("report", str(tmp_path / "ghost" / "results.sqlite"), "--out", str(tmp_path / "ghost_report"), "--title", "ghost points")
    assert rep.returncode == 0, rep.stderr[-2000:]
    text = (tmp_path / "ghost_report" / "README.md").read_text()
    assert "`ghost.inference_points`" in text and "an inference setting" in text
    assert "| chained_diffuser ghost.inference_points=[64,32,32] (measured) |" in text
    assert "Each arm against the default" in text and "reported (RLBench)" not in text

    seglen = _write(tmp_path, "seglen.toml", f"""name = "seglen"
base = "{base}"
tasks = ["close_door"]
method = "chained_diffuser"
factor = "diffuser.segment_length"
values = [20, 50]
default = 50
episodes = 1
out = "{tmp_path / 'seglen'}"
""")
    out = _harness("sweep", str(seglen), "--json")
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    rows = store.rows(tmp_path / "seglen" / "results.sqlite")
    assert len({r["checkpoint_hash"] for r in rows}) == 2  # the default reuses the base's checkpoint
    trained = tmp_path / "seglen" / "checkpoints" / "close_door" / "chained_diffuser" / "diffuser.segment_length=20" / "seed0"
    assert json.loads((trained / "config.json").read_text())["config"]["diffuser"]["segment_length"] == 20
    log = {e["job"]: e for e in map(json.loads, (tmp_path / "seglen" / "sweep.log").read_text().splitlines())}
    # the base's checkpoints, trained for the first ablation, were found complete, not retrained
    for job in ("train close_door act3d_planner seed0", "train close_door chained_diffuser seed0"):
        assert log[job]["ok"] and log[job]["resumed_from"] == log[job]["steps_done"], log[job]
    assert log["train close_door chained_diffuser diffuser.segment_length=20"]["resumed_from"] == 0


def test_ablation_spec_errors_name_the_problem(tmp_path):
    base = _write(tmp_path, "base.toml", BASE.format(out=tmp_path / "base"))
    bad = {
        'factor = "diffuser.no_such_key"\nvalues = [1, 2]\ndefault = 1': "diffuser.no_such_key",
        'factor = "ghost.inference_points"\nvalues = [[1, 1, 1]]\ndefault = [2, 2, 2]': "not among the values",
        'factor = "diffuser.segment_length"\nvalues = [0, 50]\ndefault = 50': "segment_length",
        'factor = "diffuser.sampling_steps"\nvalues = ["ddpm", 1]\ndefault = "ddpm"': "DDIM steps >= 2",
        'factor = "diffuser.sampling_steps"\nvalues = ["ddim", 10]\ndefault = 10': "DDIM steps >= 2",
    }
    for body, message in bad.items():
        spec = _write(tmp_path, "a.toml", f'name = "a"\nbase = "{base}"\ntasks = ["close_door"]\nmethod = "chained_diffuser"\n'
                                          f'{body}\nepisodes = 1\nout = "{tmp_path / "a"}"\n')
        with pytest.raises(ValueError, match=message):
            sweep_plan.load(spec)
    spec = _write(tmp_path, "b.toml", f'name = "b"\nbase = "{base}"\ntasks = ["wipe_desk"]\nmethod = "chained_diffuser"\n'
                                      f'factor = "ghost.inference_points"\nvalues = [[1, 1, 1]]\ndefault = [1, 1, 1]\nepisodes = 1\nout = "x"\n')
    with pytest.raises(ValueError, match="not in the base spec"):
        sweep_plan.load(spec)


def _spec_key_is_checked_and_carried(tmp_path, key, good, kind, carried, bad):
    """A spec key: `good` (its TOML value) reaches every job of `kind` as `carried(job)`;
    each bad value is refused at load with an error matching its message."""
    spec = _write(tmp_path, f"{key}.toml", BASE.format(out=tmp_path / key) + f"{key} = {good}\n")
    jobs = [j for j in sweep_plan.plan(sweep_plan.load(spec)) if j.kind == kind]
    assert jobs and all(carried(j) for j in jobs)
    for body, message in bad.items():
        spec = _write(tmp_path, "bad.toml", BASE.format(out=tmp_path / "bad") + f"{key} = {body}\n")
        with pytest.raises(ValueError, match=message):
            sweep_plan.load(spec)


def test_spec_demo_settings_and_train_overrides_are_checked_and_reach_their_jobs(tmp_path):
    _spec_key_is_checked_and_carried(tmp_path, "demo_perturbation", "{ posture_std = 0.3, position_std = 0.02, rotation_std_deg = 5.0 }",
                                     "demos", lambda j: j.args["perturbation"]["posture_std"] == 0.3,
                                     {"{ posture_std = -1.0 }": "posture_std", "{ wobble = 1.0 }": "wobble"})
    _spec_key_is_checked_and_carried(tmp_path, "demo_keyframe_views", "{ count = 3 }",
                                     "demos", lambda j: j.args["keyframe_views"] == {"count": 3},
                                     {"{ count = 99 }": "keyframe views", "{ wobble = 1.0 }": "wobble"})
    # checked against each method's config, carried by every training job
    _spec_key_is_checked_and_carried(tmp_path, "train_overrides", '{ "training.rotation_weight" = 10.0 }',
                                     "train", lambda j: j.args["overrides"] == {"training.rotation_weight": 10.0},
                                     {'{ "training.no_such" = 1 }': "training.no_such",
                                      '{ "training.rotation_weight" = -1.0 }': "train_overrides"})
    # one method's overrides reach its own training jobs only, after train_overrides; checked against its config
    spec = _write(tmp_path, "mo.toml", BASE.format(out=tmp_path / "mo") + 'train_overrides = { "training.rotation_weight" = 10.0 }\n'
                  '[method_overrides.chained_diffuser]\n"training.rotation_weight" = 2.0\n"training.keypose_noise" = [0.02, 20]\n')
    overrides = {j.args["method"]: j.args["overrides"] for j in sweep_plan.plan(sweep_plan.load(spec)) if j.kind == "train"}
    assert overrides == {"act3d_planner": {"training.rotation_weight": 10.0},
                         "chained_diffuser": {"training.rotation_weight": 2.0, "training.keypose_noise": [0.02, 20]}}
    for body, message in {'[method_overrides.act3d_planner]\n"training.keypose_noise" = [0.02, 20]\n': "keypose_noise",
                          '[method_overrides.openloop_diffusion]\n"training.seed" = 1\n': "learned methods",
                          'method_overrides = { chained_diffuser = 1 }\n': "table of config overrides"}.items():
        spec = _write(tmp_path, "bad.toml", BASE.format(out=tmp_path / "bad") + body)
        with pytest.raises(ValueError, match=message):
            sweep_plan.load(spec)


def test_task_steps_override_a_methods_steps_on_their_task_only(tmp_path):
    spec = _write(tmp_path, "ts.toml", BASE.replace('tasks = ["close_door"]', 'tasks = ["close_door", "open_box"]')
                  .format(out=tmp_path / "ts") + "task_steps = { open_box = { act3d_planner = 30 } }\n")
    steps = {(j.args["task"], j.args["method"]): j.args["steps"] for j in sweep_plan.plan(sweep_plan.load(spec)) if j.kind == "train"}
    assert steps == {("close_door", "act3d_planner"): 10, ("close_door", "chained_diffuser"): 5,
                     ("open_box", "act3d_planner"): 30, ("open_box", "chained_diffuser"): 5}
    for body, message in {"task_steps = { wipe_desk = { act3d_planner = 30 } }": "task_steps.wipe_desk",
                          "task_steps = { close_door = { expert = 30 } }": "learned method",
                          "task_steps = { close_door = { act3d_planner = 0 } }": "positive"}.items():
        spec = _write(tmp_path, "bad.toml", BASE.format(out=tmp_path / "bad") + body + "\n")
        with pytest.raises(ValueError, match=message):
            sweep_plan.load(spec)


def test_task_overrides_reach_one_methods_jobs_on_their_task_only_and_last(tmp_path):
    spec = _write(tmp_path, "to.toml", BASE.replace('tasks = ["close_door"]', 'tasks = ["close_door", "open_box"]')
                  .format(out=tmp_path / "to") + '[method_overrides.act3d_planner]\n"training.rotation_weight" = 2.0\n'
                  '[task_overrides.open_box.act3d_planner]\n"training.rotation_weight" = 3.0\n"ghost.language_layers" = 2\n'
                  '[task_overrides.open_box.chained_diffuser]\n"ghost.language_layers" = 2\n')
    overrides = {(j.args["task"], j.args["method"]): j.args["overrides"] for j in sweep_plan.plan(sweep_plan.load(spec)) if j.kind == "train"}
    assert overrides == {("close_door", "act3d_planner"): {"training.rotation_weight": 2.0}, ("close_door", "chained_diffuser"): {},
                         ("open_box", "act3d_planner"): {"training.rotation_weight": 3.0, "ghost.language_layers": 2},
                         ("open_box", "chained_diffuser"): {"ghost.language_layers": 2}}
    for body, message in {'[task_overrides.wipe_desk.act3d_planner]\n"ghost.language_layers" = 2\n': "task_overrides.wipe_desk",
                          '[task_overrides.close_door.expert]\n"ghost.language_layers" = 2\n': "learned method",
                          'task_overrides = { close_door = { act3d_planner = 2 } }\n': "table of config overrides",
                          '[task_overrides.close_door.act3d_planner]\n"ghost.language_layers" = -1\n': "language_layers",
                          # the head and the denoiser trained from it must agree in architecture
                          '[task_overrides.close_door.act3d_planner]\n"ghost.language_layers" = 2\n':
                              "chained_diffuser is trained from act3d_planner's keypose head.*ghost.language_layers"}.items():
        spec = _write(tmp_path, "bad.toml", BASE.format(out=tmp_path / "bad") + body)
        with pytest.raises(ValueError, match=message):
            sweep_plan.load(spec)


def test_demos_recorded_with_other_perturbation_settings_are_refused(tmp_path):
    """A demo folder is one dataset: recording perturbed demos into a folder of plain ones
    (which a rerun would skip as complete) is refused, naming the file, before any work."""
    from harness import demos
    from tasks.expert import Perturbation

    r = _harness("demos", "record", "--task", "close_door", "--episodes", "1", "--out", str(tmp_path), "--resolution", "32", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert demos.recorded_settings(next(tmp_path.glob("*.mcap")))["perturbation"] is None
    with pytest.raises(ValueError, match="recorded with perturbation None"):
        demos.record("close_door", 1, tmp_path, perturbation=Perturbation(posture_std=0.2), progress=False)
    r = _harness("demos", "record", "--task", "close_door", "--episodes", "1", "--out", str(tmp_path), "--posture-noise", "0.2")
    assert r.returncode == 2 and "another folder" in r.stderr, r.stderr[-2000:]


@pytest.mark.parametrize("spec", sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "benchmarks").rglob("*.toml")))
def test_every_shipped_spec_loads_and_plans(spec, monkeypatch):
    """The specs `make benchmark` and `make ablation` run: each loads (its keys, tasks, methods and
    overrides checked against each method's config) and plans jobs."""
    monkeypatch.chdir(ROOT)  # ablations name their base relative to the repository
    loaded = sweep_plan.load(spec)
    jobs = sweep_plan.plan_ablation(loaded) if isinstance(loaded, sweep_plan.Ablation) else sweep_plan.plan(loaded)
    assert any(j.kind == "eval" for j in jobs)
