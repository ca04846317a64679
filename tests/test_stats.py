import pytest

from harness.stats import wilson_interval


def test_wilson_matches_reference_values():
    # reference: Wilson (1927) / Newcombe (1998) worked examples
    lo, hi = wilson_interval(81, 263)
    assert lo == pytest.approx(0.2553, abs=1e-4) and hi == pytest.approx(0.3662, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == pytest.approx(1.0)


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError):
        wilson_interval(5, 3)


def test_mcnemar_exact_matches_hand_computation():
    from math import comb

    from harness.stats import mcnemar_exact, paired_difference

    # b = 1, c = 7: p = 2 * P(X <= 1), X ~ Binomial(8, 1/2) = 2 * (1 + 8) / 256
    assert mcnemar_exact(1, 7) == pytest.approx(2 * (comb(8, 0) + comb(8, 1)) / 2**8)
    assert mcnemar_exact(4, 4) == pytest.approx(1.0)
    assert mcnemar_exact(0, 0) == 1.0
    d, lo, hi = paired_difference(7, 1, 20)
    assert d == pytest.approx(0.3) and lo < 0.3 < hi and -1 <= lo and hi <= 1
    assert paired_difference(0, 0, 10) == (0.0, 0.0, 0.0)


def test_report_tables_pair_episodes_and_show_reported_rows_apart(tmp_path):
    from harness import report
    from harness import results as store

    db = tmp_path / "r.sqlite"
    for i in range(6):
        base = {"task": "close_door", "camera": "default", "variation": 0, "episode_index": i, "seed": 1000000 + i,
                "macro_steps": 3, "control_steps": 100, "wall_s": 1.0}
        store.append(db, dict(base, method="expert", checkpoint_hash="expert", success_once=True, success_at_end=True))
        ok = i < 2
        store.append(db, dict(base, method="act3d_planner", checkpoint_hash="abc", train_seed=0, success_once=ok, success_at_end=ok,
                              failure_reason=None if ok else "timeout"))
        store.append(db, dict(base, method="act3d_planner", checkpoint_hash="abc", train_seed=0, camera="perturbed",
                              success_once=False, success_at_end=False, failure_reason="timeout"))
    s = report.build(str(db), str(tmp_path / "out"), "t", label="a check")
    text = (tmp_path / "out" / "README.md").read_text()
    assert "| act3d_planner (measured) | 33% (2/6) [10, 70]" in text
    assert "| expert (measured) | 100% (6/6)" in text
    assert "reported (RLBench) | 76%" in text  # close_door, ChainedDiffuser's reported number
    assert "| close_door | act3d_planner | 33% (2/6)" in text and "| 33 [" in text  # Table 4 drop of 33 points
    assert "timeout x4" in text
    paired = (tmp_path / "out" / "paired.csv").read_text()
    assert "expert" in paired and s["rows"] == 18
    # pooled over tasks too: the expert won the 4 episodes the planner lost
    assert "| all tasks (pooled) | default | act3d_planner | expert | 6 | 0 | 4 |" in text
    assert "demos per task: see the sweep spec" in text  # no demos folder beside the store


def test_report_counts_the_demos_each_task_got(tmp_path):
    from harness import report

    for task, n in (("close_door", 3), ("open_box", 3), ("wipe_desk", 2)):
        (tmp_path / "demos" / task).mkdir(parents=True)
        for i in range(n):
            (tmp_path / "demos" / task / f"{task}_v0_s{i}.mcap").write_bytes(b"")
    db = str(tmp_path / "results.sqlite")
    assert report.demos_note(db, ["close_door", "open_box"], "3") == "3"
    assert report.demos_note(db, ["close_door", "open_box", "wipe_desk"], "3") == (
        "3, except wipe_desk 2 (requested 3; a seed whose expert fails is skipped, not replaced)")
    assert report.demos_note(str(tmp_path / "elsewhere" / "r.sqlite"), ["close_door"], "3") == "3"


