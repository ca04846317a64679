"""`harness report RESULTS --out DIR`: success tables from the results store, with polars
(EVALUATION.md, "Statistics" and "Tables").

- per task and method: k / n, success rate and its Wilson 95% interval (success_once);
  over training seeds, the mean and standard deviation across seeds, stated as such;
- paired comparisons of two methods on the same episodes: McNemar's exact test and the
  difference of success rates with a 95% interval (Wald, for paired proportions);
- tables shaped like paper Table 1 (group A), Table 2 (group B) and Table 4 (camera
  perturbation: perturbed and unperturbed on the same episodes, and the drop);
- numbers the paper reports for RLBench in their own rows, marked "reported (RLBench)";
- a header: episodes per task, seeds, preset, demos, commit, machine.
Outputs: README.md (the leaderboard), per_task.csv, paired.csv, and PNG plots.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

from harness import results as store
from harness.methods import METHOD_ORDER, in_table_order
from harness.stats import mcnemar_exact, paired_difference, wilson_interval



def per_task(df):
    """One row per (task, method, camera): k, n, rate, Wilson interval, seeds, failures."""
    import polars as pl

    g = (df.group_by(["task", "method", "camera"])
         .agg(pl.col("success_once").sum().alias("k"), pl.len().alias("n"),
              pl.col("train_seed").n_unique().alias("seeds"),
              pl.col("failure_reason").drop_nulls().value_counts().alias("failures"),
              pl.col("wall_s").mean().alias("s_per_episode"),
              pl.col("peak_arm_speed").cast(pl.Float64).max().alias("peak_arm_speed"))
         .sort(["task", "method", "camera"]))
    lo, hi = [], []
    for k, n in zip(g["k"], g["n"]):
        a, b = wilson_interval(int(k), int(n))
        lo.append(a)
        hi.append(b)
    g = g.with_columns((pl.col("k") / pl.col("n")).alias("rate"), pl.Series("lo", lo), pl.Series("hi", hi))
    fails = []
    for f in g["failures"]:
        items = sorted(((d["failure_reason"], d["count"]) for d in f), key=lambda x: -x[1]) if f is not None else []
        fails.append(", ".join(f"{r} x{c}" for r, c in items))
    return g.with_columns(pl.Series("failures", fails))


def seed_spread(df):
    """Mean and standard deviation of the per-seed success rate (learned methods)."""
    import polars as pl

    return (df.filter(pl.col("train_seed").is_not_null())
            .group_by(["task", "method", "camera", "train_seed"]).agg(pl.col("success_once").mean().alias("r"))
            .group_by(["task", "method", "camera"]).agg(pl.col("r").mean().alias("seed_mean"), pl.col("r").std().alias("seed_std"),
                                                        pl.len().alias("n_seeds")))


POOLED = "all tasks (pooled)"  # the task name of the paired rows over every task


def paired(df):
    """McNemar comparisons of every pair of methods on the same episodes (same task,
    camera, variation, episode index, seed and training seed where both have one), per
    task and pooled over tasks (task POOLED): with few episodes per task, only the pooled
    rows can tell methods apart."""
    import polars as pl

    key = ["task", "camera", "variation", "episode_index", "seed"]
    rows = []
    methods = in_table_order(df["method"])
    for a, b in itertools.combinations(methods, 2):
        da = df.filter(pl.col("method") == a).select(key + ["train_seed", pl.col("success_once").alias("sa")])
        db = df.filter(pl.col("method") == b).select(key + ["train_seed", pl.col("success_once").alias("sb")])
        # an expert row has no training seed: pair it with every seed of the other method
        on = key + (["train_seed"] if da["train_seed"].null_count() == 0 and db["train_seed"].null_count() == 0 else [])
        j = da.join(db, on=on, how="inner")
        # per task, and pooled over every task both methods ran (per camera setting)
        pooled = [((POOLED, camera), part) for (camera,), part in j.group_by(["camera"])]
        for (task, camera), part in list(j.group_by(["task", "camera"])) + pooled:
            n = part.height
            bb = int(((part["sa"] == 1) & (part["sb"] == 0)).sum())
            cc = int(((part["sa"] == 0) & (part["sb"] == 1)).sum())
            d, lo, hi = paired_difference(bb, cc, n)
            rows.append({"task": task, "camera": camera, "method_a": a, "method_b": b, "n": n,
                         "a_only": bb, "b_only": cc, "difference": d, "diff_lo": lo, "diff_hi": hi, "mcnemar_p": mcnemar_exact(bb, cc)})
    return pl.DataFrame(rows) if rows else pl.DataFrame(schema={"task": pl.Utf8})


def pooled_first(pr, by: list[str]):
    """Paired rows sorted by `by`, the rows pooled over tasks leading."""
    import polars as pl

    return pr.with_columns((pl.col("task") != POOLED).alias("_per_task")).sort(["_per_task"] + by)


def _cell(k, n, lo, hi) -> str:
    return f"{100 * k / n:.0f}% ({k}/{n}) [{100 * lo:.0f}, {100 * hi:.0f}]"


def group_table(pt, tasks: list[str], camera: str, reported: dict, methods: list[str] | None = None,
                header: str = "method") -> list[str]:
    """A Markdown table: methods (or ablation arms) as rows, tasks as columns, plus the
    pooled mean."""
    import polars as pl

    part = pt.filter(pl.col("camera") == camera)
    tasks = [t for t in tasks if t in set(part["task"])]
    if not tasks:
        return []
    methods = [m for m in methods if m in set(part["method"])] if methods else in_table_order(part["method"])
    lines = [f"| {header} | " + " | ".join(tasks) + " | mean (pooled) |", "| --- |" + " --- |" * (len(tasks) + 1)]
    for m in methods:
        cells, kk, nn = [], 0, 0
        for t in tasks:
            r = part.filter((pl.col("method") == m) & (pl.col("task") == t))
            if r.height == 0:
                cells.append("-")
                continue
            k, n = int(r["k"][0]), int(r["n"][0])
            kk, nn = kk + k, nn + n
            cells.append(_cell(k, n, r["lo"][0], r["hi"][0]))
        lo, hi = wilson_interval(kk, nn) if nn else (0, 1)
        lines.append(f"| {m} (measured) | " + " | ".join(cells) + f" | {_cell(kk, nn, lo, hi) if nn else '-'} |")
    for name, values in reported.items():
        cells = [f"{values[t]:.0f}%" if values.get(t) is not None else "-" for t in tasks]
        lines.append(f"| {name} — reported (RLBench) | " + " | ".join(cells) + " | - |")
    return lines


def camera_table(df, tasks: list[str]) -> list[str]:
    """Table 4: perturbed vs unperturbed on the same episodes, and the drop."""
    import polars as pl

    key = ["task", "method", "checkpoint_hash", "variation", "episode_index", "seed"]
    d = df.filter(pl.col("camera") == "default").select(key + [pl.col("success_once").alias("s0")])
    p = df.filter(pl.col("camera") == "perturbed").select(key + [pl.col("success_once").alias("s1")])
    j = d.join(p, on=key, how="inner").filter(pl.col("task").is_in(tasks))
    if j.height == 0:
        return []
    lines = ["| task | method | unperturbed | perturbed | drop (points) | McNemar p |", "| --- | --- | --- | --- | --- | --- |"]
    for (task, method), part in sorted(j.group_by(["task", "method"]), key=lambda x: (x[0][0], METHOD_ORDER.index(x[0][1]) if x[0][1] in METHOD_ORDER else 99)):
        n = part.height
        k0, k1 = int(part["s0"].sum()), int(part["s1"].sum())
        b = int(((part["s0"] == 1) & (part["s1"] == 0)).sum())
        c = int(((part["s0"] == 0) & (part["s1"] == 1)).sum())
        d_, lo, hi = paired_difference(b, c, n)
        l0, h0 = wilson_interval(k0, n)
        l1, h1 = wilson_interval(k1, n)
        lines.append(f"| {task} | {method} | {_cell(k0, n, l0, h0)} | {_cell(k1, n, l1, h1)} | "
                     f"{100 * d_:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] | {mcnemar_exact(b, c):.3f} |")
    return lines


def plots(pt, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import polars as pl

    written = []
    for camera in sorted(set(pt["camera"])):
        part = pt.filter(pl.col("camera") == camera)
        tasks = sorted(set(part["task"]))
        methods = in_table_order(part["method"])
        fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(tasks) * max(1, len(methods)) / 2), 4))
        width = 0.8 / max(1, len(methods))
        for i, m in enumerate(methods):
            xs, ys, lo, hi = [], [], [], []
            for j, t in enumerate(tasks):
                r = part.filter((pl.col("method") == m) & (pl.col("task") == t))
                if r.height:
                    xs.append(j + i * width)
                    ys.append(100 * r["rate"][0])
                    lo.append(100 * (r["rate"][0] - r["lo"][0]))
                    hi.append(100 * (r["hi"][0] - r["rate"][0]))
            ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=m)
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(tasks))])
        ax.set_xticklabels(tasks, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("success (%) with Wilson 95%")
        ax.set_ylim(0, 105)
        ax.legend(fontsize=7)
        ax.set_title(f"success per task ({camera} cameras)")
        fig.tight_layout()
        path = out / f"success_{camera}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(str(path))
    if {"default", "perturbed"} <= set(pt["camera"]):
        fig, ax = plt.subplots(figsize=(5, 4))
        for m in in_table_order(pt["method"]):
            ys = []
            for camera in ("default", "perturbed"):
                r = pt.filter((pl.col("method") == m) & (pl.col("camera") == camera))
                ys.append(100 * r["k"].sum() / max(1, r["n"].sum()))
            ax.plot([0, 1], ys, marker="o", label=m)
        ax.set_xticks([0, 1])
        ax.set_xticklabels(["unperturbed", "shoulder cameras turned 20-30 deg"])
        ax.set_ylabel("pooled success (%)")
        ax.set_ylim(0, 105)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / "success_vs_camera_perturbation.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(str(path))
    return written


def failures_table(pt, label: str, cameras: bool) -> list[str]:
    """Failure reasons, seconds per episode and the peak arm joint speed (the fastest of any
    episode, as a fraction of the joint's URDF limit; measured, not enforced) of every (task,
    method or arm[, camera])."""
    cam = " camera |" if cameras else ""
    lines = ["## Failures and time per task", "", f"| task | {label} |{cam} failures | s / episode | peak arm speed / limit |",
             "| --- | --- |" + (" --- |" if cameras else "") + " --- | --- | --- |"]

    def num(v, fmt):
        return "-" if v is None else format(v, fmt)

    for r in pt.iter_rows(named=True):
        lines.append(f"| {r['task']} | {r['method']} |" + (f" {r['camera']} |" if cameras else "")
                     + f" {r['failures'] or '-'} | {num(r['s_per_episode'], '.1f')} | {num(r['peak_arm_speed'], '.2f')} |")
    return lines + [""]


def command_lines(command: str | None, wall: str | None) -> list[str]:
    if command:
        return [f"- command: `{command}`" + (f" (wall time {wall})" if wall else "")]
    return [f"- wall time: {wall}"] if wall else []


def checkpoint_commits(df, results_path: str | None) -> dict[str, list[str]]:
    """The commit each evaluated checkpoint was trained at (its config.json), as
    {commit: ["task method", ...]}. A checkpoint path is tried as stored (relative to where
    the sweep ran) and then below the results store's folder, for a report made elsewhere."""
    out: dict[str, list[str]] = {}
    rows = df.filter(df["checkpoint"].is_not_null()).unique(["task", "method", "checkpoint"]).sort(["task", "method"])
    for r in rows.iter_rows(named=True):
        ckpt = Path(r["checkpoint"])
        candidates = [ckpt]
        if results_path and "checkpoints" in ckpt.parts:
            candidates.append(Path(results_path).parent / Path(*ckpt.parts[ckpt.parts.index("checkpoints"):]))
        for c in candidates:
            try:
                commit = json.loads((c / "config.json").read_text()).get("commit") or "unknown"
            except (OSError, ValueError):
                continue
            out.setdefault(commit, []).append(f"{r['task']} {r['method']}")
            break
    return out


