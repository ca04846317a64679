"""The policy protocol end to end: the crate's `policy-server` binary (no Python in it)
serving a tiny trained checkpoint, the harness's RemotePolicy and `harness eval --method
remote`. The server's keyposes and segments are the in-process policy's, bit for bit; a
bad request gets an error reply and the server goes on; a server killed mid-episode
leaves a `policy_error` row, not a hung evaluation."""

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest

import chained_policy as cp

ROOT = Path(__file__).resolve().parents[1]
SERVER = ROOT / "target" / "release" / "policy-server"
HARNESS = [sys.executable, "-m", "harness.cli"]


@pytest.fixture(scope="module")
def server_binary():
    """Build (or find up to date) the server, as `make setup` does."""
    env = dict(os.environ, LIBTORCH_USE_PYTORCH="1")
    r = subprocess.run(["cargo", "build", "--release", "-q", "--bin", "policy-server", "--manifest-path", str(ROOT / "policy" / "Cargo.toml")],
                       capture_output=True, text=True, env=env, timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]
    return SERVER


@pytest.fixture(scope="module")
def checkpoint(demo_dir, tmp_path_factory):
    """A tiny chained_diffuser (a keypose and a segment per request)."""
    cfg = cp.default_config("smoke", "chained_diffuser")
    cfg["training"].update(steps=10, log_every=5, checkpoint_every=10)
    out = tmp_path_factory.mktemp("server") / "cd"
    cp.train(cfg, [str(demo_dir)], str(out))
    return out


class Server:
    def __init__(self, binary, checkpoint, *extra):
        self.proc = subprocess.Popen([str(binary), "--checkpoint", str(checkpoint), "--listen", "127.0.0.1:0", *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert line.startswith("listening on "), (line, self.proc.stderr.read()[-2000:] if self.proc.poll() is not None else "")
        self.address = line.split()[-1]

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=30)


@pytest.fixture
def server(server_binary, checkpoint):
    import torch  # the libtorch chained_policy runs on: the server's pool as large as this process's,
    # so their reductions add in the same order (bit-for-bit equality needs the same thread count)

    s = Server(server_binary, checkpoint, "--threads", str(torch.get_num_threads()))
    yield s
    s.stop()


def observation(sample: dict, cameras: list[str]) -> dict:
    from harness.evaluate import policy_inputs

    return policy_inputs(sample, cameras, sample["proprio"], sample["instruction_tokens"], sample["instruction_mask"])


def test_served_keyposes_and_segments_are_the_in_process_policys(server, checkpoint, demo_dir):
    from harness.remote_policy import RemotePolicy, from_wire, wire_array

    remote = RemotePolicy(server.address)
    local = cp.Policy.load(str(checkpoint))
    assert remote.method == "remote:chained_diffuser" and remote.checkpoint_hash == local.meta["weights_crc32"]
    assert remote.cameras == local.cameras and remote.image_size == local.image_size
    for i, sample in enumerate(cp.read_dataset(str(demo_dir))[:3]):
        obs = observation(sample, local.cameras)
        local.reseed(100 + i)
        want = local.act(obs)
        assert remote._call({"type": "reset", "sampling_seed": 100 + i})["type"] == "ready"
        got = remote._call({"type": "act", "observation": {k: wire_array(v) for k, v in obs.items()}})
        assert np.array_equal(np.asarray(got["keypose"]), want["keypose"])
        assert np.array_equal(from_wire(got["segment"]), want["segment"])
        assert got["timings"]["total_s"] > 0 and len(got["ghosts"]) == 3


def frame(sock, payload: bytes) -> dict:
    sock.sendall(struct.pack(">I", len(payload)) + payload)
    n = struct.unpack(">I", sock.recv(4, socket.MSG_WAITALL))[0]
    return msgpack.unpackb(sock.recv(n, socket.MSG_WAITALL))


def test_bad_requests_get_error_replies_and_the_server_goes_on(server, checkpoint, demo_dir):
    from harness.remote_policy import wire_array

    host, port = server.address.rsplit(":", 1)
    sock = socket.create_connection((host, int(port)), timeout=60)
    pack = lambda m: msgpack.packb(m, use_bin_type=True)  # noqa: E731
    before = frame(sock, pack({"type": "reset", "sampling_seed": 1}))
    assert before["type"] == "error" and "hello first" in before["message"]
    assert "protocol version 9" in frame(sock, pack({"type": "hello", "protocol": 9}))["message"]
    hello = frame(sock, pack({"type": "hello", "protocol": 1}))
    assert hello["type"] == "hello" and hello["policy"]["action"] == "keypose+segment"
    assert "bad request" in frame(sock, b"\xc1 not msgpack")["message"]
    assert "unknown variant" in frame(sock, pack({"type": "dance"}))["message"]
    obs = observation(cp.read_dataset(str(demo_dir))[0], hello["policy"]["cameras"])
    wire = {k: wire_array(v) for k, v in obs.items()}
    bad = frame(sock, pack({"type": "act", "observation": {**wire, "depth": wire_array(np.zeros((1, 2, 2), np.float32))}}))
    assert "depth: shape [1, 2, 2]" in bad["message"]
    nan = obs["depth"].copy()
    nan[0, 0, 0] = np.nan
    assert "non-finite" in frame(sock, pack({"type": "act", "observation": {**wire, "depth": wire_array(nan)}}))["message"]
    assert frame(sock, pack({"type": "act", "observation": wire}))["type"] == "action"  # still serving
    sock.close()
    assert server.proc.poll() is None


class KillingProxy:
    """A TCP relay in front of the server that SIGKILLs it when the first `act` request
    arrives, before passing it on: the evaluation's server dies inside an episode, with the
    episode reset and a macro step's reply awaited."""

    def __init__(self, server: Server):
        self.server, self.killed = server, threading.Event()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self.listener.getsockname()[1]}"
        threading.Thread(target=self.accept, daemon=True).start()

    def accept(self):
        while True:
            client, _ = self.listener.accept()
            try:
                host, port = self.server.address.rsplit(":", 1)
                upstream = socket.create_connection((host, int(port)), timeout=5)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)  # the relay waits as long as the client does
            threading.Thread(target=self.requests, args=(client, upstream), daemon=True).start()
            threading.Thread(target=self.relay, args=(upstream, client), daemon=True).start()

    @staticmethod
    def relay(src, dst):
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            s.close()

    def requests(self, client, upstream):
        try:
            while header := client.recv(4, socket.MSG_WAITALL):
                body = client.recv(struct.unpack(">I", header)[0], socket.MSG_WAITALL)
                if msgpack.unpackb(body)["type"] == "act":
                    self.server.proc.send_signal(signal.SIGKILL)
                    self.killed.set()
                    break
                upstream.sendall(header + body)
        except OSError:
            pass
        for s in (upstream, client):
            s.close()


