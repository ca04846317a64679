"""Closed-loop evaluation: the expert through the executor, failures recorded with their
reason, the results store (atomic rows, no duplicates), and sweeps that survive kill -9."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from harness import results as store

ROOT = Path(__file__).resolve().parents[1]
from harness.evaluate import EpisodeKey, Executor, ExpertPolicy, MacroAction

HARNESS = [sys.executable, "-m", "harness.cli"]
TASK = "close_door"


def run(*args, timeout=900):
    return subprocess.run(HARNESS + list(args), capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def env():
    from tasks import registry

    e, _ = registry.make_env(TASK, obs_mode="rgb+depth+segmentation")
    yield e
    e.close()


def key(i=0):
    from tasks import registry

    return EpisodeKey(TASK, 0, i, registry.TEST_SEED_START + i)


def test_expert_policy_solves_through_the_executor_and_reruns_count_nothing_twice(tmp_path):
    db = tmp_path / "r.sqlite"
    r = run("eval", "--task", TASK, "--method", "expert", "--episodes", "2", "--results", str(db),
            "--record", str(tmp_path / "rec"), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["episodes"] == 2 and s["successes"] == 2 and s["failures"] == {}
    rows = store.rows(db)
    assert len(rows) == 2 and all(row["macro_steps"] >= 2 and row["control_steps"] > 50 for row in rows)
    assert all(row["render_s"] > 0 and row["physics_s"] > 0 for row in rows)
    assert all(row["peak_arm_speed"] > 0 for row in rows)  # measured and stored (a fraction of the joints' limits)
    recorded = sorted(p.name for p in (tmp_path / "rec").iterdir())
    assert any(n.endswith(".mcap") for n in recorded) and any(n.endswith(".gif") for n in recorded)
    r = run("eval", "--task", TASK, "--method", "expert", "--episodes", "2", "--results", str(db), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["episodes"] == 2
    assert len(store.rows(db)) == 2
    r = run("eval", "--task", TASK, "--method", "chained_diffuser", "--episodes", "1", "--results", str(db))
    assert r.returncode == 2 and "needs --checkpoint" in r.stderr


def test_only_seeds_reruns_a_ranges_episode_with_the_variation_the_range_gave_it(tmp_path):
    """put_cup_in_cabinet has two variations, alternating along a range: seed 1 of the range
    from 0 is variation 1, as in the sweep that ran it; alone (--seed-start 1) it would be 0."""
    db = tmp_path / "r.sqlite"
    r = run("eval", "--task", "put_cup_in_cabinet", "--method", "expert", "--episodes", "2", "--seed-start", "0",
            "--only-seeds", "1", "--macro-budget", "1", "--results", str(db), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["episodes"] == 1
    (row,) = store.rows(db)
    assert (row["seed"], row["variation"], row["episode_index"]) == (1, 1, 1)
    r = run("eval", "--task", "put_cup_in_cabinet", "--method", "expert", "--episodes", "2", "--seed-start", "0",
            "--only-seeds", "1", "5", "--results", str(db))
    assert r.returncode == 2 and "--only-seeds 5: not in the range's seeds 0-1" in r.stderr
    assert len(store.rows(db)) == 1  # nothing ran


def test_expert_keyposes_reach_the_task_through_the_planner_path(env):
    """The ceiling of act3d_planner's execution: the expert's keyposes alone (no segments),
    reached by the planner and straight lines while holding, still solve the task, under
    their own method label."""
    pol = ExpertPolicy(keyposes_only=True)
    assert pol.method == pol.checkpoint_hash == "expert_keyposes"
    res = Executor(env, pol).run(key(0))
    assert all(a.segment is None for a in pol.macro) and len(pol.macro) >= 3
    assert res.success_once, (res.failure_reason, res.failure_detail)
    assert res.planner_s > 0  # the free moves went through the planner


class Raising:
    method, checkpoint_hash = "test", "x"

    def reset(self, env, key):
        pass

    def act(self, observation):
        raise RuntimeError("the network fell over")


class NotAPose(Raising):
    def act(self, observation):
        return MacroAction(keypose=np.full(8, np.nan), segment=None)


class Still(Raising):
    def act(self, observation):
        p = observation["proprio"]
        return MacroAction(keypose=p, segment=np.repeat(p[None], 50, axis=0))


def test_the_pose_follower_counts_steps_against_its_budget_and_arrives_within_tolerance(env):
    from harness import control
    from harness.follower import MAX_CATCH_UP, REACH_TOLERANCE, FollowFailure, PoseFollower

    env.reset(seed=key().seed, options={"variation": 0})
    seen = []
    f = PoseFollower(env, control_budget=60, after_step=seen.append)
    start = control.tcp_pose(env)
    goal = start.copy()
    goal[2] += 0.05
    poses = [np.concatenate([start[:3] + (goal[:3] - start[:3]) * (i + 1) / 10, start[3:]]) for i in range(10)]
    f.follow(poses, gripper=1.0)
    assert f.steps == 10 and len(seen) == 10 and all(t[7] == 1.0 for t in seen)
    assert np.allclose(seen[-1][:7], goal)
    f.arrive(goal)
    assert f.steps <= 10 + MAX_CATCH_UP
    assert f.distance(goal) <= REACH_TOLERANCE or f.steps == 10 + MAX_CATCH_UP
    f.hold(3, goal)  # the gripper keeps its commanded openness
    assert f.gripper == 1.0 and seen[-1][7] == 1.0
    with pytest.raises(FollowFailure) as e:
        f.hold(100, goal)
    assert e.value.reason == "timeout" and f.steps == 60 and "budget 60" in e.value.detail


def test_failures_are_recorded_with_their_reason(env, monkeypatch):
    r = Executor(env, Raising()).run(key())
    assert r.failure_reason == "policy_error" and "fell over" in r.failure_detail and not r.success_once
    r = Executor(env, NotAPose()).run(key())
    assert r.failure_reason == "policy_error" and "keypose" in r.failure_detail
    r = Executor(env, Still(), macro_budget=2).run(key())
    assert r.failure_reason == "timeout" and r.macro_steps == 2
    # a simulator blow-up and a harness bug are told apart
    import harness.control as control

    class Fixed(Raising):
        """A segment from the TCP straight to a fixed pose."""

        def act(self, observation):
            p = np.array([0.0, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 1.0])
            seg = np.repeat(p[None], 50, axis=0)
            seg[:, :3] = np.linspace(observation["proprio"][:3], p[:3], 50)
            seg[:, 3:7] = observation["proprio"][3:7]
            return MacroAction(keypose=seg[-1], segment=seg)

    # the physics blows up in a control step: from then on the robot state (as harness.control
    # reads it, from PhysX) is NaN
    blown, step, qpos = [], env.step, control.qpos
    monkeypatch.setattr(env, "step", lambda action: (blown.append(True), step(action))[1])
    monkeypatch.setattr(control, "qpos", lambda e: np.full(9, np.nan) if blown else qpos(e))
    r = Executor(env, Fixed(), macro_budget=2).run(key())
    assert r.failure_reason == "sim_unstable", r.failure_detail
    monkeypatch.undo()
    monkeypatch.setattr(control, "ee_action", lambda *a: (_ for _ in ()).throw(ZeroDivisionError("bug")))
    r = Executor(env, Still(), macro_budget=2).run(key())
    assert r.failure_reason == "harness_error" and "ZeroDivisionError" in r.failure_detail


class Thrashing(Raising):
    """A segment whose waypoints jump 30 cm back and forth: what an untrained denoiser
    returns. The door may well swing open; a real arm would fault first."""

    def act(self, observation):
        p = np.asarray(observation["proprio"], float)
        seg = np.repeat(p[None], 50, axis=0)
        seg[1::2, 1] += 0.3
        return MacroAction(keypose=seg[-1], segment=seg)


def test_a_segment_commanding_the_tcp_past_the_pandas_speed_limits_ends_the_episode_as_a_safety_fault(env):
    r = Executor(env, Thrashing(), macro_budget=2).run(key())
    assert r.failure_reason == "safety_limit", (r.failure_reason, r.failure_detail)
    assert "waypoint 0 to 1 commands 3.00 m/s" in r.failure_detail and r.macro_steps == 1
    assert not r.success_once and not r.success_at_end
    # the same scene, the arm held still: no fault, the measured joint speeds far under the limits
    r = Executor(env, Still(), macro_budget=1).run(key())
    assert r.failure_reason == "timeout" and 0 <= r.peak_arm_speed < 0.5


def test_segment_speed_limits_cover_translation_and_rotation():
    from harness.evaluate import EpisodeFailure, check_segment_speed

    a = np.array([0.3, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0, 1.0])
    line = lambda step: np.stack([a + [step * i, 0, 0, 0, 0, 0, 0, 0] for i in range(5)])  # noqa: E731
    check_segment_speed(line(0.16), 0)  # 1.6 m/s at 10 Hz: within 1.7
    with pytest.raises(EpisodeFailure, match="1.80 m/s"):
        check_segment_speed(line(0.18), 0)
    turn = lambda rad: np.stack([np.concatenate([a[:3], [np.cos(i * rad / 2), 0.0, 0.0, np.sin(i * rad / 2)], [1.0]]) for i in range(5)])  # noqa: E731
    check_segment_speed(turn(0.24), 0)  # 2.4 rad/s: within 2.5
    with pytest.raises(EpisodeFailure, match="2.60 rad/s"):
        check_segment_speed(turn(0.26), 0)


def test_a_store_written_before_a_column_existed_gains_it(tmp_path):
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    old = {k: v for k, v in store.COLUMNS.items() if k != "peak_arm_speed"}
    con.execute(f"CREATE TABLE episodes ({', '.join(f'{k} {v}' for k, v in old.items())}, PRIMARY KEY ({', '.join(store.KEY)}))")
    row = {"task": TASK, "method": "expert", "checkpoint_hash": "expert", "camera": "default", "variation": 0,
           "episode_index": 0, "seed": 1, "success_once": True, "success_at_end": True, "macro_steps": 3, "control_steps": 100}
    con.execute(f"INSERT INTO episodes ({', '.join(row)}) VALUES ({', '.join('?' for _ in row)})", list(row.values()))
    con.commit()
    con.close()
    store.append(db, dict(row, episode_index=1, seed=2, peak_arm_speed=0.4))
    assert sorted((r["episode_index"], r["peak_arm_speed"]) for r in store.rows(db)) == [(0, None), (1, 0.4)]


def test_store_rows_are_unique_and_merge_refuses_duplicates(tmp_path):
    row = {"task": TASK, "method": "expert", "checkpoint_hash": "expert", "camera": "default", "variation": 0,
           "episode_index": 0, "seed": 1, "success_once": True, "success_at_end": True, "macro_steps": 3, "control_steps": 100}
    store.append(tmp_path / "a.sqlite", row)
    with pytest.raises(store.DuplicateEpisode):
        store.append(tmp_path / "a.sqlite", row)
    store.append(tmp_path / "b.sqlite", dict(row, episode_index=1, seed=2))
    assert store.merge(tmp_path / "m.sqlite", [tmp_path / "a.sqlite", tmp_path / "b.sqlite"]) == 2
    with pytest.raises(store.DuplicateEpisode):
        store.merge(tmp_path / "m.sqlite", [tmp_path / "b.sqlite"])
    df = store.read(tmp_path / "m.sqlite")
    assert df.height == 2 and df["success_once"].sum() == 2
    with pytest.raises(ValueError, match="unknown fields"):
        store.append(tmp_path / "a.sqlite", dict(row, episode_index=5, colour="red"))


SPEC = """
name = "kill"
preset = "smoke"
tasks = ["close_door"]
methods = ["expert"]
train_seeds = [0]
episodes = 3
cameras = ["default", "perturbed"]
demos = 0
out = "{out}"
workers = 1
"""


def outcome(db):
    con = sqlite3.connect(db)
    try:
        return sorted(con.execute("SELECT task, method, camera, variation, episode_index, seed, success_once FROM episodes").fetchall())
    finally:
        con.close()


def test_sweep_killed_with_kill_9_and_resumed_ends_with_the_rows_of_an_uninterrupted_run(tmp_path):
    spec = tmp_path / "a.toml"
    spec.write_text(SPEC.format(out=tmp_path / "a"))
    db = tmp_path / "a" / "results.sqlite"
    p = subprocess.Popen(HARNESS + ["sweep", str(spec), "--json"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline:
        if db.exists() and 1 <= len(outcome(db)) < 6:
            break
        time.sleep(0.5)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    before = outcome(db)
    assert 1 <= len(before) < 6, "the kill came too late to test anything"
    r = run("sweep", str(spec), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    resumed = outcome(db)
    assert set(before) <= set(resumed)  # every episode finished before the kill kept as it was
    spec_b = tmp_path / "b.toml"
    spec_b.write_text(SPEC.format(out=tmp_path / "b"))
    r = run("sweep", str(spec_b), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    # the same episodes with the same outcomes: planning is reproducible (harness.planner.rrt_plan), so a resumed
    # sweep and an uninterrupted one agree episode for episode
    assert resumed == outcome(tmp_path / "b" / "results.sqlite")
    assert len(resumed) == 6


def test_ray_backend_runs_the_same_jobs_and_merges_shards(tmp_path):
    """--backend ray: the expert's evaluation as a Ray task on a local Ray instance writes
    its shard, the driver merges it into the sweep's store, and a rerun runs nothing."""
    spec = tmp_path / "ray.toml"
    out = tmp_path / "out"
    spec.write_text(f'name = "ray"\npreset = "smoke"\ntasks = ["close_door"]\nmethods = ["expert"]\ntrain_seeds = [0]\n'
                    f'episodes = 2\ncameras = ["default"]\ndemos = 0\nout = "{out}"\nworkers = 2\n')
    for run in range(2):
        r = subprocess.run([sys.executable, "-m", "harness.cli", "sweep", str(spec), "--backend", "ray", "--json"],
                           cwd=ROOT, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
        summary = json.loads(r.stdout.strip().splitlines()[-1])
        assert summary["ok"] == summary["jobs"] == 1
        rows = store.rows(out / "results.sqlite")
        assert len(rows) == 2 and all(row["method"] == "expert" for row in rows)
        log = [json.loads(line) for line in (out / "sweep.log").read_text().splitlines()]
        assert log[-1]["episodes_run"] == (2 if run == 0 else 0), log[-1]
    assert list((out / "shards").glob("*.sqlite"))


def test_time_left_after_a_restart_counts_finished_jobs_as_reruns_and_the_rest_at_measured_times(tmp_path):
    """The progress display's estimate: a sweep restarted after kill -9 must not read the
    quick reruns of finished jobs as the pace of the whole sweep."""
    from harness import sweep_log, sweep_plan

    spec = tmp_path / "s.toml"
    spec.write_text(f'name = "eta"\npreset = "smoke"\ntasks = ["close_door", "open_box"]\n'
                    f'methods = ["openloop_diffusion", "expert"]\ntrain_seeds = [0]\nepisodes = 4\n'
                    f'cameras = ["default"]\ndemos = 2\nout = "{tmp_path / "out"}"\nworkers = 2\n')
    jobs = sweep_plan.plan(sweep_plan.Spec.load(spec))
    names = [j.name for j in jobs]
    assert names == ["demos close_door", "train close_door openloop_diffusion seed0", "eval close_door openloop_diffusion seed0 default",
                     "eval close_door expert default", "demos open_box", "train open_box openloop_diffusion seed0",
                     "eval open_box openloop_diffusion seed0 default", "eval open_box expert default"]
    log = tmp_path / "out" / "sweep.log"
    log.parent.mkdir()
    lines = [  # the first run: close_door done, a paused stretch inflated one eval, then killed
        {"job": names[0], "ok": True, "recorded": 2, "newly_recorded": 2, "expert_failures": 0, "seconds": 40.0},
        {"job": names[1], "ok": True, "steps_done": 10, "resumed_from": 0, "seconds": 100.0},
        {"job": names[2], "ok": True, "episodes_run": 4, "already_stored": 0, "seconds": 80.0},
        {"job": names[3], "ok": True, "episodes_run": 2, "already_stored": 2, "seconds": 10.0},  # resumed: 20 s from scratch
        {"job": names[4], "ok": False, "error": "RuntimeError: boom"},
    ]
    log.write_text("\n".join(json.dumps(x) for x in lines) + '\n{"job": "eval open_b')  # a line cut by the kill
    clock = sweep_log.TimeLeft(log, jobs)
    # four finished jobs rerun at the default no-op time; open_box's four at close_door's times
    assert clock.seconds_left(jobs, {}, slots=1) == pytest.approx(4 * sweep_log.TimeLeft.NOOP_SECONDS + 40 + 100 + 80 + 20)
    assert clock.seconds_left(jobs, {}, slots=2) == pytest.approx((4 * 5.0 + 240) / 2)
    clock.finished(names[0], {"recorded": 2, "newly_recorded": 0, "expert_failures": 0, "seconds": 1.0})  # a no-op rerun
    clock.finished(names[2], {"episodes_run": 0, "already_stored": 4, "seconds": 3.0})
    # measured no-ops replace the default; a slower from-scratch time moves the median
    clock.finished(names[6], {"episodes_run": 4, "already_stored": 0, "seconds": 120.0})
    assert clock.seconds_left(jobs[5:], {}, slots=1) == pytest.approx(100 + (80 + 120) / 2 + 20)
    assert clock.seconds_left(jobs[1:2], {}, slots=1) == pytest.approx(2.0)  # median of the no-ops 1 and 3
    assert sweep_log.TimeLeft(tmp_path / "missing.log", jobs).seconds_left(jobs, {}, 2) is None  # nothing measured yet


def test_wall_time_of_a_resumed_sweep_sums_its_runs_to_their_last_finished_jobs(tmp_path):
    from harness import sweep_log

    (tmp_path / sweep_log.RUNS_LOG).write_text("\n".join(json.dumps(x) for x in [
        {"started": 1000.0, "commit": "aaa", "jobs": 3},
        {"started": 5000.0, "commit": "bbb", "jobs": 3},  # the first run was killed at some point after 1900
        {"started": 9000.0, "commit": "bbb", "jobs": 3},  # a rerun that finds everything done
    ]) + "\n")
    (tmp_path / "sweep.log").write_text("\n".join(json.dumps(x) for x in [
        {"job": "demos a", "ok": True, "seconds": 500.0, "at": 1500.0},
        {"job": "train a x seed0", "ok": True, "seconds": 400.0, "at": 1900.0},
        {"job": "eval a x seed0 default", "ok": True, "seconds": 3600.0, "at": 8600.0},
        {"job": "eval a x seed0 default", "ok": True, "seconds": 2.0, "at": 9002.0},
    ]) + "\n" + '{"job": "ev')
    w = sweep_log.wall_time(tmp_path)
    assert w == {"seconds": 900.0 + 3600.0 + 2.0, "runs": 3, "commits": ["aaa", "bbb"]}
    assert sweep_log.format_wall(w) == "1 h 15 min over 3 runs of the resumed sweep, each to its last finished job; runs at commits aaa, bbb"
    assert sweep_log.format_wall({"seconds": 75.0, "runs": 1, "commits": ["aaa"]}) == "1 min 15 s"
    assert sweep_log.wall_time(tmp_path / "nothing") is None


def two_task_plan(tmp_path, methods):
    """The plan of SPEC on close_door and push_button with these methods and 2 demos."""
    from harness import sweep_plan

    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.replace('methods = ["expert"]', f"methods = {json.dumps(methods)}")
                    .replace('tasks = ["close_door"]', 'tasks = ["close_door", "push_button"]')
                    .replace("demos = 0", "demos = 2").format(out=tmp_path / "out"))
    return sweep_plan.plan(sweep_plan.Spec.load(spec))


