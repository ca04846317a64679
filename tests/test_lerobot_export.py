"""`harness demos export-lerobot`: demos recorded with a frame per step as a LeRobot v3.0
dataset whose frame counts match the MCAP files, checked against the format; bad input refused."""

import json
import subprocess
import sys

import numpy as np
import pytest

from harness.dataset import read_episode
from harness.lerobot_export import ExportError, check, export, video_frame_times

TASK = "reach_target"  # the shortest expert episodes


def run(*args):
    return subprocess.run([sys.executable, "-m", "harness.cli", *args], capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    # 64-pixel images: an all-frames episode renders every control step
    for name, episodes, extra in (("all", 2, ["--all-frames", "--resolution", "64"]), ("keyframes", 1, ["--resolution", "64"])):
        r = run("demos", "record", "--task", TASK, "--episodes", str(episodes), "--out", str(root / name), *extra, "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["recorded"] == episodes, r.stderr[-2000:]
    return root


@pytest.mark.render
def test_export_matches_the_mcap_files_and_the_format(demos, tmp_path):
    out = tmp_path / "ds"
    r = run("demos", "export-lerobot", str(demos / "all"), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    files = sorted((demos / "all").glob("*.mcap"))
    eps = [read_episode(f) for f in files]
    assert s["frames_per_episode"] == [len(e["robot_state"]) for e in eps] == s["check"]["frames_per_episode"]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and info["total_episodes"] == 2
    assert info["total_frames"] == sum(s["frames_per_episode"])
    assert info["features"]["observation.images.wrist"]["shape"] == [64, 64, 3]
    import pyarrow.parquet as pq

    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    state = np.asarray(data.column("observation.state").to_pylist(), dtype=np.float64)
    first = eps[0]["robot_state"]
    np.testing.assert_allclose(state[: len(first), :7], [m["tcp_pose"] for m in first], atol=1e-6)
    action = np.asarray(data.column("action").to_pylist(), dtype=np.float64)
    np.testing.assert_allclose(action[0], first[1]["action"], atol=1e-6)  # the command that followed frame 0
    assert sorted(s["tasks"]) == sorted({e["key"]["instruction"] for e in eps})
    # every video frame decodes at k / fps, one per row
    times = video_frame_times(out / "videos" / "observation.images.wrist" / "chunk-000" / "file-000.mp4")
    assert len(times) == info["total_frames"]
    # a decoded frame is the recorded image (H.264 at crf 18: close, not exact)
    raw = subprocess.run([__import__("imageio_ffmpeg").get_ffmpeg_exe(), "-loglevel", "error", "-i",
                          str(out / "videos" / "observation.images.wrist" / "chunk-000" / "file-000.mp4"),
                          "-f", "rawvideo", "-pix_fmt", "rgb24", "-"], capture_output=True).stdout
    frames = np.frombuffer(raw, np.uint8).reshape(-1, 64, 64, 3)
    from harness import mcap_schemas as S

    m = eps[0]["frames"][S.step_ns(5, 20.0)]["wrist"]["image"]
    recorded = S.unb64(m["data"], np.uint8, (64, 64, 3))
    assert np.abs(frames[5].astype(int) - recorded).mean() < 4.0
    # the check catches a broken folder
    (out / "meta" / "tasks.parquet").unlink()
    with pytest.raises(ExportError, match="no meta/tasks.parquet"):
        check(out)


@pytest.mark.render
def test_export_refuses_what_it_cannot_write(demos, tmp_path):
    r = run("demos", "export-lerobot", str(demos / "keyframes"), "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "--all-frames" in r.stderr and "--no-video" in r.stderr, r.stderr[-2000:]
    s = export(demos / "keyframes", tmp_path / "b", video=False)
    assert check(tmp_path / "b")["videos"] == [] and s["frames"] == sum(s["frames_per_episode"])
    with pytest.raises(ExportError, match="not empty"):
        export(demos / "keyframes", tmp_path / "b", video=False)
    with pytest.raises(ExportError, match="no .mcap"):
        export(tmp_path / "nothing", tmp_path / "c")
    bad = tmp_path / "bad"
    bad.mkdir()
    good = sorted((demos / "keyframes").glob("*.mcap"))[0]
    (bad / good.name).write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    r = run("demos", "export-lerobot", str(bad), "--out", str(tmp_path / "d"), "--no-video")
    assert r.returncode == 2 and "re-record" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
