"""A sweep's own records, read back: the time left in a sweep (each job costed from the
times its kind took in this sweep's log) and the wall time of a sweep over all its runs
(`sweep_runs.jsonl`, one line per run, and `sweep.log`, one line per finished job). The
sweep writes both; the report reads the wall time."""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from harness.sweep_plan import Job


def cost_class(job: Job) -> tuple:
    """Jobs whose durations are alike: demos; training of one method; evaluation of one
    method under one camera setting."""
    if job.kind == "demos":
        return ("demos",)
    if job.kind == "train":
        return ("train", job.args["method"])
    return ("eval", job.args.get("arm") or job.args["method"], bool(job.args["camera_perturb"]))


def full_job_seconds(job: Job, info: dict) -> float | None:
    """What `job` would take from scratch, from one finished run of it (`info` as in
    sweep.log), or None when that run did no work (everything was already done) or
    failed."""
    s = info.get("seconds")
    if s is None or "error" in info:
        return None
    if job.kind == "train":
        new = info["steps_done"] - info["resumed_from"]
        return s * info["steps_done"] / new if new > 0 else None
    if job.kind == "eval":
        run_ = info["episodes_run"]
        return s * (run_ + info["already_stored"]) / run_ if run_ > 0 else None
    new = info.get("newly_recorded", 0)
    return s * info["recorded"] / new if new > 0 else None


def job_entries(log_path: str | Path):
    """The job lines of a sweep.log (one JSON object per finished, failed or skipped job),
    oldest first; none where it does not exist; a line cut by a kill is passed over."""
    if not Path(log_path).exists():
        return
    for line in Path(log_path).read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and "job" in entry:
            yield entry


class TimeLeft:
    """Time left in a sweep, right after a restart too: each job not yet finished is costed
    at the median from-scratch time of its cost class over this sweep's log (earlier runs
    included), and a job an earlier run finished at the median time of such no-op reruns;
    the sum is shared over the workers. Medians, so that a job that spanned a paused or
    contended stretch does not set the estimate."""

    NOOP_SECONDS = 5.0  # a rerun that finds a job done (load, check, return), until one is measured

    def __init__(self, log_path: str | Path, jobs: list[Job]):
        self.by_name = {j.name: j for j in jobs}
        self.samples: dict[tuple, list[float]] = {}
        self.noop: list[float] = []
        self.done_before: set[str] = set()
        self.t_start: dict[str, float] = {}
        for entry in job_entries(log_path):
            if entry.get("ok") and entry["job"] in self.by_name:
                self.done_before.add(entry["job"])
                self.finished(entry["job"], entry)

    def started(self, name: str) -> None:
        self.t_start[name] = time.perf_counter()

    def finished(self, name: str, info: dict) -> None:
        job = self.by_name[name]
        if job.kind == "demos" and "newly_recorded" not in info:
            return  # a log line from before demos said what they recorded: neither kind of sample
        full = full_job_seconds(job, info)
        if full is not None:
            self.samples.setdefault(cost_class(job), []).append(full)
        elif "seconds" in info and "error" not in info:
            self.noop.append(info["seconds"])

    def cost(self, job: Job) -> float | None:
        """Estimated seconds `job` takes: the median from-scratch time of its cost class
        (else of its kind, else of every job), or of a no-op rerun if an earlier run finished
        it; None while no job's time has been measured."""
        if not self.samples:
            return None
        if job.name in self.done_before:
            return statistics.median(self.noop) if self.noop else self.NOOP_SECONDS
        xs = self.samples.get(cost_class(job)) or [x for cls, v in self.samples.items() if cls[0] == job.kind for x in v]
        return statistics.median(xs or [x for v in self.samples.values() for x in v])

    def seconds_left(self, remaining: list[Job], running: dict, slots: int) -> float | None:
        """Estimated seconds until the `remaining` jobs (the running ones among them) are
        done, or None while no job's time has been measured."""
        if not self.samples:
            return None
        total = 0.0
        for j in remaining:
            cost = self.cost(j)
            if j.name in running and j.name in self.t_start:
                cost = max(0.0, cost - (time.perf_counter() - self.t_start[j.name]))
            total += cost
        return total / max(1, slots)


class MemoryUse:
    """The peak memory of a sweep's jobs, read back from its log (`peak_rss_mb`, each job's
    process), so that the scheduler starts a job only where the machine's free memory holds
    it beside the running ones (two trainings on 100 demos each need more than 23 GB)."""

    def __init__(self, log_path: str | Path, jobs: list[Job]):
        self.by_name = {j.name: j for j in jobs}
        self.peaks: dict[str, float] = {}
        for entry in job_entries(log_path):
            if entry["job"] in self.by_name:
                self.finished(entry["job"], entry)

    def finished(self, name: str, info: dict) -> None:
        if info.get("peak_rss_mb"):
            self.peaks[name] = max(self.peaks.get(name, 0.0), float(info["peak_rss_mb"]))

    def estimate(self, job: Job) -> float | None:
        """Megabytes `job` is expected to need at its peak: its own earlier peak, else the
        largest of its task's jobs of the same kind (a task's trainings load the same demos:
        another task's say little, 5 to 14 GB on the lead tasks); None where none has been
        measured."""
        if job.name in self.peaks:
            return self.peaks[job.name]
        alike = [p for n, p in self.peaks.items()
                 if self.by_name[n].kind == job.kind and self.by_name[n].args.get("task") == job.args.get("task")]
        return max(alike) if alike else None


def available_mb() -> float | None:
    """The memory the kernel can give new work now (MemAvailable), or None where
    /proc/meminfo cannot say (not Linux)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


RUNS_LOG = "sweep_runs.jsonl"


def wall_time(out: str | Path) -> dict | None:
    """The wall time a sweep has taken over all its runs (a killed and resumed sweep has
    several): each run counts from its start to the last job it finished, so the time a
    killed run spent on unfinished work is not counted, and stretches between runs are not
    either. None when the folder has no record of its runs (sweeps from before it kept one)."""
    out = Path(out)
    if not (out / RUNS_LOG).exists():
        return None
    starts, commits = [], []
    for line in (out / RUNS_LOG).read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        starts.append(entry["started"])
        commits.append(entry.get("commit"))
    ends = []
    if (out / "sweep.log").exists():
        for line in (out / "sweep.log").read_text().splitlines():
            try:
                at = json.loads(line).get("at")
            except json.JSONDecodeError:
                continue
            if at is not None:
                ends.append(at)
    order = sorted(range(len(starts)), key=lambda i: starts[i])
    total = 0.0
    for k, i in enumerate(order):
        nxt = starts[order[k + 1]] if k + 1 < len(order) else float("inf")
        mine = [a for a in ends if starts[i] <= a < nxt]
        total += max(mine) - starts[i] if mine else 0.0
    return {"seconds": round(total, 1), "runs": len(starts), "commits": sorted({c for c in commits if c})}


def format_wall(w: dict) -> str:
    s = int(round(w["seconds"]))
    text = f"{s // 3600} h {s % 3600 // 60} min" if s >= 3600 else f"{s // 60} min {s % 60} s"
    if w["runs"] > 1:
        text += f" over {w['runs']} runs of the resumed sweep, each to its last finished job"
    if len(w["commits"]) > 1:
        text += f"; runs at commits {', '.join(w['commits'])}"
    return text