def test_the_command_line_narrows_a_spec_to_some_tasks_methods_and_fewer_demos_in_another_folder(tmp_path):
    # a demo-count curve (scripts/demo_curve.py) is one spec swept at several --demos, one --out each
    from harness import sweep, sweep_plan

    path = tmp_path / "s.toml"
    path.write_text(SPEC.replace('methods = ["expert"]', 'methods = ["chained_diffuser", "act3d_planner", "expert"]')
                    .replace('tasks = ["close_door"]', 'tasks = ["close_door", "push_button"]')
                    .replace("demos = 0", "demos = 4").format(out=tmp_path / "out"))
    spec = sweep_plan.Spec.load(path)
    sweep.restrict(spec, tasks=["push_button"], methods=["act3d_planner", "chained_diffuser"], demos=2,
                   out=str(tmp_path / "d2"))
    assert spec.tasks == ["push_button"] and spec.methods == ["chained_diffuser", "act3d_planner"]  # the spec's order
    jobs = {j.name: j for j in sweep_plan.plan(spec)}
    assert jobs["demos push_button"].args["episodes"] == 2
    assert jobs["demos push_button"].args["out"] == str(tmp_path / "d2" / "demos" / "push_button")
    assert jobs["train push_button chained_diffuser seed0"].args["init_from"] == str(
        tmp_path / "d2" / "checkpoints" / "push_button" / "act3d_planner" / "seed0")
    assert not any("close_door" in name or "expert" in name for name in jobs)
    for narrowing, message in [({"tasks": ["open_fridge"]}, "--tasks open_fridge: not among the spec's tasks"),
                               ({"methods": ["openloop_diffusion"]}, "--methods openloop_diffusion: not among"),
                               ({"demos": 0, "out": "x"}, "positive number of demos"),
                               ({"demos": 3}, "give --out too")]:
        with pytest.raises(ValueError, match=message):
            sweep.restrict(sweep_plan.Spec.load(path), **narrowing)
    # through the command line: a clear error, nothing run
    r = subprocess.run(HARNESS + ["sweep", str(path), "--demos", "3", "--json"], capture_output=True, text=True)
    assert r.returncode == 2 and "give --out too" in r.stderr and not (tmp_path / "out").exists()


