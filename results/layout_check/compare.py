"""Rows of the before/after smoke stores, episode by episode."""
import sqlite3, sys
cols = "task, method, camera, variation, episode_index, seed, checkpoint_hash, success_once, success_at_end, failure_reason, macro_steps, control_steps"
def rows(p):
    con = sqlite3.connect(p)
    return {r[:7]: r[7:] for r in con.execute(f"SELECT {cols} FROM episodes")}
a, b = rows(sys.argv[1]), rows(sys.argv[2])
print(len(a), "rows before,", len(b), "after;", len(set(a) & set(b)), "keys (with checkpoint hash) in both")
diff = [(k, a[k], b[k]) for k in sorted(set(a) & set(b)) if a[k] != b[k]]
print(len(diff), "differ")
for d in diff[:20]:
    print(d)
for k in sorted(set(a) ^ set(b))[:20]:
    print("only in", "before" if k in a else "after", k)
