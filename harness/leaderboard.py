"""`harness leaderboard STORE... --out DIR`: one ranking across results stores written by
different runs, machines and commits.

- **Merge.** Every row of every store is read; an episode row (the store's key: episode,
  method, checkpoint, camera setting) found in two stores is refused with both named, so
  no episode counts twice. Each row keeps its provenance: the store it came from (its
  label), beside the commit and machine the row already carries.
- **Entries.** One entry is one method of one run: (store, method label, preset, training
  seed). Rows of an ablation arm or an inference setting ("chained_diffuser
  diffuser.blend_ends=true") are entries of their own.
- **Paired ranking.** Per task and camera setting, entries are ranked only on the episodes
  they all ran (task, variation, episode index, seed: the same initial state): starting
  from the entry with the most episodes, each further entry (most episodes first) joins
  when the shared set stays non-empty; an entry that shares no episode with those is
  listed apart, unranked, with its own k / n. Rank 1 has the most successes on the shared
  set (ties share a rank); each ranked entry gets its Wilson 95% interval and McNemar's
  exact test against the top one on the same episodes.

Writes DIR/README.md, DIR/index.html (a static page, no scripts; the per-task plots as PNG
files beside it in DIR/plots/), DIR/ranking.csv and DIR/episodes.csv (every merged row with
its store).
"""

from __future__ import annotations

import csv
import dataclasses
import html
import json
import sys
from pathlib import Path

from harness import results as store
from harness.methods import METHOD_ORDER
from harness.stats import discordant, mcnemar_exact
from harness.stats import wilson_interval

EPISODE = ("variation", "episode_index", "seed")  # within a task and camera setting: the same initial state


class LeaderboardError(Exception):
    pass


@dataclasses.dataclass(frozen=True, order=True)
class Entry:
    store: str
    method: str
    preset: str
    train_seed: int | None


def store_labels(paths: list[Path]) -> list[str]:
    """A short, unique label per store: its folder's name where that is unique, else the
    path as given."""
    names = [p.parent.name or str(p) for p in paths]
    return [n if names.count(n) == 1 else str(p) for n, p in zip(names, paths)]


def merge(paths: list[Path]) -> list[dict]:
    """Every row of the stores, each with its store's label under "store"; a key in two
    stores raises LeaderboardError naming both."""
    if len(set(map(str, paths))) != len(paths):
        raise LeaderboardError("a store is named twice")
    seen: dict[tuple, str] = {}
    merged = []
    for path, label in zip(paths, store_labels(paths)):
        if not path.is_file():
            raise LeaderboardError(f"{path}: no such results store (harness eval and harness sweep write results.sqlite)")
        try:
            rows = store.rows(path)
        except Exception as e:  # sqlite3.DatabaseError: not a database, or another schema
            raise LeaderboardError(f"{path}: not a results store ({e})") from None
        for row in rows:
            key = tuple(row[k] for k in store.KEY)
            if key in seen:
                raise LeaderboardError(f"episode {dict(zip(store.KEY, key))} is in both {seen[key]} and {path}: "
                                       "the same rows merged twice? give each run's store once")
            seen[key] = str(path)
            merged.append({**row, "store": label})
    return merged


def _method_rank(method: str) -> int:
    base = method.split(" ", 1)[0]
    return METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER)


def rank(rows: list[dict]) -> list[dict]:
    """The ranking rows: per (task, camera), each entry's place on the shared episodes."""
    cells: dict[tuple, dict[Entry, dict[tuple, bool]]] = {}
    for r in rows:
        entry = Entry(r["store"], r["method"], r.get("preset") or "", r.get("train_seed"))
        cells.setdefault((r["task"], r["camera"]), {}).setdefault(entry, {})[tuple(r[k] for k in EPISODE)] = bool(r["success_once"])
    out = []
    for (task, camera), entries in sorted(cells.items()):
        order = sorted(entries, key=lambda e: (-len(entries[e]), _method_rank(e.method), e))
        shared = set(entries[order[0]])
        ranked = [order[0]]
        for e in order[1:]:
            if shared & set(entries[e]):
                shared &= set(entries[e])
                ranked.append(e)
        episodes = sorted(shared)
        k = {e: sum(entries[e][ep] for ep in episodes) for e in ranked}
        ranked.sort(key=lambda e: (-k[e], _method_rank(e.method), e))
        top = ranked[0]
        for e in ranked:
            b, c = discordant(entries[top], entries[e], episodes)
            lo, hi = wilson_interval(k[e], len(episodes))
            out.append({"task": task, "camera": camera, "rank": 1 + sum(k[o] > k[e] for o in ranked),
                        "method": e.method, "preset": e.preset, "train_seed": e.train_seed, "store": e.store,
                        "k": k[e], "n": len(episodes), "rate": k[e] / len(episodes), "lo": lo, "hi": hi,
                        "vs_top_b": b, "vs_top_c": c, "vs_top_p": None if e == top else mcnemar_exact(b, c),
                        "commits": ",".join(sorted({r["commit_id"] or "?" for r in rows if r["store"] == e.store
                                                    and r["method"] == e.method and r["task"] == task}))})
        for e in order:
            if e not in ranked:
                n = len(entries[e])
                kk = sum(entries[e].values())
                lo, hi = wilson_interval(kk, n)
                out.append({"task": task, "camera": camera, "rank": None, "method": e.method, "preset": e.preset,
                            "train_seed": e.train_seed, "store": e.store, "k": kk, "n": n, "rate": kk / n, "lo": lo,
                            "hi": hi, "vs_top_b": None, "vs_top_c": None, "vs_top_p": None, "commits": ""})
    return out