def _provenance(df, results_path: str | None = None) -> list[str]:
    commits = sorted(x for x in set(df["commit_id"].drop_nulls().to_list()))
    machines = sorted(x for x in set(df["machine"].drop_nulls().to_list()))
    lines = [f"- commit: {', '.join(commits) or '-'} (evaluation); machine: {'; '.join(machines) or '-'}"]
    trained = checkpoint_commits(df, results_path)
    if trained:
        by_count = sorted(trained.items(), key=lambda kv: -len(kv[1]))
        parts = [f"{by_count[0][0]} ({len(by_count[0][1])} checkpoints)"]
        parts += [f"{c} ({len(names)}: {', '.join(names)})" for c, names in by_count[1:]]
        lines.append(f"- checkpoints trained at: {'; '.join(parts)}")
    return lines


def build_ablation(df, meta: dict, out: Path, title: str, command: str | None = None, wall: str | None = None,
                   results_path: str | None = None) -> dict:
    """An ablation store (harness sweep of an ablation spec): one table with the arms as
    rows, and each arm paired with the default arm on the same episodes."""
    import polars as pl

    pt = per_task(df)
    pr = paired(df)
    pt.write_csv(out / "per_task.csv")
    tasks = sorted(set(df["task"]))
    default = meta["default_arm"]
    kind = ("an inference setting: one trained checkpoint per task, evaluated at each value" if meta["kind"] == "inference"
            else "a training setting: the default arm is the base benchmark's checkpoint, every other value trains its own")
    lines = [f"# {title}", "",
             f"- factor: `{meta['factor']}` of {meta['method']} ({kind}); values: "
             + ", ".join(f"`{json.dumps(v)}`" + (" (default)" if v == meta["default"] else "") for v in meta["values"]),
             f"- base benchmark: {meta['base']} (its demos and checkpoints); cameras: {meta['camera']}",
             f"- episodes per task and arm: {', '.join(map(str, sorted(set(pt['n'].to_list()))))} (paired: the same episode keys)",
             ] + _provenance(df, results_path)
    lines += command_lines(command, wall)
    lines += ["", "## Success per arm", "", *group_table(pt, tasks, meta["camera"], {}, methods=meta["arms"], header="arm"), ""]
    if pr.height:
        vs = pr.filter((pl.col("method_a") == default) | (pl.col("method_b") == default))
        lines += [f"## Each arm against the default ({default}; McNemar exact test, difference arm - default with a 95% interval)", "",
                  "| task | arm | n | arm only | default only | arm - default (points) | p |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in pooled_first(vs, ["task", "method_a", "method_b"]).iter_rows(named=True):
            flip = r["method_a"] == default  # report as arm - default
            arm = r["method_b"] if flip else r["method_a"]
            a_only, d_only = (r["b_only"], r["a_only"]) if flip else (r["a_only"], r["b_only"])
            d, lo, hi = (-r["difference"], -r["diff_hi"], -r["diff_lo"]) if flip else (r["difference"], r["diff_lo"], r["diff_hi"])
            lines.append(f"| {r['task']} | {arm} | {r['n']} | {a_only} | {d_only} | {100 * d:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] | {r['mcnemar_p']:.3f} |")
        lines.append("")
    lines += failures_table(pt, "arm", cameras=False)
    (out / "README.md").write_text("\n".join(lines))
    return {"out": str(out / "README.md"), "rows": df.height, "tasks": tasks, "methods": meta["arms"], "plots": [],
            "csv": [str(out / "per_task.csv")]}


def demos_note(results_path: str, tasks: list[str], requested: str | None) -> str:
    """Demos per task as recorded in the sweep's folder (out/demos/TASK beside the results
    store), naming the tasks that got fewer than requested; the requested number alone when
    that folder is not there."""
    folder = Path(results_path).parent / "demos"
    counts = {t: len(list((folder / t).glob("*.mcap"))) for t in tasks if (folder / t).is_dir()}
    if not counts:
        return requested or "see the sweep spec"
    usual = max(set(counts.values()), key=list(counts.values()).count)
    fewer = ", ".join(f"{t} {n}" for t, n in sorted(counts.items()) if n != usual)
    note = f"{usual}" + (f", except {fewer}" if fewer else "")
    if fewer or (requested and str(usual) != str(requested)):
        note += f" (requested {requested or '?'}; a seed whose expert fails is skipped, not replaced)"
    return note


def build(results_path: str, out_dir: str, title: str, label: str | None = None, demos: str | None = None,
          command: str | None = None, wall: str | None = None) -> dict:
    import polars as pl

    from harness.paper_numbers import REPORTED
    from tasks import registry

    df = store.read(results_path)
    if df.height == 0:
        raise ValueError(f"{results_path}: no episodes stored; run harness eval or harness sweep first")
    twice = (df.group_by(["task", "method", "camera", "variation", "episode_index", "seed", "train_seed"])
             .agg(pl.col("checkpoint_hash").unique().sort().alias("hashes")).filter(pl.col("hashes").list.len() > 1))
    if twice.height:  # e.g. a cell evaluated again after its checkpoint was retrained: its episodes would count twice
        r = twice.sort(["task", "method", "seed"]).row(0, named=True)
        raise ValueError(
            f"{results_path}: {twice.height} episodes are stored under more than one checkpoint of the same method "
            f"(first: {r['task']} {r['method']} seed {r['seed']}, checkpoints {', '.join(r['hashes'])}); a cell is one "
            "checkpoint's episodes: keep one checkpoint's rows (export the other's with `harness results export "
            "STORE CSV --tasks T --methods M` if wanted, then `sqlite3 STORE \"delete from episodes where "
            "checkpoint_hash = 'HASH'\"`) and report again")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = Path(results_path).with_name("ablation.json")
    if wall is None:
        from harness.sweep_log import format_wall, wall_time

        w = wall_time(Path(results_path).parent)
        wall = format_wall(w) if w else None
    if meta_path.exists():
        return build_ablation(df, json.loads(meta_path.read_text()), out, title, command, wall, results_path)
    pt = per_task(df)
    pr = paired(df)
    spread = seed_spread(df)
    pt.write_csv(out / "per_task.csv")
    if pr.height:
        pr.write_csv(out / "paired.csv")
    groups = {"A": [], "B": []}
    for t in sorted(set(df["task"])):
        try:
            groups[registry.task_class(t).GROUP].append(t)
        except Exception:  # noqa: BLE001 - a task no longer in the suite still gets reported
            groups.setdefault("?", []).append(t)
    episodes = sorted(set(pt["n"].to_list()))
    learned_tasks = sorted(set(df.filter(pl.col("method") != "expert")["task"]))
    seeds = sorted(x for x in set(df["train_seed"].drop_nulls().to_list()))
    presets = sorted(x for x in set(df["preset"].drop_nulls().to_list()))
    lines = [f"# {title}", ""]
    if label:
        lines += [f"**{label}**", ""]
    lines += [
        f"- episodes per task and method: {', '.join(map(str, episodes))} (paired: every method sees the same episode keys;"
        f" test seeds from {registry.TEST_SEED_START})",
        f"- training seeds: {', '.join(map(str, seeds)) or '-'}; preset: {', '.join(presets) or '-'}; demos per task: {demos_note(results_path, learned_tasks, demos)}",
        *_provenance(df, results_path),
        "- success = the task's test held at some control step (success_once, as RLBench); cells: rate (k/n) [Wilson 95% interval];"
        " the checkpoint evaluated is the last one of training",
    ]
    lines += command_lines(command, wall)
    lines.append("")
    for group, name, paper in (("A", "Table 1: the Hiveformer ten tasks (group A)", "table1"),
                               ("B", "Table 2: tasks that need continuous interaction (group B)", "table2")):
        t = group_table(pt, groups.get(group, []), "default", REPORTED.get(paper, {}))
        if t:
            lines += [f"## {name}", ""] + t + [""]
    t4 = camera_table(df, groups.get("A", []) + groups.get("B", []))
    if t4:
        lines += ["## Table 4: camera perturbation (shoulder cameras turned 20-30 deg, same episodes)", ""] + t4 + [""]
    if pr.height:
        lines += ["## Paired comparisons (McNemar exact test; difference a - b with a 95% interval)", "",
                  "| task | camera | a | b | n | a only | b only | a - b (points) | p |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in pooled_first(pr, ["task", "camera", "method_a", "method_b"]).iter_rows(named=True):
            lines.append(f"| {r['task']} | {r['camera']} | {r['method_a']} | {r['method_b']} | {r['n']} | {r['a_only']} | {r['b_only']} | "
                         f"{100 * r['difference']:.0f} [{100 * r['diff_lo']:.0f}, {100 * r['diff_hi']:.0f}] | {r['mcnemar_p']:.3f} |")
        lines.append("")
    multi = spread.filter(pl.col("n_seeds") > 1)
    if multi.height:
        lines += ["## Across training seeds (mean and standard deviation of the per-seed success rate)", "",
                  "| task | method | camera | seeds | mean | std |", "| --- | --- | --- | --- | --- | --- |"]
        for r in multi.sort(["task", "method", "camera"]).iter_rows(named=True):
            lines.append(f"| {r['task']} | {r['method']} | {r['camera']} | {r['n_seeds']} | {100 * r['seed_mean']:.1f}% | {100 * r['seed_std']:.1f} |")
        lines.append("")
    lines += failures_table(pt, "method", cameras=True)
    pngs = plots(pt, out)
    if pngs:
        lines += ["## Plots", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in pngs] + [""]
    lines += ["Reported rows come from harness/paper_numbers.py, which names its source (the paper's Table 2 as shown on "
              "the ChainedDiffuser project page: all four methods on the ten group B tasks); Tables 1 and 4 are not on record "
              "per task. They were measured in RLBench/CoppeliaSim with 100 demos, not in this harness.", ""]
    (out / "README.md").write_text("\n".join(lines))
    return {"out": str(out / "README.md"), "rows": df.height, "tasks": sorted(set(df["task"])), "methods": sorted(set(df["method"])),
            "plots": pngs, "csv": [str(out / "per_task.csv")] + ([str(out / "paired.csv")] if pr.height else [])}


def main(args) -> int:
    try:
        summary = build(args.results, args.out, args.title, args.label, args.demos, args.command_line, args.wall)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary) if args.json else f"wrote {summary['out']} ({summary['rows']} episodes)")
    return 0