def test_report_names_the_commits_checkpoints_were_trained_at(tmp_path):
    import json

    from harness import report
    from harness import results as store

    db = tmp_path / "out" / "results.sqlite"
    db.parent.mkdir()
    for task, commit in (("close_door", "aaa"), ("open_box", "aaa"), ("wipe_desk", "bbb")):
        ckpt = tmp_path / "out" / "checkpoints" / task / "act3d_planner" / "seed0"
        ckpt.mkdir(parents=True)
        (ckpt / "config.json").write_text(json.dumps({"commit": commit}))
        store.append(db, {"task": task, "method": "act3d_planner", "checkpoint_hash": commit, "camera": "default", "variation": 0,
                          "episode_index": 0, "seed": 1000000, "macro_steps": 1, "control_steps": 10, "success_once": True,
                          "success_at_end": True, "train_seed": 0, "commit_id": "ccc",
                          # stored relative to where the sweep ran, as sweeps do: found below the store's folder
                          "checkpoint": f"runs/benchmark/cpu/checkpoints/{task}/act3d_planner/seed0"})
    report.build(str(db), str(tmp_path / "rep"), "t")
    text = (tmp_path / "rep" / "README.md").read_text()
    assert "- commit: ccc (evaluation)" in text
    assert "- checkpoints trained at: aaa (2 checkpoints); bbb (1: wipe_desk act3d_planner)" in text


def test_paired_comparisons_pool_over_tasks(tmp_path):
    """Two tasks of 3 episodes: the pooled row counts all 6 pairs, the per-task rows 3 each."""
    from harness import report
    from harness import results as store

    db = tmp_path / "r.sqlite"
    for task in ("close_door", "open_box"):
        for i in range(3):
            base = {"task": task, "camera": "default", "variation": 0, "episode_index": i, "seed": 1000000 + i,
                    "macro_steps": 3, "control_steps": 100, "wall_s": 1.0}
            store.append(db, dict(base, method="expert", checkpoint_hash="expert", success_once=True, success_at_end=True))
            ok = task == "close_door" and i == 0
            store.append(db, dict(base, method="chained_diffuser", checkpoint_hash="c", train_seed=0, success_once=ok,
                                  success_at_end=ok, failure_reason=None if ok else "timeout"))
    report.build(str(db), str(tmp_path / "out"), "t")
    text = (tmp_path / "out" / "README.md").read_text()
    assert "| all tasks (pooled) | default | chained_diffuser | expert | 6 | 0 | 5 | -83 [" in text
    assert "| close_door | default | chained_diffuser | expert | 3 | 0 | 2 |" in text
    assert "| open_box | default | chained_diffuser | expert | 3 | 0 | 3 |" in text
    rows = text.split("## Paired comparisons")[1].splitlines()[4]
    assert rows.startswith("| all tasks (pooled)")  # pooled rows lead the table


def test_report_refuses_an_episode_stored_under_two_checkpoints_of_one_method(tmp_path):
    from harness import report
    from harness import results as store

    db = tmp_path / "r.sqlite"
    for i in range(3):
        base = {"task": "push_button", "method": "chained_diffuser", "camera": "default", "variation": 0, "episode_index": i,
                "seed": 1000000 + i, "train_seed": 0, "macro_steps": 3, "control_steps": 100, "success_once": True,
                "success_at_end": True}
        store.append(db, dict(base, checkpoint_hash="aaaa"))
        if i == 1:  # the cell evaluated again after a retraining: seed 1000001 would count twice
            store.append(db, dict(base, checkpoint_hash="bbbb"))
    with pytest.raises(ValueError, match="1 episodes are stored under more than one checkpoint.*seed 1000001, checkpoints aaaa, bbbb"):
        report.build(str(db), str(tmp_path / "out"), "t")
    assert not (tmp_path / "out" / "README.md").exists()
