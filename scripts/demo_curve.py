"""Closed-loop success against demos per task (issue 16): one benchmark spec swept at several
demo counts, the rest of its recipe unchanged.

For each count N, `harness sweep SPEC --tasks TASK --methods ... --demos N --out OUT/dN`
(resumable: a rerun keeps every finished demo, checkpoint and episode), N demos on seeds
0..N-1 (so a smaller set is the start of a larger one), the spec's training steps and test
episodes. Nothing is chosen on any seed: the budgets are the spec's, fixed before the curve.
Then OUT/curve.csv (one row per count and method: successes, Wilson 95%, exact McNemar
against the first method at the same count and against the same method at the fewest demos:
the counts share their test seeds) and OUT/curve.png. `--reference N=CSV` adds a point
already measured with the same spec at N demos from a report's per_task.csv (e.g. the lead
benchmark's 100 demos), marked as such in the CSV.

    python scripts/demo_curve.py --spec benchmarks/lead.toml --task push_button \\
        --methods chained_diffuser act3d_planner --counts 10 50 20 --out runs/demo_curve/push_button \\
        --reference 100=results/lead/per_task.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

from harness import results, stats

HARNESS = [sys.executable, "-m", "harness.cli"]


def sweep(spec: str, task: str, methods: list[str], count: int, out: Path, log: Path) -> dict:
    args = ["sweep", spec, "--tasks", task, "--methods", *methods, "--demos", str(count), "--out", str(out), "--json"]
    with open(log, "a") as err:
        err.write(f"\n$ harness {' '.join(args)}\n")
        err.flush()
        t0 = time.time()
        r = subprocess.run(HARNESS + args, stdout=subprocess.PIPE, stderr=err, text=True)
        err.write(f"[demo_curve] exit {r.returncode} after {time.time() - t0:.0f} s\n")
    if r.returncode not in (0, 1) or not r.stdout.strip():
        raise SystemExit(f"harness sweep failed for {count} demos (exit {r.returncode}); see {log}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def outcomes(store: Path, task: str) -> dict[str, dict[int, bool]]:
    """method -> seed -> success (success_once, as the report counts it), default cameras."""
    by_method: dict[str, dict[int, bool]] = {}
    if store.exists():
        for r in results.rows(store):
            if r["task"] == task and r["camera"] == "default":
                by_method.setdefault(r["method"], {})[r["seed"]] = bool(r["success_once"])
    return by_method


def point(count: int, method: str, k: int, n: int, source: str) -> dict:
    lo, hi = stats.wilson_interval(k, n)
    return {"demos": count, "method": method, "k": k, "n": n, "rate": k / n, "lo": lo, "hi": hi, "source": source}


def reference_rows(spec_ref: str, task: str, methods: list[str]) -> list[dict]:
    count, _, path = spec_ref.partition("=")
    if not count.isdigit() or not path:
        raise SystemExit(f"--reference {spec_ref!r}: expected N=PATH (a report's per_task.csv)")
    with open(path) as f:
        return [point(int(count), r["method"], int(r["k"]), int(r["n"]), path) for r in csv.DictReader(f)
                if r["task"] == task and r["method"] in methods and r["camera"] == "default"]


def paired(a: dict[int, bool], b: dict[int, bool]) -> tuple[int, int, float] | None:
    """(episodes only a solved, only b solved, exact McNemar p) over their shared seeds."""
    shared = set(a) & set(b)
    if not shared:
        return None
    a_only, b_only = stats.discordant(a, b, shared)
    return a_only, b_only, stats.mcnemar_exact(a_only, b_only)


def curve_rows(out: Path, task: str, methods: list[str], counts: list[int]) -> list[dict]:
    """Per count and method: k / n, Wilson 95%; paired with the first method at the same count
    (a_only: episodes only the first method solved), and with the same method at the fewest
    demos (fewest_only: episodes only that smaller set's checkpoint solved)."""
    rows = []
    fewest = {}
    for count in sorted(counts):
        store = out / f"d{count}" / "results.sqlite"
        by_method = outcomes(store, task)
        first = by_method.get(methods[0], {})
        for method in methods:
            got = by_method.get(method)
            if not got:
                continue
            row = point(count, method, sum(got.values()), len(got), str(store))
            if method != methods[0] and (p := paired(first, got)):
                row.update(a_only=p[0], b_only=p[1], mcnemar_p=p[2])
            if method in fewest and (p := paired(fewest[method], got)):
                row.update(fewest_only=p[0], this_only=p[1], p_vs_fewest=p[2])
            fewest.setdefault(method, got)
            rows.append(row)
    return rows


def plot(rows: list[dict], task: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, method in enumerate(dict.fromkeys(r["method"] for r in rows)):
        pts = sorted((r["demos"], r["rate"], r["lo"], r["hi"]) for r in rows if r["method"] == method)
        x = [p[0] * (1 + 0.03 * i) for p in pts]  # a small shift so the intervals do not hide each other
        y = [p[1] for p in pts]
        ax.errorbar(x, y, yerr=[[p[1] - p[2] for p in pts], [p[3] - p[1] for p in pts]], marker="o", capsize=3,
                    label=method)
    ax.set_xscale("log")
    ax.set_xticks(sorted({r["demos"] for r in rows}))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("demos per task")
    ax.set_ylabel("closed-loop success (test seeds, Wilson 95%)")
    ax.set_title(f"{task}: success against demos")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--methods", nargs="+", required=True, help="the first is the one the others are paired against")
    ap.add_argument("--counts", nargs="+", type=int, required=True, help="demos per task, swept in this order")
    ap.add_argument("--out", required=True)
    ap.add_argument("--reference", nargs="*", default=[], metavar="N=CSV")
    ap.add_argument("--report-only", action="store_true", help="only write curve.csv and curve.png from what is done")
    args = ap.parse_args()
    if any(c <= 0 for c in args.counts):
        raise SystemExit("--counts: every count must be positive")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    methods = list(dict.fromkeys(args.methods))  # each once, in the order given
    if not args.report_only:
        for count in args.counts:
            summary = sweep(args.spec, args.task, methods, count, out / f"d{count}", out / "curve.log")
            print(f"[demo_curve] {count} demos: {summary['ok']}/{summary['jobs']} jobs ok in {summary['seconds']:.0f} s"
                  + (f"; failed: {', '.join(summary['failed'])}" if summary["failed"] else ""), flush=True)
    rows = curve_rows(out, args.task, methods, args.counts)
    for ref in args.reference:
        rows += reference_rows(ref, args.task, methods)
    rows.sort(key=lambda r: (r["demos"], methods.index(r["method"])))
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["demos", "method", "k", "n", "rate", "lo", "hi", "a_only", "b_only",
                                          "mcnemar_p", "fewest_only", "this_only", "p_vs_fewest", "source"])
        w.writeheader()
        w.writerows(rows)
    if rows:
        plot(rows, args.task, out / "curve.png")
    fewest = min(args.counts)
    for r in rows:
        print(f"{r['demos']:>4} demos  {r['method']:<18} {r['k']}/{r['n']}  ({r['lo']:.0%}-{r['hi']:.0%})"
              + (f"  vs {methods[0]}: {r['a_only']}:{r['b_only']} p={r['mcnemar_p']:.3g}" if "mcnemar_p" in r else "")
              + (f"  vs {fewest} demos: {r['fewest_only']}:{r['this_only']} p={r['p_vs_fewest']:.3g}" if "p_vs_fewest" in r else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
