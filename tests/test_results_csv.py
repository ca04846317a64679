"""Episode rows to CSV and back (harness results export / import): a store does not travel
with a clone, its committed CSV does."""

import sqlite3

import pytest

from harness import cli, results


def _row(seed, success, **kw):
    row = {"task": "push_button", "method": "chained_diffuser", "checkpoint_hash": "ab12cd34", "camera": "default",
           "variation": 0, "episode_index": seed - 1000000, "seed": seed, "checkpoint": "runs/x/seed0",
           "preset": "cpu", "train_seed": 0, "success_once": success, "success_at_end": success,
           "failure_reason": None if success else "timeout", "failure_detail": None if success else 'a "quoted", detail\nover two lines',
           "macro_steps": 5, "control_steps": 210, "policy_s": 1.25, "physics_s": 0.1 + 0.2, "render_s": 0.5,
           "planner_s": None, "wall_s": 3.0, "peak_arm_speed": 0.4517, "commit_id": "a029e85", "machine": "Linux x86_64, 2 cores",
           "finished_at": "2026-12-24T14:31:17+00:00"}
    row.update(kw)
    return row


def _store(tmp_path, rows, name="a.sqlite"):
    db = tmp_path / name
    for r in rows:
        results.append(db, r)
    return db


def test_export_then_import_gives_the_same_rows_and_a_second_import_adds_nothing(tmp_path):
    db = _store(tmp_path, [_row(1000000, 1), _row(1000001, 0), _row(1000000, 0, method="act3d_planner", task="close_door")])
    csv_path = tmp_path / "episodes.csv"
    assert results.export_csv(db, csv_path) == 3
    new = tmp_path / "new" / "results.sqlite"
    assert results.import_csv([csv_path], new) == {"added": 3, "already": 0}
    assert results.rows(new) == results.rows(db)  # every column, NULLs, floats and the quoted newline kept
    assert results.import_csv([csv_path], new) == {"added": 0, "already": 3}
    assert len(results.rows(new)) == 3


def test_export_keeps_only_the_tasks_and_methods_asked_for(tmp_path):
    db = _store(tmp_path, [_row(1000000, 1), _row(1000000, 1, task="close_door"), _row(1000000, 0, method="expert")])
    assert results.export_csv(db, tmp_path / "e.csv", tasks=["push_button"], methods=["chained_diffuser"]) == 1
    assert [r["task"] for r in results.read_csv_rows(tmp_path / "e.csv")] == ["push_button"]


def test_an_episode_stored_with_other_contents_is_refused_and_nothing_is_added(tmp_path):
    db = _store(tmp_path, [_row(1000000, 1), _row(1000001, 1)])
    results.export_csv(db, tmp_path / "e.csv")
    other = _store(tmp_path, [_row(1000001, 0)], name="other.sqlite")
    with pytest.raises(results.CsvError, match="stored with other .*success_once"):
        results.import_csv([tmp_path / "e.csv"], other)
    assert len(results.rows(other)) == 1  # all or none: seed 1000000 was not added either


@pytest.mark.parametrize("edit, message", [
    (lambda text: text[: text.rindex(",")], "line 3: 24 fields, the header has 25"),  # truncated mid-row
    (lambda text: text.replace("success_once", "succes_once", 1), "unknown columns \\['succes_once'\\]"),
    (lambda text: text.replace(",5,210,", ",five,210,", 1), "line 2: column macro_steps holds 'five', not integer"),
    (lambda text: "", "empty"),
])
def test_a_damaged_csv_is_refused_naming_what_is_wrong(tmp_path, edit, message):
    db = _store(tmp_path, [_row(1000000, 1), _row(1000001, 1)])
    path = tmp_path / "e.csv"
    results.export_csv(db, path)
    path.write_text(edit(path.read_text()))
    new = tmp_path / "new.sqlite"
    with pytest.raises(results.CsvError, match=message):
        results.import_csv([path], new)
    assert not new.exists() or results.rows(new) == []


def test_cli_round_trip_and_clear_errors(tmp_path, capsys):
    db = _store(tmp_path, [_row(1000000, 1)])
    csv_path = tmp_path / "e.csv"
    assert cli.main(["results", "export", str(db), str(csv_path)]) == 0
    assert "1 episode rows" in capsys.readouterr().out
    into = tmp_path / "into.sqlite"
    assert cli.main(["results", "import", str(csv_path), "--into", str(into), "--json"]) == 0
    assert '"added": 1' in capsys.readouterr().out
    assert sqlite3.connect(into).execute("select count(*) from episodes").fetchone() == (1,)
    assert cli.main(["results", "export", str(tmp_path / "missing.sqlite"), str(csv_path)]) == 2
    assert "no results store there" in capsys.readouterr().err
    assert cli.main(["results", "import", str(tmp_path / "missing.csv"), "--into", str(into)]) == 2
    assert "cannot read it" in capsys.readouterr().err
