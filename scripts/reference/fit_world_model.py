#!/usr/bin/env python3
"""Fits the OC-STORM reference's world model (PyTorch) to a replay exported by octorm, on the
very batches octorm's own fit used, and logs what octorm's `wm_probe` logs.

    OCTORM_PROBE_EXPORT=/tmp/probe OCTORM_PROBE_METRICS=/tmp/probe/octorm.jsonl \
        cargo run --release --example wm_probe -- RUN_DIR 2000 1e-4
    python scripts/reference/fit_world_model.py --reference-src /path/to/OC-STORM \
        --data /tmp/probe --metrics /tmp/probe/reference.jsonl
    octorm plot /tmp/probe/octorm.jsonl /tmp/probe/reference.jsonl --out /tmp/probe/plots

The reference is not on PyPI and is not part of octorm: give a checkout of
github.com/weipu-zhang/OC-STORM with --reference-src (checked at 90a6c28). Nothing of it is
copied here; its classes are imported and driven from outside:

- its `WorldModel.update` runs unchanged (its losses, Adam at the given learning rate, clipping
  at 1000). Mixed precision is switched off, since it is written for CUDA and this is a CPU.
- the object encoder and decoder it builds for 2048-wide Cutie features are rebuilt, with its
  own classes and widths, for the exported features' width.
- the reward head's output is read through a forward hook, decoded with the reference's own
  two-hot decoder, and scored as octorm's `RewardProbe` does: on the steps with a non-zero
  reward, the mean absolute error and the share with the right sign, pooled over 100 updates.

`--modules objects` fits `agents/vector` (objects only), `--modules both` fits
`agents/vector_visual` (objects + frames). Sizes are the reference's (transformer 256 wide,
2 layers, 4 heads; 16 x 16 object latents; for frames 32 stem channels and a 32 x 32 latent);
give octorm the same ones through `OCTORM_PROBE_SET` for a like-for-like fit.

Needs torch, numpy, einops and colorama (the reference's imports):
    python -m venv /tmp/refenv && /tmp/refenv/bin/pip install torch numpy einops colorama
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from reference_cpu import fp32


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference-src", required=True, type=Path, help="OC-STORM checkout")
    p.add_argument("--data", required=True, type=Path, help="OCTORM_PROBE_EXPORT directory")
    p.add_argument("--metrics", required=True, type=Path, help="metrics.jsonl to write")
    p.add_argument("--modules", choices=["objects", "both"], default="objects")
    p.add_argument("--lr", type=float, default=None, help="default: the exported run's")
    p.add_argument("--steps", type=int, default=None, help="default: all exported updates")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=100)
    return p.parse_args()


def load(data: Path):
    meta = json.loads((data / "probe.json").read_text())
    arrays = {
        name: np.load(data / f"{name}.npy")
        for name in ["frames", "objects", "actions", "rewards", "terminations", "starts"]
    }
    return meta, arrays


class Scalars:
    """The `logger` the reference's `update` takes: keeps the last value of every name."""

    def __init__(self):
        self.values = {}

    def log(self, name, value):
        if value is not None:
            self.values[name] = float(value)


def probe(predicted, real):
    """octorm's RewardProbe.measure: (events, summed error, right signs, quiet sum, quiet n)."""
    ev = real != 0
    right = (np.sign(predicted[ev]) == np.sign(real[ev])) & (predicted[ev] != 0)
    return (
        int(ev.sum()),
        float(np.abs(predicted[ev] - real[ev]).sum()),
        int(right.sum()),
        float(np.abs(predicted[~ev]).sum()),
        int((~ev).sum()),
    )


