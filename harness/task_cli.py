"""`harness tasks list | check | table`: the suite, and the scripted experts' success per
task; `harness bench control`: where a control step's time goes."""

from __future__ import annotations

import collections
import json
import shlex
import statistics
import sys
from pathlib import Path

import numpy as np

from tasks import registry


def list_tasks() -> list[dict]:
    out = []
    for name in registry.TASKS:
        cls = registry.task_class(name)
        out.append({
            "name": name,
            "group": cls.GROUP,
            "env_id": registry.env_id(name),
            "variations": [list(v) for v in cls.VARIATIONS],
            "control_step_budget": cls.CONTROL_STEP_BUDGET,
        })
    return out


def save_frames(env, out_dir: Path, tag: str) -> list[str]:
    from PIL import Image

    from harness.observation import rig_observation

    task = env.unwrapped
    task.skip_observation = False
    obs = task.get_obs()
    task.skip_observation = True
    o = rig_observation(obs, task.camera_names)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, img in zip(o["cameras"], o["images"]):
        p = out_dir / f"{task.NAME}_{tag}_{name}.png"
        Image.fromarray(img).save(p)
        paths.append(str(p))
    return paths


def check(task: str, episodes: int, seed_start: int | None, variation: int | None, render_out: str | None) -> dict:
    from tasks.expert import ExpertRunner

    cls = registry.task_class(task)
    if variation is not None:
        registry.check_variation(task, variation)
    seed_start = registry.TEST_SEED_START if seed_start is None else seed_start
    obs_mode = "rgb+depth+segmentation" if render_out else "none"
    env, _ = registry.make_env(task, obs_mode=obs_mode)
    env.unwrapped.skip_observation = True
    successes, failures, seconds, rows = 0, collections.Counter(), [], []
    frames = []
    try:
        for ep in range(episodes):
            seed = seed_start + ep
            v = variation if variation is not None else ep % len(cls.VARIATIONS)
            env.reset(seed=seed, options={"variation": v})
            if render_out and ep == 0:
                frames += save_frames(env, Path(render_out), "first")
            result = ExpertRunner(env).run()
            if render_out and ep == 0:
                frames += save_frames(env, Path(render_out), "last")
            seconds.append(result.seconds)
            if result.success_once:
                successes += 1
            else:
                failures[result.failure_reason] += 1
            rows.append({"seed": seed, "variation": v, "success": result.success_once, "failure_reason": result.failure_reason,
                         "detail": result.detail, "control_steps": result.control_steps, "seconds": round(result.seconds, 2),
                         "plans": result.plans, "trajectory_digest": result.digest()})
            print(f"  {task} seed {seed} var {v}: {'ok' if result.success_once else 'FAIL ' + str(result.failure_reason) + ' ' + result.detail}"
                  f" ({result.control_steps} steps, {result.seconds:.1f} s)", file=sys.stderr, flush=True)
    finally:
        env.close()
    return {
        "task": task,
        "episodes": episodes,
        "successes": successes,
        "success_rate": successes / episodes if episodes else 0.0,
        "failures": dict(failures),
        "seconds_per_episode": statistics.mean(seconds) if seconds else 0.0,
        "seed_start": seed_start,
        "frames": frames,
        "per_episode": rows,
    }


def commit_line() -> str:
    from harness.provenance import git_commit

    commit = git_commit()
    return "unknown" if commit is None else commit.replace("-dirty", " (with uncommitted changes)")


