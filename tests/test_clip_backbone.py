"""CLIP's ResNet-50 trunk in the policy crate against an independent PyTorch implementation of
the same network on the same random weights, through scripts/convert_clip_weights.py (both
file forms CLIP checkpoints come in), and the converter's refusals of other architectures."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import chained_policy as cp

ROOT = Path(__file__).resolve().parents[1]
CONVERT = ROOT / "scripts" / "convert_clip_weights.py"
MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)


class Bottleneck(nn.Module):
    """CLIP's: strided by an average pool before conv3 and on the shortcut."""

    def __init__(self, cin, planes, stride):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(cin, planes, 1, bias=False), nn.BatchNorm2d(planes)
        self.conv2, self.bn2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False), nn.BatchNorm2d(planes)
        self.pool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3, self.bn3 = nn.Conv2d(planes, planes * 4, 1, bias=False), nn.BatchNorm2d(planes * 4)
        self.downsample = None
        if stride > 1 or cin != planes * 4:
            self.downsample = nn.Sequential()
            self.downsample.add_module("-1", nn.AvgPool2d(stride) if stride > 1 else nn.Identity())
            self.downsample.add_module("0", nn.Conv2d(cin, planes * 4, 1, bias=False))
            self.downsample.add_module("1", nn.BatchNorm2d(planes * 4))

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = torch.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(self.pool(y)))
        return torch.relu(y + (x if self.downsample is None else self.downsample(x)))


class Trunk(nn.Module):
    def __init__(self, layers=(3, 4, 6, 3), width=64):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(width // 2)
        self.conv2, self.bn2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False), nn.BatchNorm2d(width // 2)
        self.conv3, self.bn3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False), nn.BatchNorm2d(width)
        cin = width
        for k, blocks in enumerate(layers):
            planes = width * 2 ** k
            seq = []
            for i in range(blocks):
                seq.append(Bottleneck(cin, planes, 2 if (i == 0 and k > 0) else 1))
                cin = planes * 4
            setattr(self, f"layer{k + 1}", nn.Sequential(*seq))
        self.attnpool = nn.Linear(4, 4)  # stands in for CLIP's attention pooling: the converter drops it

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = torch.relu(self.bn2(self.conv2(y)))
        y = torch.relu(self.bn3(self.conv3(y)))
        out = [y]
        y = nn.functional.avg_pool2d(y, 2)
        for k in range(1, 5):
            y = getattr(self, f"layer{k}")(y)
            out.append(y)
        return out


class Clip(nn.Module):
    """A module whose state dict reads like a CLIP checkpoint's: visual.* (and text weights)."""

    def __init__(self, layers=(3, 4, 6, 3)):
        super().__init__()
        self.visual = Trunk(layers)
        self.token_embedding = nn.Embedding(10, 8)

    def forward(self, x):
        return tuple(self.visual(x))


def random_clip(seed=0, layers=(3, 4, 6, 3)) -> Clip:
    """Seeded weights and batch-norm statistics of sane size, so 16 residual blocks keep the
    activations near 1 and the comparison's absolute tolerance means something."""
    g = torch.Generator().manual_seed(seed)
    m = Clip(layers).eval()
    with torch.no_grad():
        for name, mod in m.named_modules():
            if isinstance(mod, nn.Conv2d):
                fan_in = mod.weight[0].numel()
                mod.weight.copy_(torch.randn(mod.weight.shape, generator=g) * (2.0 / fan_in) ** 0.5)
            elif isinstance(mod, nn.BatchNorm2d):
                c = mod.num_features
                small = name.endswith("bn3") or name.endswith("downsample.1")
                mod.weight.copy_(torch.rand(c, generator=g) * (0.3 if small else 1.0) + 0.2)
                mod.bias.copy_(torch.randn(c, generator=g) * 0.1)
                mod.running_mean.copy_(torch.randn(c, generator=g) * 0.1)
                mod.running_var.copy_(torch.rand(c, generator=g) + 0.5)
                mod.num_batches_tracked.fill_(7)
    return m


def clip_config():
    cfg = cp.default_config("smoke", "act3d_planner")
    cfg["backbone"]["kind"] = "clip_rn50"
    return cfg


def convert(src, out):
    return subprocess.run([sys.executable, str(CONVERT), str(src), "--out", str(out)], capture_output=True, text=True)


