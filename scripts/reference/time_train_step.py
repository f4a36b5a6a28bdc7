#!/usr/bin/env python3
"""Times the OC-STORM reference's (PyTorch) amortised train step on the CPU, part by part, in the
shapes of `octorm bench train-step`, and prints the table octorm prints.

    python scripts/reference/time_train_step.py --reference-src /path/to/OC-STORM \
        --case cpu-both-k2,cpu-visual --threads 2
    octorm bench train-step cpu-both-k2 cpu-visual      # the same table, from octorm

The reference is not on PyPI and is not part of octorm: give a checkout of
github.com/weipu-zhang/OC-STORM with --reference-src (checked at 90a6c28). Nothing of it is
copied here; its classes are imported and driven from outside, as its `train.py` drives them:

- the agent is the config's (`agents/vector_visual`, `agents/visual` or `agents/vector` `Agent`),
  built with the sizes its `configs/atari_vector_visual.py`, `atari_visual.py` or `atari_vector.py`
  give (read from those files' dataclass defaults: transformer 256 wide, 2 layers, 4 heads,
  max length 64; 16 x 16 object latents; policy 3 x 512; batch length 32, imagination context 4,
  horizon 16, acting context 8), with 18 actions and K objects of 2048-wide features.
- the replay is its own buffer class (`utils/replay_buffer.py`), filled with max(4 x batch
  length, 1000) random steps: frames uniform in [0, 1] (stored as u8, as it stores them), object
  features N(0, 1), random actions, reward 1 with probability 0.05, a termination every 200 steps.
- the train step is its own `Agent.update(replay, ...)`, called 4 times per timed cycle (its
  `ppo_ratio` = 4: every 4th call imagines 4 x B trajectories and runs 4 actor-critic updates,
  one per B-slice, with its importance ratio against the imagining actor). The parts are timed by
  wrapping, on the instances, the methods `Agent.update` calls:
    world_model_update  = `replay.sample(batch_size, batch_length)` + `WorldModel.update`
    imagination         = `replay.sample(4 B, imagine_context_length)` + `WorldModel.imagine_data`
                          (context encoded, fed step by step through its KV cache, then the
                          horizon: `ActorCritic.sample_with_log_prob` + `predict_next` per step)
    actor_critic_update = one `ActorCritic.update` (mean of the 4 in a cycle)
    amortised_train_step = wall time of the 4 `Agent.update` calls / 4
  which are the boundaries octorm's `train_step` times (its world-model part includes sampling
  the batch, its imagination part sampling the contexts).
- the policy sample step is its own `Agent.sample_policy(context_state, context_action)` as
  `train.py` calls it, with the context deques full (eval_context_length + 1 observations,
  eval_context_length actions): it re-encodes the whole context, runs the transformer over it and
  samples the actor. Segmentation / the feature extractor is not timed (it is not in octorm's
  figure either).
- a logger that discards what it is given is passed where `train.py` passes its tensorboard
  logger, so the reference computes its logged statistics (`.item()`s etc.) as in training; the
  tensorboard writes themselves are not timed.

What this changes in the reference to run it on a CPU (all from outside, in this process only):
- mixed precision off: `use_amp = False`, `amp_tensor_dtype = float32` on the world model and the
  actor-critic (it is written for bf16 autocast on CUDA), their `GradScaler`s replaced by disabled
  ones; everything runs in fp32. Its optimisers (Adam, lr 1e-4 / 3e-5 eps 1e-5), losses and
  gradient clipping (1000 / 100) run unchanged.
- it hard-codes CUDA in places (`torch.zeros/empty(..., device="cuda")` for its imagination
  buffers, KV caches, lambda returns and replay; `.cuda()` on a few tensors): `torch.zeros` and
  `torch.empty` are wrapped to put a "cuda" device on the CPU, and `Tensor.cuda` returns the
  tensor itself. Nothing else is touched.
- `tqdm` (imported by its `agent.py`, unused by what is timed) is stubbed if it is not installed.

Where octorm's bench cases differ from the reference's configs (the script uses octorm's):
- batch_size / imagine_batch_size: the reference's configs say 32 and 512 (paper-both-k2's
  shape); the cpu-* cases use 16 and 128 (world-model batch 16 x 32, imagination 4 x 128 = 512
  trajectories, actor-critic updates on 128-wide slices).
- K = 2 is fixed here; the reference takes K from its per-game table (configs/atari_object_info.py).
- cpu-visual runs the reference's `agents/visual` (its STORM): a plain temporal transformer of 2
  blocks (no spatial blocks), ReLU stem, MLP reward/termination heads and a concatenating KV cache.
  octorm's `modules = "visual"` builds the same model (`world_model.backbone = "storm"`, the
  default for visual only); before that key, octorm ran the spatial-temporal model with one
  visual token there (`"spatial_temporal"`), two more attention blocks per layer and
  query-token heads, which its older figures for this case measured.

Needs torch, numpy, einops and colorama (the reference's imports; tqdm optional):
    python -m venv /tmp/refenv && /tmp/refenv/bin/pip install torch numpy einops colorama
"""

