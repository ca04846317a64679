"""`harness demos export-lerobot DEMOS --out DIR`: a folder of demo episodes as a LeRobot
dataset, format v3.0 (the `codebase_version` of the `lerobot` package's LeRobotDataset since
0.4): parquet tables and one mp4 per camera.

    DIR/meta/info.json                               features, fps, counts, path templates
    DIR/meta/stats.json                              min / max / mean / std / count / q01..q99 per feature
    DIR/meta/tasks.parquet                           the instructions (pandas index) -> task_index
    DIR/meta/episodes/chunk-000/file-000.parquet     one row per episode: lengths, row and video ranges
    DIR/data/chunk-000/file-000.parquet              one row per control step
    DIR/videos/observation.images.<camera>/chunk-000/file-000.mp4   every episode, one after another

One row per control step of every episode, at the demos' control frequency (20 Hz):
`observation.state` (TCP xyz + quaternion wxyz + gripper openness, what the policies read as
proprioception), `observation.joints` (the 9 joint positions), `action` (the command that
followed the observation: the absolute TCP pose target + gripper target of the next control
step; on the last step, its own command held), `observation.images.<camera>` (RGB, H.264 in
yuv420p at the same rate, no B-frames, so frame k sits at k / fps), the default columns
(timestamp, frame_index, episode_index, index, task_index) and `next.done`. The task of an
episode is its instruction. Depth and the keyframe views are not exported (LeRobot's schema
has no place for views off the trajectory; depth would need a lossless codec).

LeRobot datasets are per frame, so the camera columns need demos recorded with a camera frame
at every control step (`harness demos record --all-frames`); a folder recorded at keyframes
only is refused unless `--no-video` exports the robot columns alone.

`check(DIR)` validates an exported folder against the format (the fields and types the
reader needs, row and frame counts, the video frame timestamps); the `lerobot` package itself
cannot be installed beside this project's torch (no release allows torch 2.13).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np

from harness import mcap_schemas as S
from harness.dataset import EpisodeError, read_episode

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STATE_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


class ExportError(Exception):
    pass


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def _ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def _episode_rows(path: Path, ep: dict, video: bool) -> dict:
    """The per-step arrays of one episode file, checked."""
    states = ep["robot_state"]
    n = len(states)
    tcp = np.asarray([m["tcp_pose"] for m in states], dtype=np.float32)
    grip = np.asarray([m["gripper"] for m in states], dtype=np.float32)
    qpos = np.asarray([m["qpos"] for m in states], dtype=np.float32)
    act = np.asarray([m["action"] for m in states], dtype=np.float32)
    if tcp.shape != (n, 7) or act.shape != (n, 8) or qpos.ndim != 2 or not np.all(np.isfinite(tcp)):
        raise ExportError(f"{path}: robot state records are not 7-value poses, 8-value actions and joint vectors")
    # the record at step i holds the state after command i (step 0: the initial state, no command):
    # LeRobot's action at frame t is the command that followed observation t
    action = np.concatenate([act[1:], act[-1:]]) if n > 1 else act
    out = {"state": np.concatenate([tcp, grip[:, None]], axis=1), "joints": qpos, "action": action, "frames": {}}
    if video:
        freq = ep["key"]["control_freq"]
        cams = ep["key"]["cameras"]
        for cam in cams:
            imgs = []
            for i in range(n):
                frame = ep["frames"].get(S.step_ns(i, freq))
                if frame is None or cam not in frame:
                    raise ExportError(f"{path}: no camera frame at control step {i} (of {n}): LeRobot datasets need "
                                      "one per step; record with `harness demos record --all-frames`, or export "
                                      "the robot columns alone with --no-video")
                m = frame[cam]["image"]
                imgs.append(S.unb64(m["data"], np.uint8, (m["height"], m["width"], 3)))
            out["frames"][cam] = np.stack(imgs)
    return out


def _encode(frames: np.ndarray, path: Path, fps: int) -> None:
    """RGB frames (T, H, W, 3) uint8 as H.264, yuv420p, constant `fps`, no B-frames."""
    t, h, w, _ = frames.shape
    if h % 2 or w % 2:
        raise ExportError(f"images of {w}x{h}: yuv420p needs even sides")
    path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [_ffmpeg(), "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(fps),
           "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-bf", "0", "-g", "2", "-crf", "18", "-an",
           "-movflags", "+faststart", str(path)]
    r = subprocess.run(cmd, input=np.ascontiguousarray(frames).tobytes(), capture_output=True)
    if r.returncode != 0:
        raise ExportError(f"ffmpeg could not encode {path}: {r.stderr.decode(errors='replace')[-500:]}")


def video_frame_times(path: Path) -> list[float]:
    """Presentation times (s) of every decoded frame of an mp4, from the bundled ffmpeg."""
    r = subprocess.run([_ffmpeg(), "-hide_banner", "-i", str(path), "-map", "0:v:0", "-f", "null", "-vf", "showinfo", "-"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise ExportError(f"{path}: ffmpeg cannot decode it ({r.stderr[-300:]})")
    times = []
    for line in r.stderr.splitlines():
        if "showinfo" in line and " pts_time:" in line:
            times.append(float(line.split(" pts_time:", 1)[1].split()[0]))
    return times


def _stats(values: np.ndarray) -> dict:
    """LeRobot's per-feature statistics of rows (N, D)."""
    v = values.astype(np.float64).reshape(len(values), -1)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)])}
    for q in QUANTILES:
        out[f"q{round(100 * q):02d}"] = np.quantile(v, q, axis=0)
    return {k: a.tolist() for k, a in out.items()}


