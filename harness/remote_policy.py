"""A policy in another process, over the policy protocol (docs/POLICY_PROTOCOL.md): one
framed msgpack request per macro step on a TCP connection. `harness eval --method remote
--policy-address HOST:PORT` evaluates whatever answers it (the crate's `policy-server`, or
a researcher's own server in any language), paired with the built-in methods.

Its rows are labelled "remote:METHOD" (plus "FACTOR=VALUE" for each inference setting the
server reports) with the checkpoint hash the handshake states. A server that dies, hangs
past the timeout or answers with an error turns the episode into a `policy_error` row;
the next episode connects again."""

from __future__ import annotations

import socket
import struct
import time

import msgpack
import numpy as np

from harness import results as store
from harness.evaluate import MacroAction, PolicyError, policy_inputs
from harness.text import FEATURES

PROTOCOL_VERSION = 1
MAX_FRAME_BYTES = 256 << 20  # as the crate's protocol.rs
DEFAULT_TIMEOUT_S = 300.0  # one reply; a paper-preset macro step on 2 cores takes ~1 s


def wire_array(a) -> dict:
    a = np.ascontiguousarray(a)
    dtype = {np.dtype(np.uint8): "uint8", np.dtype(np.float32): "float32", np.dtype(np.float64): "float64",
             np.dtype(np.bool_): "bool"}.get(a.dtype)
    if dtype is None:
        raise PolicyError(f"cannot send an array of dtype {a.dtype} (the protocol has uint8, float32, float64, bool)")
    return {"dtype": dtype, "shape": list(a.shape), "data": a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()}


def from_wire(d: dict) -> np.ndarray:
    try:
        dtype = {"uint8": "<u1", "float32": "<f4", "float64": "<f8", "bool": "?"}[d["dtype"]]
        return np.frombuffer(d["data"], dtype=dtype).reshape(d["shape"])
    except (KeyError, TypeError, ValueError) as e:
        raise PolicyError(f"reply holds a malformed array ({type(e).__name__}: {e})") from e


def parse_address(address: str) -> tuple[str, int]:
    host, sep, port = (address or "").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--policy-address {address!r}: expected HOST:PORT, e.g. 127.0.0.1:5555")
    return host, int(port)


class ServerError(PolicyError):
    """The server answered with an `error` reply: the connection is fine, the request was not."""