def table(tasks: list[str], episodes: int, seed_start: int | None, out: Path, title: str, command: str) -> dict:
    import time

    from harness.provenance import machine
    from harness.stats import wilson_interval

    t0 = time.perf_counter()
    commit = commit_line()  # the code that runs, not whatever is checked out when it ends
    summaries = []
    for task in tasks:
        s = check(task, episodes, seed_start, None, None)
        summaries.append(s)
        # write as we go: an interrupted table keeps the tasks already checked (the summaries
        # only; per-episode rows are raw data and stay out of results/)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps([{k: v for k, v in x.items() if k != "per_episode"} for x in summaries], indent=1))
    wall = time.perf_counter() - t0
    lines = [f"# {title}", "",
             f"Command: `{command}`  ", f"Commit: {commit}  ", f"Machine: {machine()}  ",
             f"Episodes per task: {episodes}, seeds from {summaries[0]['seed_start'] if summaries else seed_start} (the test range), "
             f"variations cycled; wall time {wall / 60:.1f} min.", "",
             "| task | group | success | k / n | Wilson 95% | failures | s / episode |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for s in summaries:
        lo, hi = wilson_interval(s["successes"], s["episodes"])
        group = registry.task_class(s["task"]).GROUP
        fails = ", ".join(f"{k} x{v}" for k, v in sorted(s["failures"].items())) or "-"
        lines.append(f"| {s['task']} | {group} | {s['success_rate']:.0%} | {s['successes']} / {s['episodes']} | "
                     f"[{lo:.2f}, {hi:.2f}] | {fails} | {s['seconds_per_episode']:.1f} |")
    out.write_text("\n".join(lines) + "\n")
    return {"tasks": summaries, "wall_seconds": wall, "out": str(out)}


def bench_control(tasks: list[str], steps: int, seed: int, controller: str = "pd_ee_pose") -> list[dict]:
    """Milliseconds per control step of each task's env as the executor drives it (absolute
    pose targets wobbling around the start pose, observations skipped), split into the
    physics substeps and the task's success test (both timed inside env.step), the
    controller with the rest of env.step, and our pose-to-action conversion (for
    pd_joint_pos it holds the inverse kinematics). A failing learned policy's evaluation
    costs its control budget times the sum of env.step and the conversion."""
    import time

    from harness import control

    rows = []
    for task in tasks:
        env, _ = registry.make_env(task, obs_mode="rgb+depth+segmentation", control_mode=controller)
        try:
            env.reset(seed=seed, options={"variation": 0})
            u = env.unwrapped
            u.skip_observation = True
            spent = {"physics": 0.0, "success": 0.0}

            def timed(fn, part):
                def wrapper(*a, **k):
                    t = time.perf_counter()
                    try:
                        return fn(*a, **k)
                    finally:
                        spent[part] += time.perf_counter() - t
                return wrapper

            u.scene.step = timed(u.scene.step, "physics")  # instance attributes: env.step looks them up there
            u.evaluate = timed(u.evaluate, "success")
            p0 = control.tcp_pose(env)
            targets = []
            for i in range(steps + 10):
                t = p0.copy()
                t[0] += 0.03 * np.sin(i / 20)
                t[2] += 0.02 * np.cos(i / 15)
                targets.append(t)
            for t in targets[:10]:  # warm-up
                env.step(control.ee_action(env, t, 1.0))
            spent.update(physics=0.0, success=0.0)
            action_s = step_s = 0.0
            for t in targets[10:]:
                t0 = time.perf_counter()
                a = control.ee_action(env, t, 1.0)
                t1 = time.perf_counter()
                env.step(a)
                action_s += t1 - t0
                step_s += time.perf_counter() - t1
        finally:
            env.close()
        ms = lambda x: round(x / steps * 1e3, 3)  # noqa: E731
        rows.append({"task": task, "controller": controller, "steps": steps, "substeps": u.sim_freq // u.control_freq, "env_step_ms": ms(step_s),
                     "physics_ms": ms(spent["physics"]), "success_test_ms": ms(spent["success"]), "action_ms": ms(action_s),
                     "controller_and_rest_ms": ms(step_s - spent["physics"] - spent["success"]),
                     "control_step_ms": ms(step_s + action_s)})
    return rows

def controller_tracking(task: str, seed: int, controller: str, reference: str = "pd_ee_pose") -> dict:
    """The expert's episode under the `reference` controller, and the same commanded
    poses and grippers replayed step by step under `controller` from the same initial
    state: how far the TCP of the replay is from the reference's at each control step, and
    whether the replay still solves the task."""
    from harness import control
    from harness.follower import success_of
    from tasks.expert import ExpertRunner

    env, _ = registry.make_env(task, control_mode=reference)
    try:
        env.reset(seed=seed, options={"variation": 0})
        env.unwrapped.skip_observation = True
        result = ExpertRunner(env).run()
    finally:
        env.close()
    tr = result.trajectory
    commands, reference_tcp = np.asarray(tr["action"])[1:], np.asarray(tr["tcp_pose"])[1:]
    env, _ = registry.make_env(task, control_mode=controller)
    replay_tcp, solved = [], False
    try:
        env.reset(seed=seed, options={"variation": 0})
        env.unwrapped.skip_observation = True
        for c in commands:
            info = env.step(control.ee_action(env, c[:7], c[7]))[4]
            solved = solved or success_of(info)
            replay_tcp.append(control.tcp_pose(env))
    finally:
        env.close()
    replay_tcp = np.asarray(replay_tcp)
    mm = np.linalg.norm(replay_tcp[:, :3] - reference_tcp[:, :3], axis=1) * 1e3
    deg = control.rotation_angle_deg(replay_tcp[:, 3:], reference_tcp[:, 3:])
    return {"task": task, "seed": seed, "controller": controller, "reference": reference, "steps": len(commands),
            "reference_solved": bool(result.success_once), "replay_solved": bool(solved),
            "position_mm_median": round(float(np.median(mm)), 3), "position_mm_p95": round(float(np.percentile(mm, 95)), 3),
            "position_mm_max": round(float(mm.max()), 3), "rotation_deg_median": round(float(np.median(deg)), 3),
            "rotation_deg_p95": round(float(np.percentile(deg, 95)), 3), "rotation_deg_max": round(float(deg.max()), 3)}


def _bench_tasks(names: list[str] | None) -> list[str] | None:
    """The tasks a bench command runs (default: every task), or None after saying
    which name is unknown."""
    tasks = names or list(registry.TASKS)
    try:
        for t in tasks:
            registry.task_class(t)
    except (KeyError, ValueError) as e:
        print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
        return None
    return tasks


def _known_controllers(names: list[str]) -> bool:
    from harness.control import CONTROLLERS

    for c in names:
        if c not in CONTROLLERS:
            print(f"error: unknown controller {c!r}; controllers: {', '.join(CONTROLLERS)}", file=sys.stderr)
            return False
    return True


def bench_tracking_main(args) -> int:
    from harness.provenance import machine

    tasks = _bench_tasks(args.tasks)
    if tasks is None or not _known_controllers([args.controller]):
        return 2
    rows = [controller_tracking(t, args.seed, args.controller) for t in tasks]
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows}))
        return 0
    print(f"the expert's commanded poses under pd_ee_pose, replayed under {args.controller} (seed {args.seed}): "
          f"TCP distance per control step")
    print(f"{'task':<30} {'steps':>6} {'mm median':>10} {'p95':>7} {'max':>7} {'deg median':>11} {'p95':>6} {'max':>6}  solved (ref / replay)")
    for r in rows:
        print(f"{r['task']:<30} {r['steps']:>6} {r['position_mm_median']:>10.3f} {r['position_mm_p95']:>7.2f} {r['position_mm_max']:>7.2f} "
              f"{r['rotation_deg_median']:>11.3f} {r['rotation_deg_p95']:>6.2f} {r['rotation_deg_max']:>6.2f}  "
              f"{r['reference_solved']} / {r['replay_solved']}")
    return 0


