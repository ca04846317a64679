"""What a training run reads besides the preset: the demo folders of a task and the
config overrides (`--set section.key=value`, a spec's train_overrides and method_overrides)."""

from __future__ import annotations

import json
from pathlib import Path

DEMOS_ROOT = Path("demos")


def demo_folders(task: str, demos: list[str] | None) -> list[Path]:
    folders = [Path(d) for d in demos] if demos else [DEMOS_ROOT / task]
    for f in folders:
        if not f.is_dir() or not any(f.glob("*.mcap")):
            raise FileNotFoundError(
                f"no demos in {f}; record them first: harness demos record --task {task} --episodes 10 --out {f}"
            )
    return folders


def apply_override(cfg: dict, item: str) -> None:
    """`section.key=value` (value as JSON, else a string) into a config dict."""
    if "=" not in item:
        raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. diffuser.prediction_type=sample")
    path, raw = item.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    node = cfg
    keys = path.split(".")
    for k in keys[:-1]:
        if not isinstance(node.get(k), dict):
            raise ValueError(f"--set {item!r}: the config has no section {k!r}")
        node = node[k]
    if keys[-1] not in node:
        raise ValueError(f"--set {item!r}: the config has no key {path!r}")
    node[keys[-1]] = value
