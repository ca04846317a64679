"""The kernels a cpu-preset training step is made of, timed alone in PyTorch (the same
libtorch the policy crate links): matmul rate in fp32 and bf16, the backbone's forward +
backward (24 images of 128 x 128, channels 16/32/64, GroupNorm) in fp32 NCHW, fp32
channels-last and bf16 autocast, and one ghost stage's attention (batch 8, 4 heads of 12
channels, 401 queries, 801 keys) through SDPA's flash kernel and as explicit matmuls.
Used by results/bench/train.md to say which speed paths pay on this CPU.

    .venv/bin/python scripts/cpu_kernels.py --threads 1
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def best(fn, repeats=5, warmup=1):
    """min over repeats of (forward s, backward s) of fn() -> (forward, backward) thunks."""
    times = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        backward = fn()
        t1 = time.perf_counter()
        backward()
        t2 = time.perf_counter()
        if i >= warmup:
            times.append((t1 - t0, t2 - t1))
    return min(t[0] for t in times) * 1e3, min(t[1] for t in times) * 1e3


def conv_norm(cin, cout, k, stride):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.GroupNorm(min(max(cout // 4, 1), 8), cout))


class Block(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.c1, self.c2 = conv_norm(cin, cout, 3, stride), conv_norm(cout, cout, 3, 1)
        self.short = conv_norm(cin, cout, 1, stride) if stride != 1 or cin != cout else None

    def forward(self, x):
        y = self.c2(self.c1(x).relu())
        return (y + (self.short(x) if self.short is not None else x)).relu()


class Backbone(nn.Module):
    """The cpu preset's small ResNet (policy/src/act3d.rs, Backbone)."""

    def __init__(self, c=(16, 32, 64)):
        super().__init__()
        self.stem = conv_norm(3, c[0], 3, 2)
        self.l1, self.l2, self.l3 = Block(c[0], c[0], 1), Block(c[0], c[1], 2), Block(c[1], c[2], 2)

    def forward(self, x):
        a = self.l1(self.stem(x).relu())
        b = self.l2(a)
        return a, b, self.l3(b)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    print(f"{torch.get_num_threads()} threads, torch {torch.__version__}")
    for dtype in (torch.float32, torch.bfloat16):
        x, y = torch.randn(2048, 2048, dtype=dtype), torch.randn(2048, 2048, dtype=dtype)
        x @ y
        t = time.perf_counter()
        for _ in range(5):
            x @ y
        print(f"matmul 2048^3 {str(dtype):<15} {2 * 2048**3 / ((time.perf_counter() - t) / 5) / 1e9:7.1f} GFLOP/s")
    net = Backbone()
    images = torch.randn(24, 3, 128, 128)
    for label, channels_last, autocast in [("fp32 NCHW", False, False), ("fp32 channels-last", True, False),
                                           ("bf16 autocast NCHW", False, True)]:
        m = net.to(memory_format=torch.channels_last) if channels_last else net
        x = images.to(memory_format=torch.channels_last) if channels_last else images

        def step():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                outs = m(x)
            loss = sum(o.float().square().mean() for o in outs)
            return loss.backward

        f, b = best(step)
        print(f"backbone {label:<22} forward {f:7.1f} ms  backward {b:7.1f} ms")
    B, H, N, M, D = 8, 4, 401, 801, 12
    mask = torch.ones(B, 1, 1, M, dtype=torch.bool)
    mask[..., -21:] = False  # the padded instruction tokens

    def attention(kind):
        def step():
            q = torch.randn(B, N, H * D, requires_grad=True)
            k = torch.randn(B, M, H * D, requires_grad=True)
            v = torch.randn(B, M, H * D, requires_grad=True)
            split = lambda t: t.view(B, -1, H, D).transpose(1, 2)  # noqa: E731 - as the crate splits heads
            qs, ks, vs = split(q), split(k), split(v)
            if kind == "flash":
                o = F.scaled_dot_product_attention(qs, ks, vs, attn_mask=mask)
            else:
                s = (qs @ ks.transpose(-2, -1)) / D**0.5
                o = s.masked_fill(~mask, float("-inf")).softmax(-1) @ vs
            return o.square().sum().backward
        return step

    for kind in ("flash", "matmuls"):
        f, b = best(attention(kind))
        print(f"attention ({B}x{H} heads of {D}, {N} x {M}) {kind:<8} forward {f:7.1f} ms  backward {b:7.1f} ms")


if __name__ == "__main__":
    main()