def main():
    args = parse_args()
    sys.path.insert(0, str(args.reference_src.resolve()))
    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    meta, a = load(args.data)
    if meta["multi_binary"]:
        action_dims = [2] * meta["num_actions"]
    else:
        action_dims = [meta["num_actions"]]
    k, d = meta["num_objects"], meta["obj_dim"]
    if args.modules == "objects":
        from agents.vector import world_model as ref
    else:
        from agents.vector_visual import world_model as ref

    wm = ref.WorldModel(
        action_dims=action_dims,
        num_objects=k,
        latent_width=16,
        transformer_max_length=64,
        transformer_hidden_dim=256,
        transformer_num_layers=2,
        transformer_num_heads=4,
    )
    # The object encoder and decoder for this width of feature (the reference's are 2048 wide).
    if args.modules == "objects":
        wm.encoder = ref.Encoder(in_dim=d, out_dim=256)
    else:
        wm.state_encoder = ref.Encoder(in_dim=d, out_dim=256)
    wm.state_decoder = ref.Decoder(in_dim=256, out_dim=d)
    fp32(torch, wm)
    lr = args.lr if args.lr is not None else meta["learning_rate"]
    wm.optimizer = torch.optim.Adam(wm.parameters(), lr=lr)

    captured = {}
    wm.reward_decoder.register_forward_hook(lambda m, i, o: captured.__setitem__("logits", o))

    starts = a["starts"]
    steps = min(args.steps or len(starts), len(starts))
    t = meta["batch_length"]
    offsets = np.arange(t)
    objects = torch.from_numpy(a["objects"])
    frames = torch.from_numpy(a["frames"])
    actions = torch.from_numpy(a["actions"])
    rewards = torch.from_numpy(a["rewards"])
    terminations = torch.from_numpy(a["terminations"])

    args.metrics.parent.mkdir(parents=True, exist_ok=True)
    out = args.metrics.open("w")
    pooled = [0, 0.0, 0, 0.0, 0]
    started = time.perf_counter()
    for step in range(1, steps + 1):
        idx = torch.from_numpy(starts[step - 1][:, None] + offsets)  # [B, T]
        state = objects[idx]  # [B, T, K, D]
        action = actions[idx].unsqueeze(-1)  # [B, T, 1]: one discrete action dimension
        if meta["multi_binary"]:
            # octorm stores a multi-binary action as the bits of one integer, lowest bit first.
            bits = torch.arange(meta["num_actions"])
            action = (actions[idx].unsqueeze(-1) >> bits) & 1
        reward = rewards[idx]
        termination = terminations[idx]
        logger = Scalars()
        if args.modules == "objects":
            wm.update(state, action, reward, termination, logger=logger)
        else:
            # [B, T, S, S, 3] u8 -> [B, T, 3, S, S] in [0, 1], as octorm's batch holds frames.
            obs = frames[idx].permute(0, 1, 4, 2, 3).float() / 255.0
            wm.update(state, obs, action, reward, termination, logger=logger)
        with torch.no_grad():
            predicted = wm.symlog_twohot_loss_func.decode(captured["logits"].float())
        for i, v in enumerate(probe(predicted.numpy().ravel(), reward.numpy().ravel())):
            pooled[i] += v
        if step % args.log_every == 0:
            line = {"kind": "train", "step": step}
            v = logger.values
            line["world_model/total_loss"] = v.get("WorldModel/total_loss")
            line["world_model/reward_loss"] = v.get("WorldModel/reward_loss")
            line["world_model/termination_loss"] = v.get("WorldModel/termination_loss")
            rec = v.get("WorldModel/state_reconstruction_loss", v.get("WorldModel/reconstruction_loss"))
            line["world_model/reconstruction_objects_loss"] = rec
            if args.modules == "both":
                line["world_model/reconstruction_visual_loss"] = v.get("WorldModel/obs_reconstruction_loss")
            events, err, right, quiet, quiet_n = pooled
            if events:
                line["world_model/reward_events"] = events
                line["world_model/reward_event_error"] = err / events
                line["world_model/reward_event_sign_accuracy"] = right / events
                line["world_model/reward_quiet_magnitude"] = quiet / max(quiet_n, 1)
            line["train/seconds_world_model"] = (time.perf_counter() - started) / step
            out.write(json.dumps(line) + "\n")
            out.flush()
            print(
                f"{step:5} total {line['world_model/total_loss']:.3f} rew {line['world_model/reward_loss']:.3f}"
                + (
                    f" | events {events} err {err / events:.2f} sign {right / events:.2f}"
                    if events
                    else ""
                ),
                flush=True,
            )
            pooled = [0, 0.0, 0, 0.0, 0]
    out.close()


if __name__ == "__main__":
    main()
