"""Convert a CLIP ResNet-50 checkpoint into the backbone weights `harness train` loads.

    python scripts/convert_clip_weights.py RN50.pt --out weights/clip_rn50.safetensors
    harness train ... --preset paper --set backbone.kind=clip_rn50 --set backbone.frozen=true \\
        --backbone-weights weights/clip_rn50.safetensors

Reads the checkpoint as the `clip` package distributes it (a TorchScript archive, e.g.
RN50.pt) or as `open_clip` does (a plain state dict, optionally under "state_dict"), keeps
the visual trunk (`visual.*` without the attention pooling, which the policy does not use,
and without batch norm's `num_batches_tracked`), checks every tensor's name and shape
against the policy crate's own CLIP ResNet-50 layout (`chained_policy.backbone_layout`),
and writes the tensors as float32 under `backbone.<name>` in a safetensors file. A file of
another architecture (ResNet-101, a ViT, not CLIP at all) is refused, naming the first
tensor that does not fit and its shape. Nothing is downloaded: get the weights where the
`clip` or `open_clip` package gets them (README, "The paper's image encoder").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

PREFIX = "visual."
SKIPPED = ("visual.attnpool.",)


class ConversionError(ValueError):
    pass


def read_state_dict(path: Path) -> dict:
    """The tensors of a TorchScript archive or of a torch.save'd state dict."""
    import torch

    if not path.is_file():
        raise ConversionError(f"{path}: no such file")
    errors = []
    try:
        return dict(torch.jit.load(str(path), map_location="cpu").state_dict())
    except Exception as e:  # noqa: BLE001 - not a TorchScript archive: try a plain state dict
        errors.append(f"as TorchScript: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - said with the file's name
        errors.append(f"as a state dict: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
        raise ConversionError(f"{path}: cannot read it ({'; '.join(errors)}); expected CLIP's RN50.pt or an open_clip state dict")
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ConversionError(f"{path}: holds a {type(obj).__name__}, not a state dict of tensors")
    return obj


def visual_trunk(state: dict, path: Path) -> dict:
    """`visual.*` tensors without the attention pooling and num_batches_tracked, by their
    name inside the trunk (`conv1.weight`, `layer1.0.bn1.bias`, ...)."""
    state = {k.removeprefix("module."): v for k, v in state.items()}
    trunk = {k[len(PREFIX):]: v for k, v in state.items()
             if k.startswith(PREFIX) and not k.startswith(SKIPPED) and not k.endswith(".num_batches_tracked")}
    if not trunk:
        some = ", ".join(sorted(state)[:3])
        raise ConversionError(f"{path}: no '{PREFIX}*' tensors (first keys: {some}): not a CLIP checkpoint")
    return trunk


def check_layout(trunk: dict, layout: list, path: Path) -> None:
    """Every name of `layout` present with its shape, nothing else: else the first misfit."""
    want = {name: list(shape) for name, shape in layout}
    for name, shape in layout:
        if name not in trunk:
            raise ConversionError(f"{path}: lacks {PREFIX}{name} (CLIP ResNet-50 has it, shape {list(shape)}): not an RN50 checkpoint")
        got = list(trunk[name].shape)
        if got != list(shape):
            raise ConversionError(f"{path}: {PREFIX}{name} has shape {got}, CLIP ResNet-50's is {list(shape)}: another architecture")
    extra = sorted(set(trunk) - set(want))
    if extra:
        raise ConversionError(f"{path}: {PREFIX}{extra[0]} (shape {list(trunk[extra[0]].shape)}) is not part of CLIP ResNet-50 "
                              f"({len(extra)} such tensors): another architecture (e.g. RN101 has more layer3 blocks)")


def convert(src: Path, out: Path) -> dict:
    import torch
    from safetensors.torch import save_file

    import chained_policy as cp

    cfg = cp.default_config("paper", "act3d_planner")
    cfg["backbone"]["kind"] = "clip_rn50"
    layout = cp.backbone_layout(cfg)
    trunk = visual_trunk(read_state_dict(src), src)
    check_layout(trunk, layout, src)
    tensors = {f"backbone.{name}": trunk[name].detach().to(torch.float32).contiguous() for name, _ in layout}
    bad = [n for n, t in tensors.items() if not bool(torch.isfinite(t).all())]
    if bad:
        raise ConversionError(f"{src}: {bad[0]} holds NaN or infinite values ({len(bad)} such tensors)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    save_file(tensors, str(tmp), metadata={"source": src.name, "architecture": "clip_rn50"})
    tmp.replace(out)  # a killed conversion leaves no half-written weights under the real name
    return {"out": str(out), "tensors": len(tensors), "parameters": sum(t.numel() for t in tensors.values())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path, help="CLIP RN50 checkpoint: RN50.pt (TorchScript) or an open_clip state dict")
    p.add_argument("--out", type=Path, required=True, help="safetensors file to write")
    args = p.parse_args(argv)
    try:
        r = convert(args.checkpoint, args.out)
    except ConversionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {r['out']}: {r['tensors']} tensors, {r['parameters'] / 1e6:.1f} M values")
    return 0


if __name__ == "__main__":
    sys.exit(main())