def test_an_eval_against_a_server_killed_mid_episode_records_policy_errors_and_ends(server, tmp_path):
    """Two episodes of close_door: the server dies on the first macro step's request, so
    episode 0 fails there and episode 1 finds no server; both rows are policy_error, and the
    evaluation ends."""
    proxy = KillingProxy(server)
    results = tmp_path / "r.sqlite"
    r = subprocess.run(HARNESS + ["eval", "--task", "close_door", "--method", "remote", "--policy-address", proxy.address,
                                  "--policy-timeout", "60", "--episodes", "2", "--seed-start", "0", "--results", str(results), "--json"],
                       capture_output=True, text=True, timeout=900, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["method"] == "remote:chained_diffuser" and summary["episodes"] == 2 and proxy.killed.is_set()
    assert summary["failures"] == {"policy_error": 2}
    from harness import results as store

    rows = sorted(store.rows(str(results)), key=lambda row: row["episode_index"])
    assert rows[0]["macro_steps"] == 0 and "closed the connection" in rows[0]["failure_detail"]
    assert rows[1]["failure_detail"].startswith("reset: ") and rows[1]["macro_steps"] == 0  # no server to start it
    assert rows[0]["preset"] == "smoke" and rows[0]["train_seed"] == 0


def test_eval_remote_refuses_what_it_cannot_use(server):
    r = subprocess.run(HARNESS + ["eval", "--task", "close_door", "--method", "remote", "--episodes", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--policy-address HOST:PORT" in r.stderr
    r = subprocess.run(HARNESS + ["eval", "--task", "close_door", "--method", "remote", "--policy-address", "127.0.0.1:1", "--episodes", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "no policy server at 127.0.0.1:1" in r.stderr
