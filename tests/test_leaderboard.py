"""`harness leaderboard`: stores of different runs merged, duplicates refused, methods ranked
per task on their shared episodes only, Markdown + a static HTML page written."""

import csv
import json
import subprocess
import sys

import pytest

from harness import results as store
from harness.leaderboard import LeaderboardError, build, merge, rank


def _rows(db, task, method, checkpoint, seeds, successes, commit="c0", machine="m0", preset="cpu"):
    for i, seed in enumerate(seeds):
        ok = seed in successes
        store.append(db, {"task": task, "method": method, "checkpoint_hash": checkpoint, "camera": "default",
                          "variation": 0, "episode_index": i, "seed": seed, "preset": preset, "train_seed": 0,
                          "success_once": ok, "success_at_end": ok, "failure_reason": None if ok else "timeout",
                          "macro_steps": 3, "control_steps": 100, "commit_id": commit, "machine": machine})


def _two_runs(tmp_path):
    a, b = tmp_path / "cpu" / "results.sqlite", tmp_path / "smoke" / "results.sqlite"
    seeds = list(range(1000000, 1000010))
    _rows(a, "push_button", "chained_diffuser", "cd1", seeds, set(seeds[:8]))
    _rows(a, "push_button", "act3d_planner", "a1", seeds, set(seeds[:2]))
    # the other run evaluated only the first 6 of those episodes, and one more of its own
    _rows(b, "push_button", "chained_diffuser", "cd2", seeds[:6] + [1000050], set(seeds[:6]), commit="c1", machine="m1",
          preset="smoke")
    # a task only one run has, with an entry that shares no episode with the others
    _rows(b, "open_fridge", "act3d_planner", "a2", seeds[:4], {seeds[0]}, commit="c1", machine="m1", preset="smoke")
    _rows(b, "open_fridge", "expert", "expert", [2000000, 2000001], {2000000, 2000001}, commit="c1", machine="m1",
          preset="smoke")
    return a, b


def test_ranks_on_shared_episodes_with_mcnemar_against_the_top(tmp_path):
    a, b = _two_runs(tmp_path)
    rows = merge([a, b])
    assert len(rows) == 10 + 10 + 7 + 4 + 2 and {r["store"] for r in rows} == {"cpu", "smoke"}
    ranking = rank(rows)
    push = [r for r in ranking if r["task"] == "push_button"]
    # the shared set: the 6 episodes all three entries ran (the smoke run's seed 1000050 is left out)
    assert [r["n"] for r in push] == [6, 6, 6]
    by = {(r["store"], r["method"]): r for r in push}
    assert by[("cpu", "chained_diffuser")]["k"] == 6 and by[("smoke", "chained_diffuser")]["k"] == 6
    assert by[("cpu", "act3d_planner")]["k"] == 2 and by[("cpu", "act3d_planner")]["rank"] == 3
    assert {by[("cpu", "chained_diffuser")]["rank"], by[("smoke", "chained_diffuser")]["rank"]} == {1}
    top = push[0]
    assert top["vs_top_p"] is None
    planner = by[("cpu", "act3d_planner")]
    assert (planner["vs_top_b"], planner["vs_top_c"]) == (4, 0) and planner["vs_top_p"] == pytest.approx(0.125)
    fridge = {r["method"]: r for r in ranking if r["task"] == "open_fridge"}
    assert fridge["act3d_planner"]["rank"] == 1 and fridge["act3d_planner"]["n"] == 4
    assert fridge["expert"]["rank"] is None and (fridge["expert"]["k"], fridge["expert"]["n"]) == (2, 2)  # unpaired


def test_writes_markdown_html_csv_and_plots(tmp_path):
    a, b = _two_runs(tmp_path)
    out = tmp_path / "board"
    r = subprocess.run([sys.executable, "-m", "harness.cli", "leaderboard", str(a), str(b), "--out", str(out), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["episode_rows"] == 33 and s["tasks"] == ["open_fridge", "push_button"]
    readme = (out / "README.md").read_text()
    assert "## push_button (default cameras)" in readme and "4 : 0, p = 0.125" in readme and "unpaired" in readme
    assert "commits c0" in readme and "m1" in readme
    page = (out / "index.html").read_text()
    assert page.count("<table>") == 2 and "<script" not in page and 'src="plots/push_button_default.png"' in page
    for p in s["plots"]:
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    with open(out / "episodes.csv") as f:
        merged = list(csv.DictReader(f))
    assert len(merged) == 33 and {m["store"] for m in merged} == {"cpu", "smoke"}


def test_refuses_duplicates_missing_stores_and_other_files(tmp_path):
    a, b = _two_runs(tmp_path)
    copy = tmp_path / "copy" / "results.sqlite"
    store.merge(copy, [a])
    with pytest.raises(LeaderboardError, match="in both .*cpu.* and .*copy"):
        merge([a, copy])
    with pytest.raises(LeaderboardError, match="named twice"):
        merge([a, a])
    with pytest.raises(LeaderboardError, match="no such results store"):
        merge([a, tmp_path / "nope.sqlite"])
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 10)
    r = subprocess.run([sys.executable, "-m", "harness.cli", "leaderboard", str(junk), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not a results store" in r.stderr and "Traceback" not in r.stderr, r.stderr
    empty = tmp_path / "empty" / "results.sqlite"
    store.connect(empty).close()
    with pytest.raises(LeaderboardError, match="no episode rows"):
        build([empty], tmp_path / "o2", "t")