def bench_control_main(args) -> int:
    tasks = _bench_tasks(args.tasks)
    if tasks is None:
        return 2
    if args.steps < 1:
        print("--steps must be at least 1", file=sys.stderr)
        return 2
    from harness.provenance import machine

    from harness.control import CONTROLLERS

    controllers = args.controllers or list(CONTROLLERS)
    if not _known_controllers(controllers):
        return 2
    rows = [r for t in tasks for c in controllers for r in bench_control([t], args.steps, args.seed, c)]  # side by side, task by task
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows}))
        return 0
    print(f"ms per control step ({args.steps} steps per task; {machine()}); control step = env.step + action")
    print(f"{'task':<30} {'controller':<13} {'step':>7} {'env.step':>9} {'controller+':>12} {'physics':>8} {'success':>8} {'action':>7}")
    for r in rows:
        print(f"{r['task']:<30} {r['controller']:<13} {r['control_step_ms']:>7.2f} {r['env_step_ms']:>9.2f} "
              f"{r['controller_and_rest_ms']:>12.2f} {r['physics_ms']:>8.2f} {r['success_test_ms']:>8.2f} {r['action_ms']:>7.2f}")
    if len(controllers) > 1:
        import statistics

        by = {c: {r["task"]: r["control_step_ms"] for r in rows if r["controller"] == c} for c in controllers}
        base = controllers[0]
        for c in controllers[1:]:
            ratios = [by[base][t] / by[c][t] for t in tasks]
            print(f"{base} / {c}, control step, median over {len(tasks)} tasks: {statistics.median(ratios):.2f}x")
    return 0


def main(args) -> int:
    if args.tasks_command == "list":
        rows = list_tasks()
        if args.json:
            print(json.dumps(rows))
        else:
            for r in rows:
                print(f"{r['name']:<26} group {r['group']}  {len(r['variations'])} variation(s)")
                for i, v in enumerate(r["variations"]):
                    print(f"    {i}: {v[0]!r}" + (f" (+{len(v) - 1} phrasings)" if len(v) > 1 else ""))
        return 0
    if args.tasks_command == "check":
        if args.episodes < 1:
            print("--episodes must be at least 1", file=sys.stderr)
            return 2
        try:
            summary = check(args.task, args.episodes, args.seed_start, args.variation, args.render_out)
        except (KeyError, ValueError) as e:
            print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps({k: v for k, v in summary.items() if k != "per_episode"} | {"per_episode": summary["per_episode"]}))
        else:
            s = summary
            print(f"{s['task']}: expert success {s['successes']}/{s['episodes']} = {s['success_rate']:.0%}, "
                  f"{s['seconds_per_episode']:.1f} s per episode (seeds from {s['seed_start']})")
            for reason, n in sorted(s["failures"].items()):
                print(f"    failed: {reason} x{n}")
            for f in s["frames"]:
                print(f"    wrote {f}")
        return 0
    if args.tasks_command == "table":
        tasks = args.tasks or list(registry.TASKS)
        try:
            for t in tasks:
                registry.task_class(t)
            command = "harness " + shlex.join(sys.argv[1:])  # as typed (argv[0] is `harness` or harness/cli.py)
            result = table(tasks, args.episodes, args.seed_start, Path(args.out), args.title, command)
        except (KeyError, ValueError) as e:
            print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps({"out": result["out"], "wall_seconds": result["wall_seconds"],
                              "tasks": [{k: v for k, v in s.items() if k != "per_episode"} for s in result["tasks"]]}))
        else:
            print(Path(args.out).read_text())
        return 0
    raise AssertionError(args.tasks_command)
