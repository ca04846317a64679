"""The results store (EVALUATION.md, "Results storage"): one row per finished episode in
an SQLite file, written in its own transaction as soon as the episode ends (atomic: a kill
at any moment leaves whole rows only). The episode key + method + checkpoint + camera
setting is the primary key, so no episode can be counted twice; `merge` copies shards
into one store, refusing duplicates, and `gaps` lists planned episodes with no row.
Read with polars: `harness.results.read(path)`. A store stays in runs/ (not in git);
`export_csv` / `import_csv` (`harness results export|import`) carry its rows as CSV, the
form a results table's episodes are committed in and a new checkout's store goes on from.
"""

from __future__ import annotations

import datetime
import json
import sqlite3
import sys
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


# A store lives in the sweep's folder (runs/, ignored by git) and does not travel with a
# clone; the episodes a results table was made from are committed as CSV (every column, one
# row per episode) and imported into a new checkout's store to go on from them.

class CsvError(ValueError):
    pass


def export_csv(store: str | Path, path: str | Path, tasks: list[str] | None = None,
               methods: list[str] | None = None) -> int:
    """Write the store's rows (only `tasks` / `methods` where given) as CSV with every
    column, in the store's order; returns how many rows."""
    import csv

    if not Path(store).is_file():
        raise CsvError(f"{store}: no results store there (harness sweep / harness eval write one)")
    out = [r for r in rows(store) if (not tasks or r["task"] in tasks) and (not methods or r["method"] in methods)]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(f"{path}.part")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(COLUMNS))
        w.writeheader()
        for r in out:
            w.writerow({k: r.get(k) for k in COLUMNS})
    tmp.replace(path)  # a kill mid-write leaves the old file whole
    return len(out)


def _typed(path, line: int, name: str, text: str):
    kind = COLUMNS[name]
    if text == "":
        if "NOT NULL" in kind:
            raise CsvError(f"{path}, line {line}: column {name} is empty (it may not be)")
        return None
    try:
        return int(text) if kind.startswith("INTEGER") else float(text) if kind.startswith("REAL") else text
    except ValueError:
        raise CsvError(f"{path}, line {line}: column {name} holds {text!r}, not {kind.split()[0].lower()}") from None


def read_csv_rows(path: str | Path) -> list[dict]:
    """The rows of a CSV written by export_csv, typed as the store's columns; a file with
    an unknown or missing key column, a short (truncated) row or a value of the wrong kind
    is refused whole, naming the line."""
    import csv

    try:
        f = open(path, newline="")
    except OSError as e:
        raise CsvError(f"{path}: cannot read it ({e.strerror})") from None
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if not header:
            raise CsvError(f"{path}: empty (export one with `harness results export STORE CSV`)")
        unknown = [h for h in header if h not in COLUMNS]
        missing = [k for k in COLUMNS if "NOT NULL" in COLUMNS[k] and k not in header]
        if unknown or missing:
            raise CsvError(f"{path}: not a results export: "
                           + "; ".join(([f"unknown columns {unknown}"] if unknown else [])
                                       + ([f"missing columns {missing}"] if missing else [])))
        out = []
        for values in reader:
            line = reader.line_num
            if len(values) != len(header):
                raise CsvError(f"{path}, line {line}: {len(values)} fields, the header has {len(header)} "
                               "(a truncated or hand-edited file?)")
            out.append({h: _typed(path, line, h, v) for h, v in zip(header, values)})
    return out


def import_csv(paths: list[str | Path], store: str | Path) -> dict:
    """Copy the rows of CSV exports into `store` in one transaction (all or none). A row
    whose key the store holds already is skipped when it is the same episode (importing
    twice changes nothing) and refused when it differs. Returns {"added", "already"}."""
    incoming: dict[tuple, dict] = {}
    for p in paths:
        for r in read_csv_rows(p):
            key = tuple(r[k] for k in KEY)
            if key in incoming and incoming[key] != r:
                raise CsvError(f"{p}: episode {list(key)} appears twice with different contents")
            incoming[key] = r
    con = connect(store)
    try:
        names = [d[0] for d in con.execute("SELECT * FROM episodes LIMIT 0").description]
        have = {}
        for row in con.execute("SELECT * FROM episodes"):
            r = dict(zip(names, row))
            have[tuple(r[k] for k in KEY)] = r
        added, already = [], 0
        for key, r in incoming.items():
            if key in have:
                old = {k: have[key].get(k) for k in r}
                if old != r:
                    diff = sorted(k for k in r if old[k] != r[k])
                    raise CsvError(f"{store}: episode {list(key)} is stored with other {', '.join(diff)}; "
                                   "import into a new store to keep both")
                already += 1
            else:
                added.append(r)
        con.execute("BEGIN IMMEDIATE")
        try:
            for r in added:
                con.execute(f"INSERT INTO episodes ({', '.join(r)}) VALUES ({', '.join('?' for _ in r)})", list(r.values()))
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
    finally:
        con.close()
    return {"added": len(added), "already": already}


def main(args) -> int:
    """`harness results export STORE CSV` / `harness results import CSV... --into STORE`."""
    try:
        if args.results_command == "export":
            n = export_csv(args.store, args.csv, args.tasks, args.methods)
            summary = {"csv": str(args.csv), "rows": n}
            text = f"{n} episode rows -> {args.csv}"
        else:
            summary = import_csv(args.csv, args.into)
            summary["store"] = str(args.into)
            text = f"{summary['added']} episode rows added to {args.into} ({summary['already']} held already)"
    except (CsvError, sqlite3.Error) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary) if args.json else text)
    return 0
