"""Is every expert episode a pure function of its key? Runs `harness tasks check` for each
task twice, each run in a fresh process, and compares the trajectories step for step (the
digest of every recorded control step, tasks.expert.ExpertResult.digest), noting which
episodes needed RRTConnect (the only random sampling in the experts' planning).

    python scripts/check_planning_reproducible.py --out runs/reproducible --episodes 10

Resumable: each (task, run) is one JSON file under --out, skipped when present. Writes
--out/reproducible.csv and prints a summary; exits 1 when any episode differs."""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tasks import registry  # noqa: E402

RUNS = ("a", "b")


def check(task: str, run: str, out: Path, episodes: int, seed_start: int) -> dict:
    path = out / f"{task}.{run}.json"
    if not path.exists():
        r = subprocess.run([sys.executable, "-m", "harness.cli", "tasks", "check", "--task", task, "--episodes", str(episodes),
                            "--seed-start", str(seed_start), "--json"], capture_output=True, text=True, cwd=ROOT)
        if r.returncode != 0:
            raise SystemExit(f"{task} run {run} failed:\n{r.stderr[-2000:]}")
        tmp = path.with_suffix(".tmp")
        tmp.write_text(r.stdout)
        tmp.replace(path)
    return json.loads(path.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed-start", type=int, default=0, help="first seed (default 0: the training range, never test seeds)")
    ap.add_argument("--tasks", nargs="*", help="default: every task")
    ap.add_argument("--workers", type=int, default=2, help="processes at a time (one per core)")
    args = ap.parse_args()
    tasks = args.tasks or list(registry.TASKS)
    for t in tasks:
        registry.task_class(t)  # an unknown task: a clear error before any run
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(t, run) for run in RUNS for t in tasks]
    with ThreadPoolExecutor(args.workers) as pool:
        results = dict(zip(jobs, pool.map(lambda j: check(j[0], j[1], args.out, args.episodes, args.seed_start), jobs)))
    rows, differing = [], 0
    for t in tasks:
        for a, b in zip(results[(t, "a")]["per_episode"], results[(t, "b")]["per_episode"]):
            same = a["trajectory_digest"] == b["trajectory_digest"] and a["success"] == b["success"]
            differing += not same
            rows.append({"task": t, "seed": a["seed"], "variation": a["variation"], "success_a": a["success"],
                         "success_b": b["success"], "rrt_plans": a["plans"].get("rrt", 0), "straight_plans": a["plans"].get("straight", 0),
                         "screw_plans": a["plans"].get("screw", 0), "digest_a": a["trajectory_digest"],
                         "digest_b": b["trajectory_digest"], "identical": same})
    with open(args.out / "reproducible.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    rrt = [r for r in rows if r["rrt_plans"]]
    print(f"{len(rows)} episodes of {len(tasks)} tasks, each run in two fresh processes: {len(rows) - differing} identical, "
          f"{differing} differ; {len(rrt)} episodes needed RRTConnect ({sum(r['identical'] for r in rrt)} of them identical)")
    for r in rows:
        if not r["identical"]:
            print(f"  differs: {r['task']} seed {r['seed']} (rrt plans {r['rrt_plans']})")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