def _image_stats(frames: np.ndarray) -> dict:
    """Per-channel statistics, shape (3, 1, 1), of RGB frames scaled to [0, 1] (a sample of them)."""
    sample = frames[:: max(1, len(frames) // 100)].astype(np.float64) / 255.0
    px = sample.reshape(-1, 3)
    out = {"min": px.min(0), "max": px.max(0), "mean": px.mean(0), "std": px.std(0)}
    for q in QUANTILES:
        out[f"q{round(100 * q):02d}"] = np.quantile(px, q, axis=0)
    res = {k: a.reshape(3, 1, 1).tolist() for k, a in out.items()}
    res["count"] = [len(sample)]
    return res


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """tasks.parquet as pandas writes it (the reader reads it with pandas): the task string is the
    index, named "task"; one int64 column task_index."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def export(demos: Path, out: Path, video: bool = True, robot_type: str = "panda") -> dict:
    files = sorted(demos.glob("*.mcap"))
    if not files:
        raise ExportError(f"{demos}: no .mcap episode files")
    if out.exists() and any(out.iterdir()):
        raise ExportError(f"{out} is not empty: export into a new folder")
    episodes = []
    for f in files:
        try:
            ep = read_episode(f)
        except EpisodeError as e:
            raise ExportError(str(e)) from None
        episodes.append((f, ep, _episode_rows(f, ep, video)))
    freqs = {float(ep["key"]["control_freq"]) for _, ep, _ in episodes}
    cams = {tuple(ep["key"]["cameras"]) for _, ep, _ in episodes}
    if len(freqs) != 1 or not float(next(iter(freqs))).is_integer():
        raise ExportError(f"{demos}: episodes with control frequencies {sorted(freqs)}: one integer rate per dataset")
    if len(cams) != 1:
        raise ExportError(f"{demos}: episodes with different camera sets {sorted(cams)}")
    fps, cameras = int(next(iter(freqs))), list(next(iter(cams)))
    joints = {r["joints"].shape[1] for _, _, r in episodes}
    if len(joints) != 1:
        raise ExportError(f"{demos}: episodes with different joint counts {sorted(joints)}")
    n_joints = joints.pop()
    tasks = sorted({ep["key"]["instruction"] for _, ep, _ in episodes})
    out.mkdir(parents=True, exist_ok=True)
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (out / "data" / "chunk-000").mkdir(parents=True)

    cols = {k: [] for k in ("observation.state", "observation.joints", "action", "timestamp", "frame_index",
                            "episode_index", "index", "task_index", "next.done")}
    ep_rows = []
    start = 0
    for e, (f, ep, r) in enumerate(episodes):
        n = len(r["state"])
        cols["observation.state"] += r["state"].tolist()
        cols["observation.joints"] += r["joints"].tolist()
        cols["action"] += r["action"].tolist()
        cols["timestamp"] += (np.arange(n, dtype=np.float32) / fps).tolist()
        cols["frame_index"] += list(range(n))
        cols["episode_index"] += [e] * n
        cols["index"] += list(range(start, start + n))
        cols["task_index"] += [tasks.index(ep["key"]["instruction"])] * n
        cols["next.done"] += [False] * (n - 1) + [True]
        row = {"episode_index": e, "tasks": [ep["key"]["instruction"]], "length": n,
               "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + n,
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
               "source_file": f.name, "source_task": ep["key"]["task"], "source_variation": ep["key"]["variation"],
               "source_seed": ep["key"]["seed"]}
        if video:
            for cam in cameras:
                k = video_key(cam)
                row.update({f"videos/{k}/chunk_index": 0, f"videos/{k}/file_index": 0,
                            f"videos/{k}/from_timestamp": start / fps, f"videos/{k}/to_timestamp": (start + n) / fps})
        ep_rows.append(row)
        start += n
    total = start

    import pyarrow as pa
    import pyarrow.parquet as pq

    vec = lambda name, d: pa.array(cols[name], pa.list_(pa.float32(), d))  # noqa: E731  fixed_size_list, as LeRobot writes
    data = pa.table({"observation.state": vec("observation.state", 8), "observation.joints": vec("observation.joints", n_joints),
                     "action": vec("action", 8), "timestamp": pa.array(cols["timestamp"], pa.float32()),
                     **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")},
                     "next.done": pa.array(cols["next.done"], pa.bool_())})
    pq.write_table(data, out / DATA_PATH.format(chunk_index=0, file_index=0), compression="snappy")
    pq.write_table(pa.Table.from_pylist(ep_rows), out / EPISODES_PATH)
    _write_tasks(out / "meta" / "tasks.parquet", tasks)

    features = {
        "observation.state": {"dtype": "float32", "shape": [8], "names": STATE_NAMES},
        "observation.joints": {"dtype": "float32", "shape": [n_joints], "names": [f"joint_{i}" for i in range(n_joints)]},
        "action": {"dtype": "float32", "shape": [8], "names": STATE_NAMES},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
    }
    stats = {"observation.state": _stats(np.asarray(cols["observation.state"])),
             "observation.joints": _stats(np.asarray(cols["observation.joints"])),
             "action": _stats(np.asarray(cols["action"])),
             "next.done": _stats(np.asarray(cols["next.done"], dtype=np.float64)[:, None])}
    for name in DEFAULT_FEATURES:
        stats[name] = _stats(np.asarray(cols[name], dtype=np.float64)[:, None])
    if video:
        for cam in cameras:
            frames = np.concatenate([r["frames"][cam] for _, _, r in episodes])
            h, w = frames.shape[1:3]
            k = video_key(cam)
            _encode(frames, out / VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=0), fps)
            features[k] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                           "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                                    "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
            stats[k] = _image_stats(frames)
    features.update(DEFAULT_FEATURES)
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": total, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if video else None, "features": features}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (out / "meta" / "stats.json").write_text(json.dumps(stats))
    return {"out": str(out), "episodes": len(episodes), "frames": total, "tasks": tasks, "fps": fps,
            "videos": [video_key(c) for c in cameras] if video else [],
            "frames_per_episode": [len(r["state"]) for _, _, r in episodes]}


def check(root: Path) -> dict:
    """Validate an exported folder against LeRobot's v3.0 format: the meta files, the data
    columns (exactly the non-video features, with their types), contiguous indices, episode
    ranges, tasks, and every video's frame count and frame times (frame k at k / fps within
    LeRobot's 1e-4 s tolerance). Raises ExportError naming the first problem."""
    import polars as pl

    def need(cond, what):
        if not cond:
            raise ExportError(f"{root}: {what}")

    for required in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", EPISODES_PATH):
        need((root / required).is_file(), f"no {required} (the reader would look for the dataset on the hub instead)")
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
        stats = json.loads((root / "meta" / "stats.json").read_text())
    except (OSError, ValueError) as e:
        raise ExportError(f"{root}: meta/info.json or meta/stats.json missing or not JSON ({e})") from None
    for key in ("codebase_version", "total_episodes", "total_frames", "total_tasks", "fps", "data_path", "video_path",
                "features", "chunks_size", "splits"):
        need(key in info, f"info.json has no {key}")
    need(info["codebase_version"] == CODEBASE_VERSION, f"codebase_version {info['codebase_version']}")
    feats, fps = info["features"], info["fps"]
    need(isinstance(fps, int) and fps > 0, "fps must be a positive integer")
    for name in DEFAULT_FEATURES:
        need(feats.get(name, {}).get("dtype") == DEFAULT_FEATURES[name]["dtype"], f"default feature {name} missing or mistyped")
    videos = [k for k, f in feats.items() if f["dtype"] == "video"]
    for k, f in feats.items():
        need("/" not in k, f"feature {k}: names may not contain '/'")
        need(f["dtype"] != "video" or (len(f["shape"]) == 3 and f["shape"][2] == 3), f"video feature {k} is not [H, W, 3]")
        need(k in stats or f["dtype"] == "string", f"stats.json has no entry for {k}")
        for s in ("min", "max", "mean", "std", "count"):
            need(s in stats.get(k, {s: 0}), f"stats of {k} lack {s}")
        if f["dtype"] == "video":
            need(np.asarray(stats[k]["mean"]).shape == (3, 1, 1), f"stats of {k}: image statistics must be (3, 1, 1)")
    data_files = sorted((root / "data").glob("*/*.parquet"))
    need(data_files, "no data/*/*.parquet")
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pq.read_schema(data_files[0])
    data = pl.concat([pl.read_parquet(p) for p in data_files])
    need(set(data.columns) == {k for k, f in feats.items() if f["dtype"] != "video"},
         f"data columns {sorted(data.columns)} are not the non-video features")
    for k, f in feats.items():
        if f["dtype"] in ("video", "image", "string"):
            continue
        t = schema.field(k).type
        if f["shape"] == [1]:
            need(t == pa.from_numpy_dtype(np.dtype(f["dtype"])), f"column {k} is {t}, not a scalar {f['dtype']}")
        else:
            need(pa.types.is_fixed_size_list(t) and t.list_size == f["shape"][0]
                 and t.value_type == pa.from_numpy_dtype(np.dtype(f["dtype"])),
                 f"column {k} is {t}, not a fixed-size list of {f['shape'][0]} {f['dtype']}")
    n = data.height
    need(n == info["total_frames"], f"{n} data rows, info.json says {info['total_frames']}")
    need(data["index"].to_list() == list(range(n)), "index is not 0..total_frames-1 in row order")
    episodes = pl.read_parquet(root / EPISODES_PATH)
    need(episodes.height == info["total_episodes"], "episode rows do not match total_episodes")
    need(episodes["episode_index"].to_list() == list(range(episodes.height)), "episodes are not 0..N-1 in order")
    tasks = pl.read_parquet(root / "meta" / "tasks.parquet")
    need(tasks["task_index"].to_list() == list(range(info["total_tasks"])), "tasks.parquet is not task_index 0..K-1 in order")
    meta = pq.read_schema(root / "meta" / "tasks.parquet").metadata or {}
    need(json.loads(meta.get(b"pandas", b"{}")).get("index_columns") == ["task"],
         "tasks.parquet carries no pandas index 'task' (the reader reads the task string from the index)")
    lengths = []
    for e in episodes.iter_rows(named=True):
        rows = data.filter(pl.col("episode_index") == e["episode_index"])
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        need(rows.height == hi - lo == e["length"] and rows["index"].to_list() == list(range(lo, hi)),
             f"episode {e['episode_index']}: its rows are not dataset_from_index..dataset_to_index")
        need(rows["frame_index"].to_list() == list(range(e["length"])), f"episode {e['episode_index']}: frame_index")
        need(np.allclose(rows["timestamp"].to_numpy(), np.arange(e["length"]) / fps, atol=1e-4),
             f"episode {e['episode_index']}: timestamps are not frame_index / fps")
        for k in videos:
            need(abs(e[f"videos/{k}/from_timestamp"] - lo / fps) < 1e-9, f"episode {e['episode_index']}: {k} from_timestamp")
        lengths.append(e["length"])
    for k in videos:
        path = root / info["video_path"].format(video_key=k, chunk_index=0, file_index=0)
        need(path.is_file(), f"no video file {path}")
        times = video_frame_times(path)
        need(len(times) == n, f"{path}: {len(times)} frames, {n} rows")
        need(np.allclose(times, np.arange(n) / fps, atol=1e-4), f"{path}: frame k is not at k / fps")
    return {"episodes": episodes.height, "frames": n, "frames_per_episode": lengths, "videos": videos,
            "tasks": tasks["task"].to_list()}