def test_jobs_others_wait_for_start_before_a_leaf_training(tmp_path):
    # the lead sweep, two tasks: with the first task's demos done, its head and openloop_diffusion (a leaf:
    # only its evaluation waits for it) are ready beside the second task's demos; the head and the demos,
    # which many jobs wait for, start before the leaf
    from harness import sweep

    jobs = two_task_plan(tmp_path, ["chained_diffuser", "act3d_planner", "openloop_diffusion"])
    needed = sweep.dependents(jobs)
    # the demos: 3 trainings and 6 evaluations (2 cameras); the head: the denoiser and 4 evaluations
    assert needed["demos close_door"] == 9 and needed["train close_door act3d_planner seed0"] == 5
    assert needed["train close_door openloop_diffusion seed0"] == 2
    done = {"demos close_door"}
    ready = [j for j in jobs if j.name not in done and all(d in done for d in j.after)]
    assert [j.name for j in sweep.start_order(ready, needed)] == [
        "demos push_button", "train close_door act3d_planner seed0", "train close_door openloop_diffusion seed0"]
    # of jobs alike (leaves), the shorter first: with the head done, chained_diffuser's denoiser (measured
    # shorter) before openloop_diffusion, which comes first in plan order
    done |= {"demos push_button", "train close_door act3d_planner seed0"}
    ready = [j for j in jobs if j.name not in done and j.kind == "train" and all(d in done for d in j.after)]
    assert [j.name for j in ready][:2] == ["train close_door chained_diffuser seed0", "train close_door openloop_diffusion seed0"]
    minutes = {"chained_diffuser": 10, "act3d_planner": 60, "openloop_diffusion": 100}
    order = [j.name for j in sweep.start_order(ready, needed, lambda j: minutes[j.args["method"]] * 60.0)]
    assert order == ["train push_button act3d_planner seed0", "train close_door chained_diffuser seed0",
                     "train close_door openloop_diffusion seed0", "train push_button openloop_diffusion seed0"]


