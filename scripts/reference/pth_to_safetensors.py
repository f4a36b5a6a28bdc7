#!/usr/bin/env python3
"""Converts a checkpoint of the OC-STORM reference saved with `torch.save` into safetensors, for
`octorm import-reference`.

    python scripts/reference/pth_to_safetensors.py runs/pong/ckpt/agent_100000.pth agent.safetensors
    octorm import-reference --config atari/pong.toml --reference agent.safetensors --out runs/pong-ref
    octorm eval --checkpoint runs/pong-ref

The reference's `train.py` saves `agent.state_dict()`: the world model's tensors under
`world_model.` and the actor-critic's under `actor_critic.`, which is what `--reference` takes.
A dict that holds the state dict under one key (`state_dict`, `model`, `agent`, `network`) is
unwrapped, or name the key with `--key`. Every tensor is written under its own name, unchanged
(octorm's name map does the rest; integer buffers such as batch norm's `num_batches_tracked`
are written and ignored). Nothing is imported from the reference: only torch and safetensors.

Needs torch and safetensors:
    python -m venv /tmp/refenv && /tmp/refenv/bin/pip install torch safetensors
"""

import argparse
import sys
from pathlib import Path

WRAPPERS = ["state_dict", "model", "agent", "network"]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("input", type=Path, help="a file saved with torch.save")
    p.add_argument("output", type=Path, help="the safetensors file to write")
    p.add_argument("--key", help="the key of a wrapping dict that holds the state dict")
    return p.parse_args()


def state_dict(torch, obj, key, path):
    def is_state_dict(d):
        return isinstance(d, dict) and d and all(torch.is_tensor(v) for v in d.values())

    if key is not None:
        if not isinstance(obj, dict) or key not in obj:
            top = sorted(obj) if isinstance(obj, dict) else type(obj).__name__
            sys.exit(f"{path}: no key {key!r} (it holds {top})")
        obj = obj[key]
    if is_state_dict(obj):
        return obj
    if isinstance(obj, dict):
        for k in WRAPPERS:
            if is_state_dict(obj.get(k)):
                print(f"{path}: the state dict under {k!r}")
                return obj[k]
        sys.exit(
            f"{path}: not a state dict (a dict of tensors); its keys are {sorted(obj)[:20]}: "
            f"name the one that holds it with --key"
        )
    sys.exit(f"{path}: holds a {type(obj).__name__}, not a state dict; save model.state_dict()")


def main():
    args = parse_args()
    import torch
    from safetensors.torch import save_file

    if not args.input.is_file():
        sys.exit(f"{args.input}: no such file")
    obj = torch.load(args.input, map_location="cpu", weights_only=True)
    sd = state_dict(torch, obj, args.key, args.input)
    tensors = {name: t.detach().contiguous().clone() for name, t in sd.items()}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(args.output), metadata={"source": args.input.name})
    floats = sum(1 for t in tensors.values() if t.dtype.is_floating_point)
    print(f"wrote {args.output}: {len(tensors)} tensors ({floats} float)")


if __name__ == "__main__":
    main()
