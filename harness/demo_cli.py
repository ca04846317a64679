"""`harness demos record | inspect`."""

from __future__ import annotations

import collections
import json
import sys
from pathlib import Path

import numpy as np


def _project(points, obs: dict, i: int):
    """World points (N, 3) into camera i's pixels: (uv (N, 2), in front of the camera (N,))."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    world_to_cam = np.linalg.inv(obs["camera_to_world"][i])
    pc = (world_to_cam[:3, :3] @ pts.T + world_to_cam[:3, 3:4]).T
    uv = (obs["intrinsics"][i] @ pc.T).T
    return uv[:, :2] / np.maximum(uv[:, 2:3], 1e-6) - 0.5, pc[:, 2] > 0.02


def _draw_prediction(img, macro: dict, obs: dict, i: int) -> None:
    """A rollout's prediction at a macro step: ghost stages' best points (yellow, orange,
    magenta), the segment (blue), the keypose (green = open, red = closed)."""
    import cv2

    colours = [(255, 230, 25), (255, 128, 0), (230, 25, 230)]
    for stage, ghosts in enumerate(macro.get("ghosts") or []):
        uv, ok = _project(ghosts["positions"], obs, i)
        for (u, v), front in zip(uv, ok):
            if front:
                cv2.circle(img, (int(round(u)), int(round(v))), 1, colours[stage % 3], -1)
    if macro.get("segment"):
        uv, ok = _project(np.asarray(macro["segment"])[:, :3], obs, i)
        pts = np.round(uv[ok]).astype(np.int32).reshape(-1, 1, 2)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, (60, 110, 255), 1, cv2.LINE_AA)
    uv, ok = _project(macro["keypose"][:3], obs, i)
    if ok[0]:
        colour = (40, 230, 60) if macro["keypose"][7] > 0.5 else (230, 30, 30)
        cv2.drawMarker(img, (int(round(uv[0, 0])), int(round(uv[0, 1]))), colour, cv2.MARKER_CROSS, 7, 1)


def contact_sheet(ep: dict, out: Path) -> Path:
    """Cameras (rows) x frame 0 and keyframes (columns), with the TCP path projected in; for
    a policy's rollout (harness eval --record) the columns are its macro steps, each with
    the prediction made there drawn (keypose cross, segment, top ghost points)."""
    import cv2
    from PIL import Image

    from harness.dataset import camera_arrays

    tcp = np.asarray([m["tcp_pose"][:3] for m in ep["robot_state"]])
    steps = [0] + list(ep["keyframes"]["indices"])
    reasons = ["start"] + list(ep["keyframes"]["reasons"])
    cams = ep["key"]["cameras"]
    predictions = {m["control_step"]: m for m in ep.get("macro_steps", [])}
    columns = []
    for step, reason in zip(steps, reasons):
        obs = camera_arrays(ep["path"], ep, step)
        tiles = []
        for i, cam in enumerate(cams):
            img = np.ascontiguousarray(obs["images"][i].copy())
            h, w = img.shape[:2]
            uv, ok = _project(tcp, obs, i)
            pts = np.round(uv[ok]).astype(np.int32).reshape(-1, 1, 2)
            if len(pts) > 1:
                cv2.polylines(img, [pts], False, (255, 40, 40), 1, cv2.LINE_AA)
            if ok[step]:
                cv2.circle(img, tuple(int(v) for v in np.round(uv[step])), 3, (255, 255, 0), -1)
            if step in predictions:
                _draw_prediction(img, predictions[step], obs, i)
            scale = max(1, 160 // w)
            img = cv2.resize(img, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
            cv2.putText(img, f"{cam}", (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(img)
        col = np.concatenate(tiles, axis=0)
        label = np.full((16, col.shape[1], 3), 30, np.uint8)
        cv2.putText(label, f"{step} {reason}", (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
        columns.append(np.concatenate([label, col], axis=0))
    sheet = np.concatenate(columns, axis=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(out)
    return out


def inspect(path: Path, sheet: Path | None) -> dict:
    from mcap.reader import make_reader

    from harness.dataset import read_episode

    ep = read_episode(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = collections.Counter()
    if summary is not None and summary.statistics is not None:
        for cid, n in summary.statistics.channel_message_counts.items():
            counts[summary.channels[cid].topic] = n
    steps = len(ep["robot_state"])
    freq = ep["key"]["control_freq"]
    out = {
        "path": str(path),
        "episode": {k: ep["key"][k] for k in ("task", "variation", "seed")},
        "instruction": ep["key"]["instruction"],
        "control_steps": steps,
        "duration_s": round((steps - 1) / freq, 3),
        "keyframes": [{"index": i, "reason": r} for i, r in zip(ep["keyframes"]["indices"], ep["keyframes"]["reasons"])],
        "channels": dict(sorted(counts.items())),
        "size_bytes": path.stat().st_size,
    }
    if ep["key"].get("rollout"):
        out["rollout"] = {"method": ep["key"].get("method"), "checkpoint_hash": ep["key"].get("checkpoint_hash"),
                          "success": ep["end"].get("success"), "failure_reason": ep["end"].get("failure_reason"),
                          "macro_steps": len(ep["macro_steps"])}
    if sheet is not None:
        out["contact_sheet"] = str(contact_sheet(ep, sheet))
    return out


def main(args) -> int:
    from harness.dataset import EpisodeError

    if args.demos_command == "record":
        from harness import demos
        from tasks.expert import Perturbation

        try:
            perturbation = Perturbation(posture_std=args.posture_noise, position_std=args.pose_noise[0],
                                        rotation_std_deg=args.pose_noise[1])
            views = demos.KeyframeViews(args.keyframe_views, *args.view_noise, held_count=args.held_views)
            outcomes = demos.record(args.task, args.episodes, Path(args.out), args.seed_start, args.workers,
                                    args.all_frames, args.resolution, progress=not args.json,
                                    detour=args.detour, detour_sign=args.detour_sign,
                                    perturbation=perturbation, views=views)
        except (KeyError, ValueError) as e:
            print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
            return 2
        by = collections.Counter(o.status for o in outcomes)
        failures = collections.Counter(o.failure_reason for o in outcomes if o.status == "failed")
        summary = {"task": args.task, "out": args.out, "attempted": len(outcomes), "recorded": by["recorded"],
                   "skipped": by["skipped"], "failed": by["failed"], "failures": dict(failures),
                   "failed_seeds": [{"seed": o.seed, "reason": o.failure_reason, "detail": o.detail} for o in outcomes if o.status == "failed"]}
        if args.json:
            print(json.dumps(summary))
        else:
            print(f"{args.task}: {by['recorded']} recorded, {by['skipped']} already complete, {by['failed']} expert failures "
                  f"(not written) in {args.out}")
            for f in summary["failed_seeds"]:
                print(f"    seed {f['seed']}: {f['reason']} {f['detail']}")
        return 0
    if args.demos_command == "export-lerobot":
        from harness import lerobot_export

        try:
            summary = lerobot_export.export(Path(args.demos), Path(args.out), video=not args.no_video)
            summary["check"] = lerobot_export.check(Path(args.out))
        except lerobot_export.ExportError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps(summary))
        else:
            print(f"{summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} Hz, "
                  f"videos {', '.join(summary['videos']) or 'none'} -> {summary['out']} (format v3.0, checked)")
        return 0
    if args.demos_command == "inspect":
        path = Path(args.path)
        sheet = Path(args.sheet) if args.sheet else path.with_suffix(".png")
        try:
            info = inspect(path, None if args.no_sheet else sheet)
        except EpisodeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps(info))
        else:
            e = info["episode"]
            print(f"{info['path']}: {e['task']} variation {e['variation']} seed {e['seed']}: {info['instruction']!r}")
            print(f"  {info['control_steps']} control steps, {info['duration_s']} s, {info['size_bytes'] / 1e6:.2f} MB")
            print("  keyframes: " + ", ".join(f"{k['index']} ({k['reason']})" for k in info["keyframes"]))
            for topic, n in info["channels"].items():
                print(f"  {topic:<34} {n} messages")
            if "contact_sheet" in info:
                print(f"  contact sheet: {info['contact_sheet']}")
        return 0
    raise AssertionError(args.demos_command)