@pytest.mark.parametrize("form", ["state_dict", "torchscript"])
def test_crate_trunk_matches_pytorch_on_converted_weights(tmp_path, form):
    model = random_clip()
    src = tmp_path / "RN50.pt"
    if form == "torchscript":  # as the clip package ships RN50.pt
        torch.jit.trace(model, torch.zeros(1, 3, 64, 64)).save(str(src))
    else:  # as open_clip ships its weights
        torch.save({"state_dict": model.state_dict()}, src)
    out = tmp_path / "clip_rn50.safetensors"
    r = convert(src, out)
    assert r.returncode == 0, r.stderr
    assert "275 tensors" in r.stdout

    images = np.random.default_rng(3).integers(0, 256, size=(2, 64, 96, 3), dtype=np.uint8)
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    x = (x - torch.tensor(MEAN).view(1, 3, 1, 1)) / torch.tensor(STD).view(1, 3, 1, 1)
    with torch.no_grad():
        want = [t.numpy() for t in model.visual(x)]
    got = cp.backbone_features(clip_config(), images, weights=str(out))
    assert [g.shape for g in got] == [w.shape for w in want] == [(2, c, 32 >> i, 48 >> i) for i, c in enumerate([64, 256, 512, 1024, 2048])]
    for level, (g, w) in enumerate(zip(got, want)):
        diff = float(np.abs(g - w).max())
        assert 0.05 < float(np.abs(w).max()) < 100, f"level {level}: activations of size {np.abs(w).max()}: the test's weights are not sane"
        assert diff <= 1e-4, f"level {level} (stride {2 << level}): max |crate - PyTorch| = {diff}"
    # without the file, the seeded initialisation: other features (the weights were loaded)
    assert float(np.abs(cp.backbone_features(clip_config(), images)[4] - want[4]).max()) > 1e-2


def test_converter_refuses_other_architectures_naming_the_first_misfit(tmp_path):
    cases = {}
    rn101 = random_clip(layers=(3, 4, 23, 3)).state_dict()
    torch.save(rn101, tmp_path / "rn101.pt")
    cases["rn101.pt"] = "visual.layer3.10.bn1.bias"  # the first (sorted) tensor RN50 lacks
    vit = {"visual.conv1.weight": torch.zeros(768, 3, 32, 32), "visual.class_embedding": torch.zeros(768)}
    torch.save(vit, tmp_path / "vit.pt")
    cases["vit.pt"] = "visual.bn1.bias"  # the first RN50 tensor a ViT lacks
    shapes = random_clip().state_dict()
    shapes["visual.conv1.weight"] = torch.zeros(32, 3, 5, 5)
    torch.save(shapes, tmp_path / "shape.pt")
    cases["shape.pt"] = "visual.conv1.weight has shape [32, 3, 5, 5]"
    torch.save({"text_projection": torch.zeros(3)}, tmp_path / "text.pt")
    cases["text.pt"] = "not a CLIP checkpoint"
    (tmp_path / "truncated.pt").write_bytes((tmp_path / "shape.pt").read_bytes()[:5000])
    cases["truncated.pt"] = "cannot read it"
    cases["missing.pt"] = "no such file"
    for name, message in cases.items():
        out = tmp_path / f"{name}.safetensors"
        r = convert(tmp_path / name, out)
        assert r.returncode == 2 and message in r.stderr, (name, r.stderr)
        assert "Traceback" not in r.stderr and not out.exists(), name


def test_clip_trunk_needs_images_a_multiple_of_32():
    cfg = clip_config()
    cfg["image_size"] = 144
    with pytest.raises(ValueError, match="multiple of 32"):
        cp.validate_config(cfg)


def test_a_frozen_backbone_without_weights_refuses_to_train(tmp_path):
    """The paper preset freezes its CLIP trunk: without the converted weights it would train on
    random features, so training says what to pass instead (before reading any demo)."""
    cfg = cp.default_config("paper", "act3d_planner")
    assert cfg["backbone"]["kind"] == "clip_rn50" and cfg["backbone"]["frozen"]
    with pytest.raises(ValueError, match="backbone-weights"):
        cp.train(cfg, [str(tmp_path / "no_demos")], str(tmp_path / "ckpt"))