def _fmt_p(p) -> str:
    return "" if p is None else f"{p:.3g}"


def _row_cells(r: dict) -> list[str]:
    vs = "top" if r["rank"] == 1 and r["vs_top_p"] is None else (
        "" if r["rank"] is None else f"{r['vs_top_b']} : {r['vs_top_c']}, p = {_fmt_p(r['vs_top_p'])}")
    return ["unpaired" if r["rank"] is None else str(r["rank"]), r["method"], r["preset"],
            "" if r["train_seed"] is None else str(r["train_seed"]), r["store"],
            f"{r['k']} / {r['n']}", f"{100 * r['rate']:.0f}% ({100 * r['lo']:.0f}-{100 * r['hi']:.0f})", vs]


HEADER = ["rank", "method", "preset", "train seed", "store", "successes", "rate (Wilson 95%)",
          "against rank 1 (discordant, McNemar)"]


def plot(part: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    part = [r for r in part if r["rank"] is not None]
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(part) + 1.2))
    ys = list(range(len(part)))[::-1]
    rates = [100 * r["rate"] for r in part]
    err = [[100 * (r["rate"] - r["lo"]) for r in part], [100 * (r["hi"] - r["rate"]) for r in part]]
    ax.barh(ys, rates, xerr=err, capsize=3, color="#4c72b0")
    ax.set_yticks(ys)
    ax.set_yticklabels([f"{r['method']} ({r['store']})" for r in part], fontsize=8)
    ax.set_xlim(0, 105)
    ax.set_xlabel(f"success (%) on the {part[0]['n'] if part else 0} shared episodes, Wilson 95%")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build(paths: list[Path], out: Path, title: str) -> dict:
    rows = merge(paths)
    if not rows:
        raise LeaderboardError("the stores hold no episode rows")
    ranking = rank(rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "plots").mkdir(exist_ok=True)
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["store", *store.COLUMNS])
        w.writeheader()
        w.writerows(rows)
    with open(out / "ranking.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ranking[0]))
        w.writeheader()
        w.writerows(ranking)
    labels = store_labels(paths)
    sources = []
    for p, label in zip(paths, labels):
        mine = [r for r in rows if r["store"] == label]
        sources.append({"store": label, "path": str(p), "rows": len(mine),
                        "commits": sorted({r["commit_id"] or "?" for r in mine}),
                        "machines": sorted({r["machine"] or "?" for r in mine})})
    md = [f"# {title}", "", "Merged from these results stores (each row keeps its store: episodes.csv):", ""]
    md += [f"- `{s['store']}`: {s['path']}, {s['rows']} episode rows, commits {', '.join(s['commits'])}; "
           f"machines: {'; '.join(s['machines'])}" for s in sources]
    md += ["", "Per task, entries are ranked on the episodes they all ran (paired), with McNemar's exact test "
           "against rank 1 on those episodes; an entry that shares none is listed as unpaired.", ""]
    page = [f"<h1>{html.escape(title)}</h1>", "<p>Merged from:</p><ul>"]
    page += [f"<li><code>{html.escape(s['store'])}</code>: {html.escape(s['path'])}, {s['rows']} episode rows, "
             f"commits {html.escape(', '.join(s['commits']))}</li>" for s in sources]
    page += ["</ul>", "<p>Per task, entries are ranked on the episodes they all ran (paired), with McNemar's exact "
                      "test against rank 1; an entry that shares none is listed as unpaired.</p>"]
    plots = []
    for task, camera in sorted({(r["task"], r["camera"]) for r in ranking}):
        part = [r for r in ranking if (r["task"], r["camera"]) == (task, camera)]
        heading = f"{task} ({camera} cameras)"
        png = out / "plots" / f"{task}_{camera}.png"
        plot(part, png, heading)
        plots.append(str(png))
        md += [f"## {heading}", "", f"![{heading}](plots/{png.name})", "", "| " + " | ".join(HEADER) + " |",
               "|" + " --- |" * len(HEADER)]
        md += ["| " + " | ".join(_row_cells(r)) + " |" for r in part]
        md.append("")
        page += [f"<h2>{html.escape(heading)}</h2>", f'<img src="plots/{html.escape(png.name)}" alt="{html.escape(heading)}">',
                 "<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in HEADER) + "</tr>"]
        page += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in _row_cells(r)) + "</tr>" for r in part]
        page.append("</table>")
    (out / "README.md").write_text("\n".join(md))
    style = ("body{font-family:sans-serif;max-width:60em;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:0.5em 0 2em}td,th{border:1px solid #bbb;padding:0.2em 0.6em;"
             "font-size:0.9em}th{background:#eee}img{max-width:100%}")
    (out / "index.html").write_text("<!doctype html><html><head><meta charset=\"utf-8\"><title>" + html.escape(title)
                                    + f"</title><style>{style}</style></head><body>\n" + "\n".join(page)
                                    + "\n</body></html>\n")
    return {"out": str(out), "stores": sources, "episode_rows": len(rows), "ranking_rows": len(ranking),
            "tasks": sorted({r["task"] for r in ranking}), "plots": plots,
            "files": [str(out / n) for n in ("README.md", "index.html", "ranking.csv", "episodes.csv")]}


def main(args) -> int:
    try:
        summary = build([Path(p) for p in args.stores], Path(args.out), args.title)
    except LeaderboardError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"leaderboard of {len(summary['stores'])} stores ({summary['episode_rows']} episode rows, "
              f"{len(summary['tasks'])} tasks) -> {summary['out']}/README.md, index.html")
    return 0
