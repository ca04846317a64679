"""The results store (EVALUATION.md, "Results storage"): one row per finished episode in
an SQLite file, written in its own transaction as soon as the episode ends (atomic: a kill
at any moment leaves whole rows only). The episode key + method + checkpoint + camera
setting is the primary key, so no episode can be counted twice; `merge` copies shards
into one store, refusing duplicates, and `gaps` lists planned episodes with no row.
Read with polars: `harness.results.read(path)`.
"""

from __future__ import annotations

import datetime
import json
import sqlite3
from pathlib import Path

KEY = ("task", "method", "checkpoint_hash", "camera", "variation", "episode_index", "seed")
COLUMNS = {
    "task": "TEXT NOT NULL",
    "method": "TEXT NOT NULL",
    "checkpoint_hash": "TEXT NOT NULL",
    "camera": "TEXT NOT NULL",  # "default" or "perturbed"
    "variation": "INTEGER NOT NULL",
    "episode_index": "INTEGER NOT NULL",
    "seed": "INTEGER NOT NULL",
    "checkpoint": "TEXT",
    "preset": "TEXT",
    "train_seed": "INTEGER",
    "success_once": "INTEGER NOT NULL",
    "success_at_end": "INTEGER NOT NULL",
    "failure_reason": "TEXT",
    "failure_detail": "TEXT",
    "macro_steps": "INTEGER NOT NULL",
    "control_steps": "INTEGER NOT NULL",
    "policy_s": "REAL",
    "physics_s": "REAL",
    "render_s": "REAL",
    "planner_s": "REAL",
    "wall_s": "REAL",
    "peak_arm_speed": "REAL",  # the fastest arm joint speed of the episode / its limit
    "commit_id": "TEXT",
    "machine": "TEXT",
    "finished_at": "TEXT",
}


class DuplicateEpisode(Exception):
    pass



def arm_label(method: str, factor: str, value) -> str:
    """The method label of rows of `method` run with one setting changed (an ablation arm, or
    `harness eval --blend-ends`): "METHOD FACTOR=VALUE", so they pair with the method's own."""
    return f"{method} {factor}={json.dumps(value, separators=(',', ':'))}"

def connect(path: str | Path) -> sqlite3.Connection:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    con = sqlite3.connect(str(path), timeout=60.0, isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")  # concurrent readers, one writer at a time
    con.execute("PRAGMA synchronous=FULL")
    cols = ", ".join(f"{k} {v}" for k, v in COLUMNS.items())
    con.execute(f"CREATE TABLE IF NOT EXISTS episodes ({cols}, PRIMARY KEY ({', '.join(KEY)}))")
    # a store written before a nullable column existed gains it (its old rows read NULL)
    have = {r[1] for r in con.execute("PRAGMA table_info(episodes)")}
    for name, kind in COLUMNS.items():
        if name not in have and "NOT NULL" not in kind:
            con.execute(f"ALTER TABLE episodes ADD COLUMN {name} {kind}")
    return con


def append(path: str | Path, row: dict) -> None:
    """Write one finished episode; raises DuplicateEpisode if its key is already stored."""
    row = dict(row)
    row.setdefault("finished_at", datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    unknown = set(row) - set(COLUMNS)
    if unknown:
        raise ValueError(f"results row: unknown fields {sorted(unknown)}")
    missing = [k for k in KEY if row.get(k) is None]
    if missing:
        raise ValueError(f"results row: key fields missing {missing}")
    con = connect(path)
    try:
        names = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        con.execute("BEGIN IMMEDIATE")
        try:
            con.execute(f"INSERT INTO episodes ({names}) VALUES ({marks})", [_sql(v) for v in row.values()])
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
    except sqlite3.IntegrityError as e:
        raise DuplicateEpisode(f"{path}: episode {[row[k] for k in KEY]} is already stored") from e
    finally:
        con.close()


def _sql(v):
    if isinstance(v, bool):
        return int(v)
    if hasattr(v, "item"):  # numpy scalars
        return v.item()
    return v


def done_keys(path: str | Path, **where) -> set[tuple]:
    """Keys of the stored episodes matching `where` (column = value)."""
    if not Path(path).exists():
        return set()
    con = connect(path)
    try:
        clause = " AND ".join(f"{k} = ?" for k in where) or "1"
        rows = con.execute(f"SELECT {', '.join(KEY)} FROM episodes WHERE {clause}", list(where.values())).fetchall()
    finally:
        con.close()
    return {tuple(r) for r in rows}


def rows(path: str | Path) -> list[dict]:
    con = connect(path)
    try:
        cur = con.execute("SELECT * FROM episodes ORDER BY task, method, camera, checkpoint_hash, episode_index")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]
    finally:
        con.close()


def read(path: str | Path):
    """The store as a polars DataFrame."""
    import polars as pl

    data = rows(path)
    if not data:
        return pl.DataFrame(schema={k: (pl.Utf8 if "TEXT" in v else pl.Float64 if "REAL" in v else pl.Int64) for k, v in COLUMNS.items()})
    return pl.DataFrame(data, infer_schema_length=None)


def merge(out: str | Path, shards: list[str | Path]) -> int:
    """Copy every row of the shards into `out`; a key present twice is refused."""
    n = 0
    for shard in shards:
        for row in rows(shard):
            append(out, row)
            n += 1
    return n


def merge_new(out: str | Path, shard: str | Path) -> int:
    """Copy the shard's rows whose key `out` does not hold yet (a resumed Ray sweep merges
    a shard again); returns how many were copied."""
    have = done_keys(out)
    n = 0
    for row in rows(shard):
        if tuple(row[k] for k in KEY) not in have:
            append(out, row)
            n += 1
    return n