def test_a_job_starts_only_where_free_memory_holds_its_expected_peak(tmp_path):
    # the lead sweep on two cores and 23 GB: put_cup_in_cabinet's head peaked at 14 GB, so its denoiser waits
    # while another task's head runs, and a smaller task's denoiser (measured 5 GB) starts instead
    from harness import sweep, sweep_log

    jobs = two_task_plan(tmp_path, ["chained_diffuser", "act3d_planner"])
    log = tmp_path / "sweep.log"
    log.write_text("\n".join(json.dumps(e) for e in [
        {"job": "train close_door act3d_planner seed0", "ok": True, "peak_rss_mb": 14000},
        {"job": "train push_button act3d_planner seed0", "ok": True, "peak_rss_mb": 5000},
        {"job": "eval close_door expert default", "ok": True},  # no figure: an older log line
    ]) + "\n" + '{"job": "tr')
    memory = sweep_log.MemoryUse(log, jobs)
    by_name = {j.name: j for j in jobs}
    assert memory.estimate(by_name["train close_door chained_diffuser seed0"]) == 14000  # its task's training
    assert memory.estimate(by_name["train push_button chained_diffuser seed0"]) == 5000
    assert memory.estimate(by_name["eval close_door act3d_planner seed0 default"]) is None  # nothing alike measured
    assert not sweep.fits(14000, available=13500, ramping_mb=0)
    assert not sweep.fits(14000, available=15000, ramping_mb=0)  # with the margin: 14000 x 1.1 + 1024
    assert sweep.fits(5000, available=13500, ramping_mb=0)
    assert not sweep.fits(5000, available=13500, ramping_mb=9000)  # a job still loading will take its share
    assert sweep.fits(None, available=100, ramping_mb=0) and sweep.fits(14000, available=None, ramping_mb=0)
    # behind a job held back for memory, only a job of known size that fits may go first
    assert sweep.may_start(5000, available=13500, ramping_mb=0, held_back=True)
    assert not sweep.may_start(None, available=13500, ramping_mb=0, held_back=True)
    assert sweep.may_start(None, available=13500, ramping_mb=0, held_back=False)
    # beside a job of unknown size that has only just started, nothing starts: free memory does not show its share yet
    assert not sweep.may_start(1000, available=13500, ramping_mb=None, held_back=False)
    assert sweep.may_start(None, available=None, ramping_mb=None, held_back=True)  # no memory figure (Ray): no check
    assert sweep.peak_rss_mb() > 10  # this process's own, in MB


