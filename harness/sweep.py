"""`harness sweep SPEC [--backend local|ray]`: runs a sweep's plan (harness/sweep_plan.py:
the spec and its jobs) in a local process pool or as Ray tasks (RayJobs: a local Ray
instance, or a cluster whose nodes share the out folder), each job when the jobs it needs
have succeeded.

Resumable by construction: every job is idempotent. Demo recording skips complete files,
training resumes from its last checkpoint (and returns at once when it has all its steps),
evaluation skips episodes already in the results store, whose primary key refuses a
second row for an episode. So a sweep killed at any moment and restarted reruns nothing
that finished and counts nothing twice.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from pathlib import Path

from harness.results import arm_label
from harness.sweep_log import RUNS_LOG, MemoryUse, TimeLeft, available_mb
from harness.sweep_plan import INFERENCE_FACTORS, Ablation, Job, Spec, load, plan, plan_ablation
from harness.workers import USER_THREADS, end_with_this_process, threads_per_worker


def run_job(job: Job) -> dict:
    """Run one job in this process; returns what it did. Idempotent."""
    t0 = time.perf_counter()
    a = job.args
    if job.kind == "demos":
        from harness import demos

        from tasks.expert import Perturbation

        outcomes = demos.record(a["task"], a["episodes"], Path(a["out"]), resolution=a.get("resolution"), progress=False,
                                perturbation=Perturbation(**a.get("perturbation", {})),
                                views=demos.KeyframeViews(**a.get("keyframe_views", {})))
        failed = [o for o in outcomes if o.status == "failed"]
        recorded = len(list(Path(a["out"]).glob("*.mcap")))
        if recorded == 0:
            raise RuntimeError(f"no demo of {a['task']} was recorded ({len(failed)} expert failures)")
        info = {"recorded": recorded, "newly_recorded": sum(o.status == "recorded" for o in outcomes),
                "expert_failures": len(failed)}
    elif job.kind == "train":
        import chained_policy as cp

        from harness.provenance import git_commit

        cfg = cp.default_config(a["preset"], a["method"])
        cfg["training"]["seed"] = a["seed"]
        if a["steps"]:
            cfg["training"]["steps"] = a["steps"]
        if a.get("overrides"):
            from harness.training import apply_override

            for key, value in a["overrides"].items():
                apply_override(cfg, f"{key}={json.dumps(value)}")
        summary = cp.train(cfg, a["demos"], a["out"], commit=git_commit(), init_from=a["init_from"])
        info = {"steps_done": summary["steps_done"], "resumed_from": summary["resumed_from"]}
    elif job.kind == "eval":
        from harness import episodes

        policy = episodes.make_policy(a["method"], a["checkpoint"], **a.get("inference", {}))
        if a.get("arm"):
            policy.method = a["arm"]  # an ablation arm: its own label in the results store
        camera = "perturbed" if a["camera_perturb"] else "default"
        keys = episodes.episode_keys(a["task"], a["episodes"], a["seed_start"])
        todo = episodes.pending_keys(a["results"], a["task"], policy.method, policy.checkpoint_hash, camera, keys)
        if a.get("also_done"):  # a Ray shard: episodes already in the sweep's own store are done too
            todo = episodes.pending_keys(a["also_done"], a["task"], policy.method, policy.checkpoint_hash, camera, todo)
        if todo:
            episodes.run_keys(a["task"], policy, a["checkpoint"], todo, a["camera_perturb"], a["results"], None,
                              macro_budget=a.get("macro_budget"))
        info = {"episodes_run": len(todo), "already_stored": len(keys) - len(todo)}
    else:
        raise AssertionError(job.kind)
    info["seconds"] = round(time.perf_counter() - t0, 1)
    return info


def dependents(jobs: list[Job]) -> dict[str, int]:
    """How many jobs of the plan need each job, directly or through others (a task's demos
    are needed by all its training and evaluation, a keypose head by its denoisers and their
    evaluations, a leaf training only by its evaluation)."""
    needed_by: dict[str, set[str]] = {j.name: set() for j in jobs}
    for j in jobs:
        for d in j.after:
            if d in needed_by:
                needed_by[d].add(j.name)
    memo: dict[str, set[str]] = {}

    def below(name: str) -> set[str]:
        if name not in memo:
            memo[name] = set()
            for n in needed_by[name]:
                memo[name] |= {n} | below(n)
        return memo[name]

    return {j.name: len(below(j.name)) for j in jobs}


def start_order(ready: list[Job], needed: dict[str, int] | None = None, cost=None) -> list[Job]:
    """The order in which ready jobs start: evaluations first, so that a sweep cut short has
    finished whole cells (rows a report can show) rather than checkpoints nobody evaluated;
    then the jobs more jobs wait for (`dependents`: demos, then keypose heads), so that one
    long leaf training (openloop_diffusion's) does not hold back a task's demos or a head
    while the other worker idles; of those alike, the shorter first (`cost`: estimated
    seconds, TimeLeft.cost), so that more cells finish sooner; otherwise plan order."""
    needed = needed or {}

    def seconds(j: Job) -> float:
        c = cost(j) if cost is not None else None
        return 0.0 if c is None else c

    return sorted(ready, key=lambda j: (j.kind != "eval", -needed.get(j.name, 0), seconds(j)))


RAMP_SECONDS = 180.0  # a job started this recently may not have reached its peak memory yet


MEMORY_MARGIN = (1.1, 1024.0)  # a job's expected peak is taken 10% larger, and 1 GB kept free besides


def fits(estimate_mb: float | None, available: float | None, ramping_mb: float) -> bool:
    """Whether a job expected to need `estimate_mb` at its peak fits in the `available`
    memory less what the jobs still starting up (`ramping_mb`) will take, with a margin (a
    denoiser of a task may need a little more than its head did); unknown figures do not
    hold a job back."""
    if estimate_mb is None or available is None:
        return True
    scale, spare = MEMORY_MARGIN
    return estimate_mb * scale + spare <= available - ramping_mb


def may_start(estimate_mb: float | None, available: float | None, ramping_mb: float | None, held_back: bool) -> bool:
    """Whether a ready job starts beside running ones: no running job of unknown size is
    still starting up (`ramping_mb` None: the free memory does not show yet what it will
    take), the job fits (`fits`), and where a job before it in the start order is held
    back for memory, its own peak is known (a job of unknown size overtaking one that waits
    for memory could take what that one waits for)."""
    if available is None:
        return True
    if ramping_mb is None or (held_back and estimate_mb is None):
        return False
    return fits(estimate_mb, available, ramping_mb)


def threads_for(ready: int, running: int, threads_alone: int | None) -> int | None:
    """libtorch threads for the next job to start, given how many jobs are ready (it among
    them) and running: every core's thread when it starts alone with no other job ready
    (no job can become ready before a running one ends, so it stays alone until it ends),
    else None: the per-worker share of OMP_NUM_THREADS."""
    return threads_alone if running == 0 and ready == 1 else None


def _worker(job: Job, threads: int | None = None):
    try:
        if threads:
            import torch

            torch.set_num_threads(threads)  # this process runs this one job (a fresh process per job)
        info = run_job(job)
        if threads:
            info["threads"] = threads
        info["peak_rss_mb"] = peak_rss_mb()
        return job.name, True, info
    except BaseException as e:  # noqa: BLE001 - reported, the sweep goes on
        return job.name, False, {"error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc(limit=4)[-1500:]}


def peak_rss_mb() -> int:
    """This process's peak resident memory (a pool worker runs one job: that job's)."""
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)  # Linux: kilobytes


def _ray_worker(job: Job, cwd: str):
    os.chdir(cwd)  # the same path on every node: the shared out folder's parent
    return _worker(job)


class PoolJobs:
    """Jobs in a local process pool, one fresh process per job."""

    def __init__(self, workers: int):
        self.slots = workers
        # a job alone takes every core, unless the user capped the threads (OMP_NUM_THREADS set
        # before the sweep: the other cores are busy with something else)
        self.threads_alone = USER_THREADS or os.cpu_count() or 1
        self.pool = mp.get_context("spawn").Pool(workers, maxtasksperchild=1)
        self.local = True  # its jobs share this machine's memory

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.pool.terminate()

    def submit(self, job: Job, threads: int | None = None):
        return self.pool.apply_async(_worker, (job, threads))

    def finished(self, running: dict) -> list[tuple[str, bool, dict]]:
        return [r.get() for name, r in list(running.items()) if r.ready()]


class RayJobs:
    """The same jobs as Ray tasks (one CPU each, a fresh worker process per job), on a local
    Ray instance with `spec.workers` CPUs or on the cluster at `address`. Every node must see
    the sweep's out folder (demos and checkpoints are passed by path, e.g. over NFS).
    Evaluation jobs write their own shard store (out/shards/), which the driver merges into
    out/results.sqlite when the job ends: one writer for the shared SQLite file."""

    def __init__(self, spec, address: str | None):
        import ray

        self.ray = ray
        self.results = Path(spec.out) / "results.sqlite"
        self.shards = Path(spec.out) / "shards"
        self.shards.mkdir(parents=True, exist_ok=True)
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(num_cpus=spec.workers, include_dashboard=False, log_to_driver=False)
        self.slots = max(1, int(ray.cluster_resources().get("CPU", spec.workers)))
        self.threads_alone = None  # a Ray task holds one CPU of its node, alone or not
        self.local = False  # its jobs spread over the nodes: this machine's memory says nothing
        self.remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(_ray_worker)
        self.cwd = os.getcwd()  # job paths are relative to the driver's folder
        self.shard_of = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.ray.shutdown()

    def submit(self, job: Job, threads: int | None = None):
        if job.kind == "eval":
            shard = self.shards / (job.name.replace(" ", "__").replace("/", "_") + ".sqlite")
            self.shard_of[job.name] = shard
            job = dataclasses.replace(job, args={**job.args, "results": str(shard), "also_done": str(self.results)})
        return self.remote.remote(job, self.cwd)

    def finished(self, running: dict) -> list[tuple[str, bool, dict]]:
        from harness import results as store

        refs = {ref: name for name, ref in running.items()}
        done, _ = self.ray.wait(list(refs), num_returns=len(refs), timeout=0)
        out = []
        for ref in done:
            name, ok, info = self.ray.get(ref)
            shard = self.shard_of.get(name)
            if shard is not None and shard.exists():
                info["merged"] = store.merge_new(self.results, shard)
            out.append((name, ok, info))
        return out


def run(spec: Spec | Ablation, progress: bool = True, log=None, backend: str = "local", address: str | None = None) -> dict:
    """Run every job whose dependencies succeeded, `spec.workers` at a time (locally) or
    as many as the Ray cluster has CPUs; of the jobs ready, evaluations start first, the
    rest by how many jobs wait for them, then the shorter first (`start_order`)."""
    from tqdm import tqdm

    jobs = plan_ablation(spec) if isinstance(spec, Ablation) else plan(spec)
    by_name = {j.name: j for j in jobs}
    needed = dependents(jobs)
    Path(spec.out).mkdir(parents=True, exist_ok=True)
    if isinstance(spec, Ablation):
        # what `harness report` needs to lay the store out as an ablation table
        (Path(spec.out) / "ablation.json").write_text(json.dumps({
            "name": spec.name, "base": spec.base, "method": spec.method, "factor": spec.factor,
            "values": spec.values, "default": spec.default, "arms": spec.arms(),
            "default_arm": arm_label(spec.method, spec.factor, spec.default), "camera": spec.camera,
            "kind": "inference" if spec.factor in INFERENCE_FACTORS else "training"}, indent=1))
    log_path = Path(spec.out) / "sweep.log"
    clock = TimeLeft(log_path, jobs)
    memory = MemoryUse(log_path, jobs)
    from harness.provenance import git_commit

    with open(Path(spec.out) / RUNS_LOG, "a") as f:  # one line per run of this sweep, for its total wall time
        f.write(json.dumps({"started": round(time.time(), 1), "commit": git_commit(), "jobs": len(jobs)}) + "\n")
    state = {}  # name -> "ok" | "failed" | "skipped"
    running = {}
    bar = tqdm(total=len(jobs), desc=f"sweep {spec.name}", unit="job", disable=not progress, file=sys.stderr)
    t0 = time.perf_counter()

    def note(name, ok, info):
        state[name] = "ok" if ok else "failed"
        line = json.dumps({"job": name, "ok": ok, **info, "at": round(time.time(), 1)})
        with open(log_path, "a") as f:
            f.write(line + "\n")
        if log is not None:
            log(line)
        bar.update(1)
        clock.finished(name, info)
        left = clock.seconds_left([j for j in jobs if j.name not in state], running, jobs_runner.slots)
        bar.set_postfix_str(f"running: {', '.join(running) or '-'}; "
                            + ("time left: estimating" if left is None else f"~{left / 60:.0f} min left"), refresh=True)

    # one libtorch/OpenMP thread pool per worker (harness.workers): training ran several times
    # slower on 2 cores with one pool per core per worker
    os.environ.setdefault("OMP_NUM_THREADS", str(threads_per_worker(spec.workers)))
    jobs_runner = RayJobs(spec, address) if backend == "ray" else PoolJobs(spec.workers)
    with end_with_this_process(), jobs_runner:
        while len(state) < len(jobs):
            ready = []
            for j in jobs:
                if j.name in state or j.name in running:
                    continue
                deps = [state.get(d) for d in j.after if d in by_name]
                if any(d in ("failed", "skipped") for d in deps):
                    state[j.name] = "skipped"
                    bar.update(1)
                    with open(log_path, "a") as f:
                        f.write(json.dumps({"job": j.name, "ok": False, "skipped": "a job it needs failed",
                                            "at": round(time.time(), 1)}) + "\n")
                    continue
                if all(d == "ok" for d in deps):
                    ready.append(j)
            ready = start_order(ready, needed, clock.cost)
            # the free memory, read only when a job may start (not every tick while all slots are busy)
            free = available_mb() if jobs_runner.local and ready and len(running) < jobs_runner.slots else None
            held_back = False  # a job earlier in the start order waits for memory
            for j in ready:
                if len(running) >= jobs_runner.slots:
                    break
                now = time.perf_counter()
                starting = [memory.estimate(by_name[n]) for n in running if now - clock.t_start.get(n, 0.0) < RAMP_SECONDS]
                ramping = None if None in starting else sum(starting)
                if running and not may_start(memory.estimate(j), free, ramping, held_back):
                    held_back = True  # it waits for a running job to end; a smaller one of known size may go first
                    continue
                # an evaluation runs its policy on one thread whatever it is given (harness.workers.policy_threads)
                threads = None if j.kind == "eval" else threads_for(len(ready), len(running), jobs_runner.threads_alone)
                running[j.name] = jobs_runner.submit(j, threads=threads)
                clock.started(j.name)
            for name, ok, info in jobs_runner.finished(running):
                del running[name]
                memory.finished(name, info)
                note(name, ok, info)
            time.sleep(0.2)
    bar.close()
    failed = sorted(n for n, s in state.items() if s != "ok")
    return {"name": spec.name, "jobs": len(jobs), "ok": sum(s == "ok" for s in state.values()), "failed": failed,
            "results": str(Path(spec.out) / "results.sqlite"), "seconds": round(time.perf_counter() - t0, 1)}


def restrict(spec: Spec | Ablation, tasks=None, methods=None, demos=None, out=None) -> None:
    """The command line's narrowing of a spec: some of its tasks or methods, fewer demos per
    task (the first N seeds of the spec's), another output folder. A demo-count curve is the
    same spec at several `demos` with one `out` each."""
    if tasks:
        outside = [t for t in tasks if t not in spec.tasks]
        if outside:
            raise ValueError(f"--tasks {' '.join(outside)}: not among the spec's tasks ({', '.join(spec.tasks)})")
        if isinstance(spec, Spec) and spec.multi_task and set(tasks) != set(spec.tasks) and not out:
            raise ValueError(f"--tasks {' '.join(tasks)}: this spec's multi-task model learns from all its tasks' demos "
                             f"({', '.join(spec.tasks)}); fewer tasks make another model: give --out too")
        spec.tasks = [t for t in spec.tasks if t in tasks]
    if isinstance(spec, Ablation):
        if methods or demos is not None or out:
            raise ValueError("--methods, --demos and --out narrow a benchmark spec; an ablation spec takes its "
                             "demos and checkpoints from its base")
        return
    if methods:
        outside = [m for m in methods if m not in spec.methods]
        if outside:
            raise ValueError(f"--methods {' '.join(outside)}: not among the spec's methods ({', '.join(spec.methods)})")
        spec.methods = [m for m in spec.methods if m in methods]
    if demos is not None:
        if demos <= 0:
            raise ValueError(f"--demos {demos}: give a positive number of demos per task")
        if demos != spec.demos and not out:
            raise ValueError(f"--demos {demos}: give --out too; {spec.out} holds the spec's {spec.demos} demos per "
                             "task and what was trained on them")
        spec.demos = demos
    if out:
        spec.out = out


def main(args) -> int:
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            print("error: --backend ray needs the ray package (make setup installs it)", file=sys.stderr)
            return 2
    try:
        spec = load(args.spec)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.workers:
        spec.workers = args.workers
    try:
        restrict(spec, tasks=args.tasks, methods=args.methods, demos=args.demos, out=args.out)
    except ValueError as e:
        print(f"error: {args.spec}: {e}", file=sys.stderr)
        return 2
    summary = run(spec, progress=not args.json, backend=args.backend, address=args.address)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"sweep {summary['name']}: {summary['ok']}/{summary['jobs']} jobs ok in {summary['seconds']:.0f} s; "
              f"results in {summary['results']}" + (f"; failed or skipped: {', '.join(summary['failed'])}" if summary["failed"] else ""))
    return 0 if not summary["failed"] else 1