import argparse
import ast
import collections
import functools
import importlib
import random
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from reference_cpu import fp32, run_on_cpu, stub_tqdm

# octorm's bench cases (src/train/bench.rs): modules, K, batch_size, imagine_batch_size.
CASES = {
    "cpu-both-k2": ("both", 2, 16, 128, "the reference's cpu shape, objects + visual, K = 2"),
    "cpu-visual": ("visual", 0, 16, 128, "the reference's cpu shape, visual only (STORM)"),
    "cpu-objects-k2": ("objects", 2, 16, 128, "the reference's cpu shape, objects only, K = 2"),
    "paper-both-k2": ("both", 2, 32, 512, "the paper's shape, objects + visual, K = 2"),
}
# What octorm's bench takes from its config defaults; checked against the reference's configs.
OCTORM = {
    "batch_length": 32,
    "imagine_context_length": 4,
    "imagine_batch_length": 16,
    "eval_context_length": 8,
    "object_feature_dim": 2048,
}
CONFIG = {"both": "atari_vector_visual", "visual": "atari_visual", "objects": "atari_vector"}
AGENT = {"both": "agents.vector_visual.agent", "visual": "agents.visual.agent", "objects": "agents.vector.agent"}
NUM_ACTIONS = 18
# Timed policy sample steps, at least (as octorm bench train-step times them).
POLICY_STEPS = 30
IMAGE = 64
PARTS = [
    "world_model_update",
    "imagination",
    "actor_critic_update",
    "amortised_train_step",
    "policy_sample_step",
]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference-src", required=True, type=Path, help="OC-STORM checkout")
    p.add_argument(
        "--case",
        action="append",
        help=f"one of {', '.join(CASES)} (repeatable or comma list; default: all)",
    )
    p.add_argument("--reps", type=int, default=2, help="timed schedule cycles (median)")
    p.add_argument("--warmup", type=int, default=1, help="untimed schedule cycles first")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    names = [n.strip() for c in (args.case or [",".join(CASES)]) for n in c.split(",") if n.strip()]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        p.error(f"unknown case(s) {unknown} (known: {', '.join(CASES)})")
    args.case = names
    return args