def test_ready_evaluations_start_before_further_training(tmp_path):
    from harness import sweep, sweep_plan

    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.replace('methods = ["expert"]', 'methods = ["act3d_planner", "chained_diffuser", "expert"]')
                    .replace("demos = 0", "demos = 2").format(out=tmp_path / "out"))
    jobs = sweep_plan.plan(sweep_plan.Spec.load(spec))
    done = {"demos close_door", "train close_door act3d_planner seed0"}
    ready = [j for j in jobs if j.name not in done and all(d in done for d in j.after)]
    assert [j.name for j in ready][0] == "train close_door chained_diffuser seed0"  # plan order
    order = [j.name for j in sweep.start_order(ready)]
    assert order == ["eval close_door act3d_planner seed0 default", "eval close_door act3d_planner seed0 perturbed",
                     "eval close_door expert default", "eval close_door expert perturbed", "train close_door chained_diffuser seed0"]


def test_a_job_that_starts_alone_gets_every_core_and_parallel_jobs_one_share_each():
    from harness.sweep import threads_for

    assert threads_for(ready=1, running=0, threads_alone=2) == 2
    assert threads_for(ready=2, running=0, threads_alone=2) is None  # its neighbour starts beside it
    assert threads_for(ready=1, running=1, threads_alone=2) is None  # another job is running
    assert threads_for(ready=1, running=0, threads_alone=None) is None  # Ray: one CPU per task


