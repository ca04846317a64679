"""scripts/demo_curve.py's table: per demo count and method, successes with Wilson intervals,
paired with the first method at the same count and with the same method at the fewest demos
(the counts share their test seeds); a reference row read from a report's per_task.csv."""

import importlib.util
from pathlib import Path

import pytest

from harness import results as store
from harness import stats

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("demo_curve", ROOT / "scripts" / "demo_curve.py")
demo_curve = importlib.util.module_from_spec(spec)
spec.loader.exec_module(demo_curve)

SEEDS = list(range(1000000, 1000010))


def _episodes(db, method, solved, camera="default"):
    for i, seed in enumerate(SEEDS):
        ok = seed in solved
        store.append(db, {"task": "push_button", "method": method, "checkpoint_hash": method[:4], "camera": camera,
                          "variation": 0, "episode_index": i, "seed": seed, "success_once": ok, "success_at_end": ok,
                          "macro_steps": 3, "control_steps": 100})


def test_the_curve_pairs_methods_at_a_count_and_counts_of_a_method(tmp_path):
    d10, d50 = tmp_path / "d10" / "results.sqlite", tmp_path / "d50" / "results.sqlite"
    _episodes(d10, "chained_diffuser", set(SEEDS[:4]))
    _episodes(d10, "act3d_planner", set(SEEDS[1:6]))
    _episodes(d10, "act3d_planner", set(), camera="perturbed")  # not the default cameras: not counted
    _episodes(d50, "chained_diffuser", set(SEEDS[:9]))
    _episodes(d50, "act3d_planner", set(SEEDS[2:]))
    rows = {(r["demos"], r["method"]): r for r in
            demo_curve.curve_rows(tmp_path, "push_button", ["chained_diffuser", "act3d_planner"], [50, 10, 20])}
    assert set(rows) == {(10, "chained_diffuser"), (10, "act3d_planner"), (50, "chained_diffuser"), (50, "act3d_planner")}
    r = rows[(10, "act3d_planner")]
    assert (r["k"], r["n"]) == (5, 10) and (r["lo"], r["hi"]) == pytest.approx(stats.wilson_interval(5, 10))
    # seed 0 only chained_diffuser, seeds 4-5 only act3d_planner
    assert (r["a_only"], r["b_only"], r["mcnemar_p"]) == (1, 2, stats.mcnemar_exact(1, 2))
    assert "p_vs_fewest" not in r and "a_only" not in rows[(10, "chained_diffuser")]
    r = rows[(50, "act3d_planner")]
    # against its own 10-demo checkpoint: seed 1 solved only there, seeds 6-9 only here
    assert (r["fewest_only"], r["this_only"], r["p_vs_fewest"]) == (1, 4, stats.mcnemar_exact(1, 4))
    assert rows[(50, "chained_diffuser")]["this_only"] == 5


def test_a_reference_point_comes_from_a_reports_table_and_a_malformed_one_is_refused(tmp_path):
    csv = tmp_path / "per_task.csv"
    csv.write_text("task,method,camera,k,n\npush_button,act3d_planner,default,19,20\n"
                   "push_button,act3d_planner,perturbed,3,20\nopen_fridge,act3d_planner,default,1,20\n")
    (row,) = demo_curve.reference_rows(f"100={csv}", "push_button", ["chained_diffuser", "act3d_planner"])
    assert (row["demos"], row["k"], row["n"], row["source"]) == (100, 19, 20, str(csv))
    with pytest.raises(SystemExit, match="expected N=PATH"):
        demo_curve.reference_rows(str(csv), "push_button", ["act3d_planner"])