class RemoteConnection:
    """One framed msgpack connection; every failure raises PolicyError naming the address."""

    def __init__(self, address: str, timeout_s: float = DEFAULT_TIMEOUT_S):
        self.address, self.timeout_s = address, timeout_s
        host, port = parse_address(address)
        try:
            self.sock = socket.create_connection((host, port), timeout=min(timeout_s, 10.0))
        except OSError as e:
            raise PolicyError(f"no policy server at {address} ({e}); start one, e.g. "
                              f"`cargo run --release --bin policy-server -- --checkpoint DIR --listen {address}`") from e
        self.sock.settimeout(timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass

    def _recv(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("the server closed the connection")
            buf += chunk
        return bytes(buf)

    def call(self, request: dict) -> dict:
        """Send one request, return its reply; an `error` reply raises with its message."""
        try:
            payload = msgpack.packb(request, use_bin_type=True)
            self.sock.sendall(struct.pack(">I", len(payload)) + payload)
            (n,) = struct.unpack(">I", self._recv(4))
            if n > MAX_FRAME_BYTES:
                raise ConnectionError(f"reply frame of {n} bytes exceeds the protocol's limit")
            reply = msgpack.unpackb(self._recv(n), raw=False)
        except socket.timeout as e:
            raise PolicyError(f"policy server at {self.address}: no reply to {request.get('type')} within {self.timeout_s:.0f} s") from e
        except (OSError, ConnectionError, ValueError, msgpack.UnpackException) as e:
            raise PolicyError(f"policy server at {self.address}: {type(e).__name__}: {e}") from e
        if not isinstance(reply, dict) or "type" not in reply:
            raise PolicyError(f"policy server at {self.address}: a reply that is not a protocol message: {str(reply)[:200]}")
        if reply["type"] == "error":
            raise ServerError(f"policy server at {self.address}: {reply.get('message')}")
        return reply


class RemotePolicy:
    """The harness's policy interface (`reset`, `act`) over a RemoteConnection."""

    def __init__(self, address: str, timeout_s: float = DEFAULT_TIMEOUT_S):
        from harness.text import TextEncoder  # loads the model: not at import

        self.address, self.timeout_s = address, timeout_s
        self.conn = None
        self.encoder = TextEncoder()
        info = self._connect()
        self.info = info
        self.cameras = list(info["cameras"])
        self.image_size = int(info["image_size"])
        self.checkpoint_hash = str(info["checkpoint_hash"])
        label = f"remote:{info['method']}"
        for factor, value in sorted((info.get("settings") or {}).items()):
            label = store.arm_label(label, factor, value)
        self.method = label
        # what a results row records of a checkpoint (preset, training seed), from the handshake
        self.meta = {"config": {"preset": info.get("preset"), "training": {"seed": info.get("train_seed")}}}

    def _connect(self) -> dict:
        self.conn = RemoteConnection(self.address, self.timeout_s)
        try:
            reply = self.conn.call({"type": "hello", "protocol": PROTOCOL_VERSION})
            if reply["type"] != "hello" or reply.get("protocol") != PROTOCOL_VERSION:
                raise PolicyError(f"policy server at {self.address}: handshake answered {reply.get('type')} "
                                  f"protocol {reply.get('protocol')}, this harness speaks {PROTOCOL_VERSION}")
            info = reply["policy"]
            tokens = list(info.get("instruction_tokens") or [])
            if tokens and tuple(tokens) != (self.encoder.max_tokens, FEATURES):
                raise PolicyError(f"policy server at {self.address}: reads instruction tokens of shape {tuple(tokens)}, "
                                  f"the harness's text encoder ({self.encoder.name}) gives {(self.encoder.max_tokens, FEATURES)}")
            return info
        except Exception:
            self.conn.close()
            self.conn = None
            raise

    def _call(self, request: dict) -> dict:
        if self.conn is None:  # the last episode lost the server: try again
            info = self._connect()
            if str(info["checkpoint_hash"]) != self.checkpoint_hash:
                raise PolicyError(f"policy server at {self.address} now serves checkpoint {info['checkpoint_hash']}, "
                                  f"not {self.checkpoint_hash}; its rows would not pair")
        try:
            return self.conn.call(request)
        except ServerError:
            raise
        except PolicyError:  # the connection is lost or out of step: drop it
            self.conn.close()
            self.conn = None
            raise

    def reset(self, env, key) -> None:
        feats, mask = self.encoder.encode(env.unwrapped.instruction)
        self.instruction = (feats, mask)
        self.instruction_text = env.unwrapped.instruction
        self._call({"type": "reset", "sampling_seed": key.sampling_seed(), "instruction": self.instruction_text,
                    "episode": {"task": key.task, "variation": key.variation, "episode_index": key.episode_index, "seed": key.seed}})

    def act(self, observation: dict) -> MacroAction:
        obs = policy_inputs(observation, self.cameras, np.asarray(observation["proprio"], np.float64), *self.instruction)
        wire = {k: wire_array(v) for k, v in obs.items()}
        wire["instruction"] = self.instruction_text
        t = time.perf_counter()
        reply = self._call({"type": "act", "observation": wire})
        policy_s = time.perf_counter() - t  # what the executor waited: the server's time and the round trip
        if reply["type"] != "action":
            raise PolicyError(f"policy server at {self.address}: answered act with {reply['type']}")
        segment = reply.get("segment")
        ghosts = [{"positions": from_wire(g["positions"]).tolist(), "probabilities": list(g["probabilities"])}
                  for g in reply.get("ghosts") or []]
        return MacroAction(keypose=np.asarray(reply["keypose"], float), segment=None if segment is None else from_wire(segment).astype(float),
                           policy_s=policy_s, ghosts=ghosts or None)