def test_episodes_run_the_policy_on_one_thread_whatever_the_process_was_given(tmp_path):
    """A rollout's floats depend on libtorch's thread count, so evaluation fixes it (one): a
    sweep gives a job that starts alone every core, `harness eval` libtorch's default."""
    import torch

    from harness import episodes

    policy = episodes.make_policy("expert", None)
    seen, act = [], policy.act
    policy.act = lambda obs: (seen.append(torch.get_num_threads()), act(obs))[1]
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        episodes.run_keys("close_door", policy, None, episodes.episode_keys("close_door", 1, 0), False,
                          str(tmp_path / "r.sqlite"), None, macro_budget=1)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2  # the process's own count, back after the episodes
    finally:
        torch.set_num_threads(before)


def _omp_threads(_):
    import os

    return os.environ.get("OMP_NUM_THREADS")


def test_workers_spawned_by_eval_and_record_get_one_share_of_the_cores_each(monkeypatch):
    # `harness eval --workers 2` once gave each worker a pool of every core (4 threads on 2 cores)
    import multiprocessing as mp
    import os

    from harness.workers import one_pool_per_worker

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr("os.cpu_count", lambda: 4)
    with one_pool_per_worker(2), mp.get_context("spawn").Pool(2) as pool:
        assert pool.map(_omp_threads, [0, 1]) == ["2", "2"]
    assert "OMP_NUM_THREADS" not in os.environ  # the caller's environment is left as it was
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    with one_pool_per_worker(3), mp.get_context("spawn").Pool(1) as pool:
        assert pool.map(_omp_threads, [0]) == ["1"]  # at least one thread
    monkeypatch.setenv("OMP_NUM_THREADS", "7")  # the user's setting wins
    with one_pool_per_worker(2), mp.get_context("spawn").Pool(1) as pool:
        assert pool.map(_omp_threads, [0]) == ["7"]


