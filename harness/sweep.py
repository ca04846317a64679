"""`harness sweep SPEC`: a grid of demo, training and evaluation jobs (tasks x methods x
training seeds x camera settings) run in a local process pool.

Resumable by construction: every job is idempotent. Demo recording skips complete files,
training resumes from its last checkpoint (and returns at once when it has all its steps),
evaluation skips episodes already in the results store, whose primary key refuses a
second row for an episode. So a sweep killed at any moment and restarted reruns nothing
that finished and counts nothing twice.

The spec is TOML:

    name = "smoke"
    preset = "smoke"                 # policy preset: smoke | cpu | paper
    tasks = ["close_door"]
    methods = ["expert", "act3d_planner", "chained_diffuser"]
    train_seeds = [0]
    episodes = 2                     # evaluation episodes per (task, method, seed, camera)
    cameras = ["default", "perturbed"]
    demos = 2                        # demos per task (recorded when missing)
    out = "runs/sweep/smoke"         # demos/, checkpoints/, results.sqlite, sweep.log
    workers = 2
    steps = { act3d_planner = 20 }   # optional: training steps per method
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
import tomllib
import traceback
from pathlib import Path

from harness.policy_cli import METHODS, PRESETS

ALL_METHODS = METHODS + ("expert",)
CAMERAS = ("default", "perturbed")


@dataclasses.dataclass
class Spec:
    name: str
    preset: str
    tasks: list[str]
    methods: list[str]
    train_seeds: list[int]
    episodes: int
    cameras: list[str]
    demos: int
    out: str
    workers: int = 1
    steps: dict = dataclasses.field(default_factory=dict)
    seed_start: int | None = None
    # macro steps per evaluation episode (default: the task's budget); the smoke preset
    # caps it so a pipeline check stays short
    macro_budget: int | None = None
    # camera perturbation only where the paper measures it (Table 4: group A)
    perturb_groups: list = dataclasses.field(default_factory=lambda: ["A", "B"])

    @staticmethod
    def load(path: str | Path) -> "Spec":
        from tasks import registry

        try:
            raw = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"{path}: cannot read the sweep spec ({e})") from e
        fields = {f.name for f in dataclasses.fields(Spec)}
        unknown = set(raw) - fields
        if unknown:
            raise ValueError(f"{path}: unknown keys {sorted(unknown)}; a spec has {sorted(fields)}")
        required = {f.name for f in dataclasses.fields(Spec) if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
        missing = required - set(raw)
        if missing:
            raise ValueError(f"{path}: missing keys {sorted(missing)}")
        spec = Spec(**raw)
        if spec.preset not in PRESETS:
            raise ValueError(f"{path}: preset {spec.preset!r}; presets: {', '.join(PRESETS)}")
        for t in spec.tasks:
            if t not in registry.TASK_MODULES:
                raise ValueError(f"{path}: unknown task {t!r}; the suite has {', '.join(sorted(registry.TASK_MODULES))}")
        for m in spec.methods:
            if m not in ALL_METHODS:
                raise ValueError(f"{path}: unknown method {m!r}; methods: {', '.join(ALL_METHODS)}")
        for c in spec.cameras:
            if c not in CAMERAS:
                raise ValueError(f"{path}: unknown camera setting {c!r}; use {', '.join(CAMERAS)}")
        if spec.episodes <= 0 or spec.demos < 0 or spec.workers <= 0:
            raise ValueError(f"{path}: episodes and workers must be positive, demos >= 0")
        return spec


@dataclasses.dataclass
class Job:
    kind: str  # demos | train | eval
    name: str
    args: dict
    after: list[str]


def plan(spec: Spec) -> list[Job]:
    out = Path(spec.out)
    jobs = []
    learned = [m for m in spec.methods if m != "expert"]
    for task in spec.tasks:
        demos = str(out / "demos" / task)
        if learned:
            jobs.append(Job("demos", f"demos {task}", {"task": task, "episodes": spec.demos, "out": demos}, []))
        for seed in spec.train_seeds:
            for method in learned:
                ckpt = str(out / "checkpoints" / task / method / f"seed{seed}")
                after = [f"demos {task}"]
                init_from = None
                if method in ("chained_diffuser", "act3d_regression") and "act3d_planner" in learned:
                    # reuse the trained keypose head instead of retraining it
                    init_from = str(out / "checkpoints" / task / "act3d_planner" / f"seed{seed}")
                    after.append(f"train {task} act3d_planner seed{seed}")
                jobs.append(Job("train", f"train {task} {method} seed{seed}",
                                {"task": task, "method": method, "preset": spec.preset, "seed": seed, "demos": demos,
                                 "out": ckpt, "steps": spec.steps.get(method), "init_from": init_from}, after))
        from tasks import registry

        cameras = [c for c in spec.cameras if c == "default" or registry.task_class(task).GROUP in spec.perturb_groups]
        for method in spec.methods:
            seeds = [None] if method == "expert" else spec.train_seeds
            for seed in seeds:
                ckpt = None if method == "expert" else str(out / "checkpoints" / task / method / f"seed{seed}")
                for camera in cameras:
                    tag = "" if seed is None else f" seed{seed}"
                    jobs.append(Job("eval", f"eval {task} {method}{tag} {camera}",
                                    {"task": task, "method": method, "checkpoint": ckpt, "episodes": spec.episodes,
                                     "camera_perturb": camera == "perturbed", "results": str(out / "results.sqlite"),
                                     "seed_start": spec.seed_start, "macro_budget": spec.macro_budget},
                                    [] if seed is None else [f"train {task} {method} seed{seed}"]))
    return jobs


def run_job(job: Job) -> dict:
    """Run one job in this process; returns what it did. Idempotent."""
    t0 = time.perf_counter()
    a = job.args
    if job.kind == "demos":
        from harness import demos

        outcomes = demos.record(a["task"], a["episodes"], Path(a["out"]), progress=False)
        failed = [o for o in outcomes if o.status == "failed"]
        recorded = len(list(Path(a["out"]).glob("*.mcap")))
        if recorded == 0:
            raise RuntimeError(f"no demo of {a['task']} was recorded ({len(failed)} expert failures)")
        info = {"recorded": recorded, "expert_failures": len(failed)}
    elif job.kind == "train":
        import chained_policy as cp

        from harness.provenance import git_commit

        cfg = cp.default_config(a["preset"], a["method"])
        cfg["training"]["seed"] = a["seed"]
        if a["steps"]:
            cfg["training"]["steps"] = a["steps"]
        summary = cp.train(cfg, [a["demos"]], a["out"], commit=git_commit(), init_from=a["init_from"])
        info = {"steps_done": summary["steps_done"], "resumed_from": summary["resumed_from"]}
    elif job.kind == "eval":
        from harness import eval_cli

        policy = eval_cli.make_policy(a["method"], a["checkpoint"])
        camera = "perturbed" if a["camera_perturb"] else "default"
        keys = eval_cli.episode_keys(a["task"], a["episodes"], a["seed_start"])
        todo = eval_cli.pending_keys(a["results"], a["task"], a["method"], policy.checkpoint_hash, camera, keys)
        if todo:
            eval_cli.run_keys(a["task"], policy, a["checkpoint"], todo, a["camera_perturb"], a["results"], None,
                              macro_budget=a.get("macro_budget"))
        info = {"episodes_run": len(todo), "already_stored": len(keys) - len(todo)}
    else:
        raise AssertionError(job.kind)
    info["seconds"] = round(time.perf_counter() - t0, 1)
    return info


def _worker(job: Job):
    try:
        return job.name, True, run_job(job)
    except BaseException as e:  # noqa: BLE001 - reported, the sweep goes on
        return job.name, False, {"error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc(limit=4)[-1500:]}


def run(spec: Spec, progress: bool = True, log=None) -> dict:
    """Run every job whose dependencies succeeded, `spec.workers` at a time."""
    from tqdm import tqdm

    jobs = plan(spec)
    by_name = {j.name: j for j in jobs}
    Path(spec.out).mkdir(parents=True, exist_ok=True)
    log_path = Path(spec.out) / "sweep.log"
    state = {}  # name -> "ok" | "failed" | "skipped"
    running = {}
    bar = tqdm(total=len(jobs), desc=f"sweep {spec.name}", unit="job", disable=not progress, file=sys.stderr)
    t0 = time.perf_counter()

    def note(name, ok, info):
        state[name] = "ok" if ok else "failed"
        line = json.dumps({"job": name, "ok": ok, **info})
        with open(log_path, "a") as f:
            f.write(line + "\n")
        if log is not None:
            log(line)
        bar.update(1)
        done = len(state)
        elapsed = time.perf_counter() - t0
        eta = elapsed / done * (len(jobs) - done) if done else 0
        bar.set_postfix_str(f"running: {', '.join(running) or '-'}; ~{eta / 60:.0f} min left", refresh=True)

    # one libtorch/OpenMP thread pool per worker, not one per core per worker: oversubscribed
    # pools spin against each other (training ran several times slower on 2 cores)
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // spec.workers)))
    with mp.get_context("spawn").Pool(spec.workers, maxtasksperchild=1) as pool:
        while len(state) < len(jobs):
            for j in jobs:
                if j.name in state or j.name in running:
                    continue
                deps = [state.get(d) for d in j.after if d in by_name]
                if any(d in ("failed", "skipped") for d in deps):
                    state[j.name] = "skipped"
                    bar.update(1)
                    with open(log_path, "a") as f:
                        f.write(json.dumps({"job": j.name, "ok": False, "skipped": "a job it needs failed"}) + "\n")
                    continue
                if all(d == "ok" for d in deps) and len(running) < spec.workers:
                    running[j.name] = pool.apply_async(_worker, (j,))
            for name, r in list(running.items()):
                if r.ready():
                    del running[name]
                    _, ok, info = r.get()
                    note(name, ok, info)
            time.sleep(0.2)
    bar.close()
    failed = sorted(n for n, s in state.items() if s != "ok")
    return {"name": spec.name, "jobs": len(jobs), "ok": sum(s == "ok" for s in state.values()), "failed": failed,
            "results": str(Path(spec.out) / "results.sqlite"), "seconds": round(time.perf_counter() - t0, 1)}


def main(args) -> int:
    if args.backend == "ray":
        print("error: the Ray backend is not built yet; run with --backend local (the default)", file=sys.stderr)
        return 2
    try:
        spec = Spec.load(args.spec)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.workers:
        spec.workers = args.workers
    if args.tasks:
        spec.tasks = args.tasks
    summary = run(spec, progress=not args.json)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"sweep {summary['name']}: {summary['ok']}/{summary['jobs']} jobs ok in {summary['seconds']:.0f} s; "
              f"results in {summary['results']}" + (f"; failed or skipped: {', '.join(summary['failed'])}" if summary["failed"] else ""))
    return 0 if not summary["failed"] else 1