def config_defaults(src: Path, name: str):
    """The literal dataclass defaults of configs/<name>.py, read without importing it (it imports
    the env, gymnasium and Cutie): {"WorldModelParams": {...}, "PolicyParams": {...}, "Params": {...}}."""
    tree = ast.parse((src / "configs" / f"{name}.py").read_text())
    out = {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name in ("WorldModelParams", "PolicyParams", "Params"):
            fields = {}
            for stmt in node.body:
                if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and stmt.value is not None:
                    try:
                        fields[stmt.target.id] = ast.literal_eval(stmt.value)
                    except ValueError:
                        pass  # int(1e5), field(...): not needed here
            out[node.name] = fields
    return out


def cpu_model():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"


class DiscardLogger:
    """Stands in for train.py's tensorboard logger."""

    def log(self, name, value):
        pass


class Timings:
    """Wraps instance methods so each call's seconds go under a label."""

    def __init__(self):
        self.seconds = collections.defaultdict(list)

    def wrap(self, obj, name, label):
        fn = getattr(obj, name)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            started = time.perf_counter()
            out = fn(*args, **kwargs)
            key = label(*args, **kwargs) if callable(label) else label
            self.seconds[key].append(time.perf_counter() - started)
            return out

        setattr(obj, name, timed)

    def take(self):
        out, self.seconds = self.seconds, collections.defaultdict(list)
        return out


def build(torch, src: Path, modules: str, k: int):
    cfg = config_defaults(src, CONFIG[modules])
    wm_p, pol_p, p = cfg["WorldModelParams"], cfg["PolicyParams"], cfg["Params"]
    import importlib

    Agent = importlib.import_module(AGENT[modules]).Agent
    kwargs = dict(
        action_dims=[NUM_ACTIONS],
        num_objects=k if modules != "visual" else -1,  # the visual config passes its -1 placeholder
        latent_width=p["latent_width"],
        transformer_max_length=wm_p["transformer_max_length"],
        transformer_hidden_dim=wm_p["transformer_hidden_dim"],
        transformer_num_layers=wm_p["transformer_num_layers"],
        transformer_num_heads=wm_p["transformer_num_heads"],
        policy_num_layers=pol_p["num_layers"],
        policy_hidden_dim=pol_p["hidden_dim"],
        gamma=pol_p["gamma"],
        lambd=pol_p["lambd"],
        entropy_coef=pol_p["entropy_coef"],
    )
    if modules == "visual":
        kwargs["input_channels"] = 3
    agent = Agent(**kwargs)  # on the CPU: no .cuda()
    fp32(torch, agent.world_model)
    fp32(torch, agent.actor_critic)
    return agent, cfg


def random_observation(torch, modules, k, obj_dim):
    """One step's observation as the reference's feature extractor hands it over."""
    frame = torch.rand(3, IMAGE, IMAGE)
    state = torch.randn(k, obj_dim)
    if modules == "both":
        return (state, frame)
    return frame if modules == "visual" else state


def filled_replay(torch, modules, k, obj_dim, steps):
    from utils import replay_buffer as rb

    common = dict(action_dim=1, num_envs=1, max_length=steps, warmup_length=0, store_on_gpu=True)
    if modules == "both":
        replay = rb.ReplayBufferVectorPlusVisual(state_shape=(k, obj_dim), obs_shape=(3, IMAGE, IMAGE), **common)
    elif modules == "visual":
        replay = rb.VisualReplayBuffer(obs_shape=(3, IMAGE, IMAGE), **common)
    else:
        replay = rb.ReplayBuffer(obs_shape=(k, obj_dim), **common)
    episode = 1
    for i in range(steps):
        action = np.array([random.randrange(NUM_ACTIONS)], dtype=np.int32)
        reward = 1.0 if random.random() < 0.05 else 0.0
        terminated = i % 200 == 199
        replay.append(random_observation(torch, modules, k, obj_dim), action, reward, terminated, episode)
        episode += terminated
    return replay


def run_case(torch, args, name):
    modules, k, batch_size, imagine_batch_size, _ = CASES[name]
    agent, cfg = build(torch, args.reference_src, modules, k)
    p = cfg["Params"]
    batch_length = p["batch_length"]
    ctx, horizon = p["imagine_context_length"], p["imagine_batch_length"]
    eval_ctx, obj_dim = p["eval_context_length"], p["object_feature_dim"]
    n = agent.ppo_ratio
    replay = filled_replay(torch, modules, k, obj_dim, max(batch_length * 4, 1000))
    logger = DiscardLogger()

    timings = Timings()
    timings.wrap(
        replay,
        "sample",
        lambda size, length: "wm_sample" if (size, length) == (batch_size, batch_length) else "imagine_sample",
    )
    timings.wrap(agent.world_model, "update", "wm_update")
    timings.wrap(agent.world_model, "imagine_data", "imagine_data")
    timings.wrap(agent.actor_critic, "update", "ac_update")

    rows = collections.defaultdict(list)
    for cycle in range(args.warmup + max(args.reps, 1)):
        timings.take()
        started = time.perf_counter()
        for _ in range(n):
            agent.update(replay, 1, batch_size, batch_length, imagine_batch_size, ctx, horizon, logger)
        wall = time.perf_counter() - started
        s = timings.take()
        assert len(s["imagine_data"]) == 1 and len(s["ac_update"]) == n and len(s["wm_update"]) == n, s.keys()
        if cycle < args.warmup:
            continue
        rows["world_model_update"].append((sum(s["wm_sample"]) + sum(s["wm_update"])) / n)
        rows["imagination"].append(sum(s["imagine_sample"]) + sum(s["imagine_data"]))
        rows["actor_critic_update"].append(sum(s["ac_update"]) / n)
        rows["amortised_train_step"].append(wall / n)
        rows["wm_sample"].append(sum(s["wm_sample"]) / n)
        rows["imagine_sample"].append(sum(s["imagine_sample"]))

    # The policy's sample step as train.py runs it (context deques as long as there).
    context_state = collections.deque(maxlen=eval_ctx + 1)
    context_action = collections.deque(maxlen=eval_ctx)
    fill = eval_ctx + 4 + args.warmup
    # At least POLICY_STEPS timed steps: a step takes milliseconds, and the median of two
    # (as many as --reps) swung by 30 % between runs.
    for i in range(fill + max(args.reps, POLICY_STEPS)):
        context_state.append(random_observation(torch, modules, k, obj_dim))
        started = time.perf_counter()
        if len(context_action) == 0:  # an episode's first step: a NOOP, no history yet
            action = np.zeros(1, dtype=np.int32)
        else:
            action = agent.sample_policy(context_state, context_action, greedy=False)
        if i >= fill:
            rows["policy_sample_step"].append(time.perf_counter() - started)
        context_action.append(action)

    medians = {part: statistics.median(v) * 1e3 for part, v in rows.items()}
    shape = dict(
        batch_size=batch_size,
        batch_length=batch_length,
        n=n,
        imagine_batch_size=imagine_batch_size,
        horizon=horizon,
        ctx=ctx,
        eval_ctx=eval_ctx,
    )
    return medians, shape, cfg


def main():
    args = parse_args()
    src = args.reference_src.resolve()
    sys.path.insert(0, str(src))
    stub_tqdm()
    # Its constructors build CUDA GradScalers, which warn (deprecated; no CUDA) before fp32() replaces them.
    warnings.filterwarnings("ignore", message=r".*GradScaler.*")
    import torch

    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    run_on_cpu(torch)
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, CPU: {cpu_model()}")
    print(f"# reference: {src}")

    results = []
    for name in args.case:
        modules, k, _, _, description = CASES[name]
        p = config_defaults(src, CONFIG[modules])["Params"]
        for key, want in OCTORM.items():
            if p.get(key) != want:
                print(f"# note: the reference's {CONFIG[modules]}.py has {key} = {p.get(key)}, octorm's bench {want}")
        torch.manual_seed(args.seed)
        medians, s, cfg = run_case(torch, args, name)
        print(
            f"# {name}: {description}; world model {s['batch_size']}x{s['batch_length']}, imagination "
            f"{s['n']} x {s['imagine_batch_size']}x{s['horizon']} every {s['n']} updates after {s['ctx']} "
            f"context steps; acting context {s['eval_ctx']}; {max(args.reps, 1)} timed cycles (median ms)"
        )
        for part in PARTS:
            print(f"#   {part}: {medians[part]:.1f} ms")
        print(
            f"#   (replay sampling inside: {medians['wm_sample']:.1f} ms per world-model batch, "
            f"{medians['imagine_sample']:.1f} ms per imagination's contexts; reference's own configs: "
            f"batch {cfg['Params']['batch_size']}, imagine_batch_size {cfg['Params']['imagine_batch_size']})"
        )
        sys.stdout.flush()
        results.append((name, medians))

    print("part," + ",".join(name for name, _ in results))
    for part in PARTS:
        print(part + "," + ",".join(f"{m[part]:.1f}" for _, m in results))


if __name__ == "__main__":
    main()