def test_killing_a_sweep_ends_the_jobs_it_is_running(tmp_path):
    # a sweep killed with SIGTERM once left its training worker running for half an hour
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    pid_file = tmp_path / "job.pid"
    script = tmp_path / "sweep_like.py"
    script.write_text(
        "import os, sys, time\n"
        "from harness.sweep import PoolJobs\n"
        "from harness.workers import end_with_this_process\n"
        "def job(path):  # a long job that tells which process runs it\n"
        "    open(path + '.tmp', 'w').write(str(os.getpid()))\n"
        "    os.rename(path + '.tmp', path)\n"
        "    time.sleep(120)\n"
        "if __name__ == '__main__':\n"
        "    with end_with_this_process(), PoolJobs(1) as jobs:\n"
        "        jobs.pool.apply_async(job, (sys.argv[1],))\n"
        "        time.sleep(120)\n")
    p = subprocess.Popen([sys.executable, str(script), str(pid_file)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=root, env=dict(os.environ, PYTHONPATH=str(root)))
    for _ in range(600):
        if pid_file.exists():
            break
        time.sleep(0.1)
    else:
        p.kill()
        raise AssertionError(f"the job never started: {p.communicate()[1][-2000:]}")
    worker = int(pid_file.read_text())
    os.kill(worker, 0)  # the job's process runs
    p.send_signal(signal.SIGTERM)
    try:
        err = p.communicate(timeout=60)[1]
    except subprocess.TimeoutExpired:  # an orphaned job process still holds the sweep's output pipes
        os.kill(worker, signal.SIGKILL)
        p.kill()
        raise AssertionError(f"job process {worker} ran on after its sweep was killed") from None
    assert p.returncode != 0 and "the same command resumes" in err
    for _ in range(50):  # the job's process is gone (not orphaned)
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(worker, signal.SIGKILL)
        raise AssertionError(f"job process {worker} still ran after its sweep was killed")


def test_eval_with_two_workers_stores_every_episode_once(tmp_path):
    # the shards run in harness.workers.worker_pool (one share of the cores each)
    import json
    import subprocess
    import sys
    from pathlib import Path

    store = tmp_path / "r.sqlite"
    cmd = [sys.executable, "-m", "harness.cli", "eval", "--task", "reach_target", "--method", "expert", "--episodes", "2",
           "--workers", "2", "--results", str(store), "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert (s["episodes"], s["planned"], s["successes"]) == (2, 2, 2)


def test_demos_record_with_two_workers_lets_them_exit(tmp_path):
    # the pool once terminated its finished workers: "There appear to be 2 leaked semaphore objects" at every exit
    import subprocess
    import sys
    from pathlib import Path

    cmd = [sys.executable, "-m", "harness.cli", "demos", "record", "--task", "reach_target", "--episodes", "2",
           "--workers", "2", "--out", str(tmp_path / "demos")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(list((tmp_path / "demos").glob("*.mcap"))) == 2
    assert "leaked semaphore" not in r.stderr, r.stderr[-2000:]
