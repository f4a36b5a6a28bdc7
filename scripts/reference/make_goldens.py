#!/usr/bin/env python3
"""Records the OC-STORM reference's (PyTorch) numbers on a fixed batch and fixed random draws, for
octorm's parity tests (`tests/parity.rs`): one safetensors file and one JSON manifest per agent.

    python scripts/reference/make_goldens.py --reference-src /path/to/OC-STORM \
        --out tests/data/parity --seed 0
    cargo test --test parity          # octorm against them; no PyTorch needed

The reference is not on PyPI and is not part of octorm: give a checkout of
github.com/weipu-zhang/OC-STORM with --reference-src (checked at 90a6c28). Nothing of it is
copied here; its classes are built and driven from outside, as `fit_world_model.py` and
`time_train_step.py` drive them. Everything runs on the CPU in float32 (autocast and its
GradScaler off).

For each agent (`agents/vector`, `agents/visual`, `agents/vector_visual`) at the small shapes
given on the command line, with weights from `--seed`, it records (names in the manifest):

- `param/<name>`: every parameter and buffer of its world model (`world_model.<name>`) and
  actor-critic (`actor_critic.<name>`), under the reference's own state-dict names;
- `batch/*`: objects (N(0, 1)), frames (uniform in [0, 1]), actions, rewards (mostly 0, some
  +-1 and one 3.5), terminations;
- `draw/<phase>/<nn>_<kind>`: the uniform number behind every categorical draw, in the order the
  reference draws them; `kind` is `objects` (one per object categorical), `visual` (one per visual
  categorical) or `action` (one per action dimension). The reference's samplers
  (`OneHotCategorical.sample`, `Categorical.sample`) are replaced, in this process, by the inverse
  CDF of the given uniform: the class is the number of classes whose cumulative probability is
  below it (clamped to the last), which is what octorm's sampler computes;
- `update/*`: `WorldModel.update` on the batch: posterior logits, samples, decoder outputs,
  transformer hidden states, prior logits, reward and termination logits, every loss term, the
  gradient of every parameter (before clipping, and the clip's global norm), every parameter and
  buffer after its Adam step;
- `imagine/*`: `WorldModel.imagine_data` with the updated world model and the initial actor, from
  the batch's first `--imagine-context` steps: features, actions, log-probabilities, rewards and
  terminations of every imagined step;
- `actor_critic/*`: `ActorCritic.update` on that imagination, from the initial actor-critic:
  lambda returns (fast and slow critic), the return normaliser's bounds before and after, the
  normalised advantages, its losses, gradients, the parameters and the slow critic after;
- `act/*`: `Agent.sample_policy`'s path for a context of `--env-context` observations of the
  batch's first sequence (and the current one), the first action NOOP as at an episode's start:
  the policy's logits and the sampled action.

Dropout is set to 0 everywhere (its masks are random draws the two sides could not share), as
octorm's parity test builds its models with dropout 0.

Needs torch, numpy, einops, colorama and safetensors:
    python -m venv /tmp/refenv && /tmp/refenv/bin/pip install torch numpy einops colorama safetensors
"""

import argparse
import contextlib
import copy
import hashlib
import importlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
from reference_cpu import fp32, run_on_cpu, stub_tqdm

AGENTS = ["vector", "visual", "vector_visual"]
IMAGE = 64  # the reference's visual encoder assumes 64 x 64 frames


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference-src", required=True, type=Path, help="OC-STORM checkout")
    p.add_argument("--out", type=Path, default=Path("tests/data/parity"))
    p.add_argument("--agent", action="append", choices=AGENTS, help="default: all three")
    p.add_argument("--seed", type=int, default=0, help="weights, batch and draws")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--length", type=int, default=6, help="batch length (training sequences)")
    p.add_argument("--objects", type=int, default=2)
    p.add_argument("--object-dim", type=int, default=6, help="features per object")
    p.add_argument("--actions", type=int, default=3)
    p.add_argument(
        "--keys",
        type=int,
        default=0,
        help="held keys instead of --actions (Hollow Knight's multi-binary actions, the "
        "reference's [2] * keys action dimensions); the files are named <agent>_keys",
    )
    p.add_argument("--object-latent", type=int, default=4, help="K x K object latent (ref. 16)")
    p.add_argument("--object-hidden", type=int, default=16, help="object MLPs' width (ref. 1024)")
    p.add_argument("--object-embed", type=int, default=16, help="object embedding (ref. 256)")
    p.add_argument("--visual-latent", type=int, default=4, help="V x V visual latent (ref. 32)")
    p.add_argument("--stem-channels", type=int, default=2, help="visual CNN's first width (ref. 32)")
    p.add_argument("--d-model", type=int, default=16, help="transformer width (ref. 256)")
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--heads", type=int, default=2)
    p.add_argument("--max-length", type=int, default=16)
    p.add_argument("--policy-hidden", type=int, default=16, help="ref. 512")
    p.add_argument("--policy-layers", type=int, default=2, help="ref. 3")
    p.add_argument("--gamma", type=float, default=0.985)
    p.add_argument("--lambd", type=float, default=0.95)
    p.add_argument("--entropy-coef", type=float, default=1e-3)
    p.add_argument("--imagine-context", type=int, default=2)
    p.add_argument("--imagine-horizon", type=int, default=4)
    p.add_argument("--env-context", type=int, default=3)
    p.add_argument(
        "--state-dict",
        type=Path,
        help="instead of goldens: save the (one) agent's freshly built state dict here with "
        "torch.save, as the reference's train.py saves a checkpoint (for import-reference's test)",
    )
    return p.parse_args()


class Draws:
    """Uniform numbers for the reference's categorical samplers, recorded in draw order."""

    def __init__(self, torch, seed):
        self.torch = torch
        self.rng = np.random.default_rng(seed + 1_000_003)
        self.phase = None
        self.count = 0
        self.recorded = {}

    def start(self, phase):
        self.phase, self.count = phase, 0

    def uniform(self, shape, kind):
        assert self.phase is not None, "a draw outside a recorded phase"
        u = self.rng.random(shape).astype(np.float32)
        self.recorded[f"draw/{self.phase}/{self.count:02}_{kind}"] = u
        self.count += 1
        return self.torch.from_numpy(u)

    def index(self, probs, kind):
        """Inverse CDF: the number of classes whose cumulative probability is below u."""
        torch = self.torch
        with torch.no_grad():
            u = self.uniform(tuple(probs.shape[:-1]), kind)
            cumulative = torch.cumsum(probs.float(), dim=-1)
            below = (cumulative < u.unsqueeze(-1)).sum(-1)
            return below.clamp(max=probs.shape[-1] - 1)

    def install(self):
        torch = self.torch
        draws = self

        def one_hot_sample(dist, sample_shape=torch.Size()):
            assert sample_shape == torch.Size()
            probs = dist.probs
            kind = "objects" if probs.dim() == 5 else "visual"
            index = draws.index(probs, kind)
            return torch.nn.functional.one_hot(index, probs.shape[-1]).to(probs.dtype)

        def categorical_sample(dist, sample_shape=torch.Size()):
            assert sample_shape == torch.Size()
            return draws.index(dist.probs, "action")

        torch.distributions.OneHotCategorical.sample = one_hot_sample
        torch.distributions.Categorical.sample = categorical_sample


class Recorder:
    def __init__(self):
        self.values = {}

    def put(self, name, tensor):
        assert name not in self.values, f"{name} recorded twice"
        if hasattr(tensor, "detach"):
            tensor = tensor.detach().float().cpu().numpy()
        # A copy: a parameter's numpy view would follow the optimiser's in-place updates.
        self.values[name] = np.array(tensor, dtype=np.float32, copy=True, order="C")

    def hook(self, module, name, pick=None):
        """Records the module's output (or `pick(output)`) under `name`, `name.1`, ... per call."""
        calls = [0]

        def fn(_module, _inputs, output):
            key = name if calls[0] == 0 else f"{name}.{calls[0]}"
            calls[0] += 1
            self.put(key, pick(output) if pick else output)

        return module.register_forward_hook(fn)

    def wrap(self, obj, method, name, pick=None):
        """Records what `obj.method` returns, per call, as `hook` does."""
        original = getattr(obj, method)
        calls = [0]

        def fn(*args, **kwargs):
            out = original(*args, **kwargs)
            key = name if calls[0] == 0 else f"{name}.{calls[0]}"
            calls[0] += 1
            self.put(key, pick(out) if pick else out)
            return out

        setattr(obj, method, fn)
        return lambda: setattr(obj, method, original)


@contextlib.contextmanager
def recorded_clip(torch, rec, module, phase, prefix):
    """While it is open, the reference's `clip_grad_norm_` first records the gradient of every
    parameter of `module` as backward left it (`<phase>/grad/<prefix>.<name>`), then the clip's
    norm (`<phase>/grad_norm`)."""
    original = torch.nn.utils.clip_grad_norm_

    def clip(params, max_norm, *a, **kw):
        params = list(params)
        for name, p in module.named_parameters():
            if p.grad is not None:
                rec.put(f"{phase}/grad/{prefix}.{name}", p.grad)
        norm = original(params, max_norm, *a, **kw)
        rec.put(f"{phase}/grad_norm", norm.reshape(1))
        return norm

    torch.nn.utils.clip_grad_norm_ = clip
    try:
        yield
    finally:
        torch.nn.utils.clip_grad_norm_ = original


class Scalars:
    """The `logger` the reference's updates take: keeps every value it is given."""

    def __init__(self):
        self.values = {}

    def log(self, name, value):
        if value is not None and np.ndim(value) == 0:
            self.values[name] = float(value)


def no_dropout(torch, module):
    for m in module.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0


def action_dims_of(args):
    """The reference's action dimensions: one with --actions choices, or two per key."""
    return [2] * args.keys if args.keys else [args.actions]


def build(torch, args, agent_name):
    """The reference's world model and actor-critic at the small shapes of `args`, from its own
    classes. Where its constructors hard-code a width (2048-wide Cutie features, 16 x 16 and
    32 x 32 latents, 1024-wide encoder MLPs, 32 stem channels), the part is rebuilt with the
    same class at the given width; where a class takes no width (its stems' first Linear), that
    one layer is replaced by a Linear of the same kind."""
    nn = torch.nn
    wm_mod = importlib.import_module(f"agents.{agent_name}.world_model")
    policy_mod = importlib.import_module(f"agents.{agent_name}.policy")
    action_dims = action_dims_of(args)
    a = sum(action_dims)
    d = args.d_model
    k, w, v = args.objects, args.object_latent, args.visual_latent
    common = dict(
        action_dims=action_dims,
        num_objects=k,
        latent_width=w,
        transformer_max_length=args.max_length,
        transformer_hidden_dim=d,
        transformer_num_layers=args.layers,
        transformer_num_heads=args.heads,
    )
    if agent_name == "visual":
        wm = wm_mod.WorldModel(input_channels=3, **common)
    else:
        wm = wm_mod.WorldModel(**common)
    e = args.object_embed
    if agent_name in ("vector", "vector_visual"):
        encoder = wm_mod.Encoder(in_dim=args.object_dim, out_dim=e, hidden_dim=args.object_hidden)
        decoder = wm_mod.Decoder(in_dim=w * w, out_dim=args.object_dim, hidden_dim=args.object_hidden)
        if agent_name == "vector":
            wm.encoder = encoder
            wm.dist_head = wm_mod.DistHead(image_feat_dim=e, transformer_hidden_dim=d, latent_width=w)
            wm.storm_transformer.stem[0] = nn.Linear(w * w + a, d, bias=False)
        else:
            wm.state_encoder = encoder
            wm.state_dist_head = wm_mod.StateDistHead(image_feat_dim=e, transformer_hidden_dim=d, latent_width=w)
            wm.storm_transformer.state_stem[0] = nn.Linear(w * w + a, d, bias=False)
        wm.state_decoder = decoder
    if agent_name in ("visual", "vector_visual"):
        s = args.stem_channels
        encoder = wm_mod.EncoderBN(in_channels=3, stem_channels=s, final_feature_width=4)
        decoder = wm_mod.DecoderBN(
            stoch_dim=v * v,
            last_channels=encoder.last_channels,
            original_in_channels=3,
            stem_channels=s,
            final_feature_width=4,
        )
        flat = encoder.last_channels * 4 * 4
        if agent_name == "visual":
            wm.encoder, wm.state_decoder = encoder, decoder
            wm.dist_head = wm_mod.DistHead(image_feat_dim=flat, transformer_hidden_dim=d, stoch_dim=v)
            wm.storm_transformer.stem[0] = nn.Linear(v * v + a, d, bias=False)
        else:
            wm.visual_encoder, wm.visual_decoder = encoder, decoder
            wm.visual_dist_head = wm_mod.VisualDistHead(image_feat_dim=flat, transformer_hidden_dim=d, stoch_dim=v)
            wm.storm_transformer.visual_stem[0] = nn.Linear(v * v + a, d, bias=False)
    fp32(torch, wm)
    no_dropout(torch, wm)
    wm.optimizer = torch.optim.Adam(wm.parameters(), lr=1e-4)

    if agent_name == "vector":
        feat = (w * w + d) * k
    elif agent_name == "visual":
        feat = v * v + d
    else:
        feat = k * w * w + v * v + (k + 1) * d
    ac = policy_mod.ActorCritic(
        feat_dim=feat,
        num_layers=args.policy_layers,
        hidden_dim=args.policy_hidden,
        action_dims=action_dims,
        gamma=args.gamma,
        lambd=args.lambd,
        entropy_coef=args.entropy_coef,
    )
    fp32(torch, ac)
    no_dropout(torch, ac)
    # Its constructor's Adam (lr 3e-5, eps 1e-5), unchanged: it was built before fp32().
    fix_imagine_buffers(torch, wm, args, agent_name)
    return wm, ac, policy_mod, feat


def fix_imagine_buffers(torch, wm, args, agent_name):
    """`init_imagine_buffer` allocates its latent buffers at the reference's hard-coded widths
    (16 x 16, 32 x 32); after it runs, give those buffers this model's widths."""
    original = wm.init_imagine_buffer
    widths = {
        "latent_buffer": (args.visual_latent if agent_name == "visual" else args.object_latent) ** 2,
        "state_latent_buffer": args.object_latent**2,
        "obs_latent_buffer": args.visual_latent**2,
    }

    def init(batch, length, dtype):
        original(batch, length, dtype)
        for name, width in widths.items():
            buf = getattr(wm, name, None)
            if buf is not None and buf.shape[-1] != width:
                setattr(wm, name, torch.zeros((*buf.shape[:-1], width), dtype=buf.dtype))

    wm.init_imagine_buffer = init


def make_batch(torch, args, agent_name, rng):
    b, t, k = args.batch, args.length, args.objects
    batch = {
        "objects": rng.standard_normal((b, t, k, args.object_dim)).astype(np.float32),
        "frames": rng.random((b, t, 3, IMAGE, IMAGE)).astype(np.float32),
        # [B, T] action indices, or [B, T, keys] 0/1 key states.
        "actions": (
            rng.integers(0, 2, size=(b, t, args.keys)) if args.keys else rng.integers(0, args.actions, size=(b, t))
        ).astype(np.float32),
        "rewards": np.zeros((b, t), np.float32),
        "terminations": np.zeros((b, t), np.float32),
    }
    r = batch["rewards"]
    r[0, 1], r[1, 2], r[0, t - 2] = 1.0, -1.0, 3.5
    batch["terminations"][1, t - 1] = 1.0
    if agent_name == "vector":
        del batch["frames"]
    elif agent_name == "visual":
        del batch["objects"]
    return batch


def as_action_dims(actions):
    """[B, T] indices -> [B, T, 1]; [B, T, keys] key states stay."""
    actions = actions.long()
    return actions if actions.dim() == 3 else actions.unsqueeze(-1)


def call_update(wm, agent_name, tb, logger):
    action = as_action_dims(tb["actions"])
    if agent_name == "vector":
        wm.update(tb["objects"], action, tb["rewards"], tb["terminations"], logger=logger)
    elif agent_name == "visual":
        wm.update(tb["frames"], action, tb["rewards"], tb["terminations"], logger=logger)
    else:
        wm.update(tb["objects"], tb["frames"], action, tb["rewards"], tb["terminations"], logger=logger)


def record_update(torch, wm, agent_name, tb, rec, draws):
    """`WorldModel.update` on the batch, with hooks on its parts."""
    nn = torch.nn
    undo = []
    names = {
        "vector": dict(enc="encoder", dec="state_decoder", head="dist_head"),
        "visual": dict(enc="encoder", dec="state_decoder", head="dist_head"),
        "vector_visual": dict(enc="state_encoder", dec="state_decoder", head="state_dist_head"),
    }[agent_name]
    obj = "visual" if agent_name == "visual" else "objects"
    head = getattr(wm, names["head"])
    undo.append(rec.wrap(head, "forward_post", f"update/posterior_logits_{obj}"))
    undo.append(rec.wrap(head, "forward_prior", f"update/prior_logits_{obj}"))
    hooks = [
        rec.hook(getattr(wm, names["enc"]), f"update/embedding_{obj}"),
        rec.hook(getattr(wm, names["dec"]), f"update/reconstruction_{obj}"),
        rec.hook(wm.reward_decoder, "update/reward_logits"),
        rec.hook(wm.termination_decoder, "update/termination_logits"),
    ]
    if agent_name == "vector_visual":
        undo.append(rec.wrap(wm.visual_dist_head, "forward_post", "update/posterior_logits_visual"))
        undo.append(rec.wrap(wm.visual_dist_head, "forward_prior", "update/prior_logits_visual"))
        hooks.append(rec.hook(wm.visual_encoder, "update/embedding_visual"))
        hooks.append(rec.hook(wm.visual_decoder, "update/reconstruction_visual"))
        hooks.append(rec.hook(wm.storm_transformer, "update/hidden", pick=lambda o: o[0]))
    else:
        hooks.append(rec.hook(wm.storm_transformer, "update/hidden"))
    # Every loss term, from its loss module's output (the KL modules are called twice per
    # module: the dynamics term first, the representation term second; each returns the
    # free-bits loss and the raw KL).
    losses = {
        "vector": [("mse_loss_func", "reconstruction_objects"), ("oc_categorical_kl_div_loss", "kl_objects")],
        "visual": [("mse_loss_func", "reconstruction_visual"), ("categorical_kl_div_loss", "kl_visual")],
        "vector_visual": [
            ("vector_mse_loss_func", "reconstruction_objects"),
            ("visual_mse_loss_func", "reconstruction_visual"),
            ("state_categorical_kl_div_loss", "kl_objects"),
            ("visual_categorical_kl_div_loss", "kl_visual"),
        ],
    }[agent_name] + [("symlog_twohot_loss_func", "reward"), ("bce_with_logits_loss_func", "termination")]
    kl_outputs = {}
    for attr, name in losses:
        if name.startswith("kl_"):
            kl_outputs[name] = []
            hooks.append(
                getattr(wm, attr).register_forward_hook(
                    lambda m, i, o, bucket=kl_outputs[name]: bucket.append(o)
                )
            )
        else:
            hooks.append(rec.hook(getattr(wm, attr), f"update/loss/{name}", pick=lambda o: o.reshape(1)))
    samples = []
    undo.append(rec.wrap(wm, "straight_through_gradient", "update/sample", pick=lambda o: samples.append(o) or o))

    logger = Scalars()
    draws.start("update")
    with recorded_clip(torch, rec, wm, "update", "world_model"):
        call_update(wm, agent_name, tb, logger)
    draws.phase = None
    for h in hooks:
        h.remove()
    for u in undo:
        u()
    for name, calls in kl_outputs.items():
        (dynamics, raw), (representation, _) = calls
        part = name.split("_", 1)[1]
        rec.put(f"update/loss/dynamics_{part}", dynamics.reshape(1))
        rec.put(f"update/loss/representation_{part}", representation.reshape(1))
        rec.put(f"update/loss/kl_{part}", raw.reshape(1))
    # Rename the straight-through samples by module (objects then visual, as update draws them).
    keys = [k for k in rec.values if k.startswith("update/sample")]
    kinds = ["visual"] if agent_name == "visual" else (["objects", "visual"] if agent_name == "vector_visual" else ["objects"])
    for key, kind in zip(sorted(keys), kinds):
        rec.values[f"update/posterior_sample_{kind}"] = rec.values.pop(key)
    for name, value in logger.values.items():
        rec.put(f"update/log/{name.split('/', 1)[1]}", np.array([value]))
    for name, t in wm.state_dict().items():
        if t.dtype.is_floating_point:
            rec.put(f"update/after/world_model.{name}", t)
    return logger


def context_windows(args):
    """Imagination starts from every window of `imagine_context` steps of the batch, (b, start),
    so that its batch is large enough for the reference's percentiles (kthvalue needs
    int(0.05 x n) >= 1)."""
    c = args.imagine_context
    windows = [(b, s) for b in range(args.batch) for s in range(args.length - c + 1)]
    n = len(windows) * args.imagine_horizon
    if int(0.05 * n) < 1:
        sys.exit(f"imagination has {n} steps; the reference's 5th percentile needs at least 20")
    return np.array(windows, dtype=np.int64)


def record_imagination(torch, wm, ac, agent_name, tb, args, rec, draws):
    c, h = args.imagine_context, args.imagine_horizon
    windows = context_windows(args)
    rec.put("imagine/context_windows", windows)

    def gather(x):
        return torch.stack([x[b, s : s + c] for b, s in windows.tolist()])

    wm.eval()
    ac.eval()
    action = as_action_dims(gather(tb["actions"]))
    n = len(windows)
    draws.start("imagine")
    with torch.no_grad():
        if agent_name == "vector_visual":
            out = wm.imagine_data(ac, gather(tb["objects"]), gather(tb["frames"]), action, n, h, False, None)
        else:
            state = tb["objects"] if agent_name == "vector" else tb["frames"]
            out = wm.imagine_data(ac, gather(state), action, n, h, False, None)
    draws.phase = None
    latent, act, log_prob, reward, termination = out
    if agent_name == "vector":
        features = latent.flatten(2)  # [B, H+1, Obj, D] -> the actor's input
    else:
        features = latent
    rec.put("imagine/features", features)
    rec.put("imagine/actions", act.float())
    rec.put("imagine/log_probs", log_prob)
    rec.put("imagine/rewards", reward)
    rec.put("imagine/terminations", termination.float())
    return latent, act, log_prob, reward, termination


def record_actor_critic(torch, ac, policy_mod, imagined, rec):
    latent, act, log_prob, reward, termination = imagined
    undo = []
    calls = []
    original_lambda = policy_mod.calc_lambda_return

    def lam(*a, **kw):
        out = original_lambda(*a, **kw)
        calls.append(out)
        return out

    policy_mod.calc_lambda_return = lam
    critic = []
    hook = ac.critic.register_forward_hook(lambda m, i, o: critic.append(o.detach()))
    rec.put("actor_critic/normaliser_before", np.array([ac.lowerbound_ema.scalar, ac.upperbound_ema.scalar], np.float32))
    logger = Scalars()
    with recorded_clip(torch, rec, ac, "actor_critic", "actor_critic"):
        ac.update(latent, act, log_prob, reward, termination, logger=logger)
    policy_mod.calc_lambda_return = original_lambda
    hook.remove()
    for u in undo:
        u()
    slow_return, fast_return = calls
    rec.put("actor_critic/slow_lambda_returns", slow_return)
    rec.put("actor_critic/lambda_returns", fast_return)
    lower = float(ac.lowerbound_ema.scalar)
    upper = float(ac.upperbound_ema.scalar)
    rec.put("actor_critic/normaliser_after", np.array([lower, upper], np.float32))
    # The advantages its update computed (not returned): from its own critic output and returns.
    value = ac.symlog_twohot_loss.decode(critic[0])
    ratio = max(1.0, upper - lower)
    rec.put("actor_critic/advantages", (fast_return - value[:, :-1]) / ratio)
    for name, value in logger.values.items():
        rec.put(f"actor_critic/log/{name.split('/', 1)[1]}", np.array([value]))
    for name, t in ac.state_dict().items():
        if t.dtype.is_floating_point:
            rec.put(f"actor_critic/after/actor_critic.{name}", t)


def record_acting(torch, agent_mod_name, wm, ac, agent_name, tb, args, rec, draws):
    """`Agent.sample_policy` on the batch's first sequence: `env_context` past observations with
    their actions, and the current observation."""
    agent_mod = importlib.import_module(f"agents.{agent_name}.agent")
    agent = agent_mod.Agent.__new__(agent_mod.Agent)
    torch.nn.Module.__init__(agent)
    agent.world_model, agent.actor_critic = wm, ac
    agent.action_dims = action_dims_of(args)
    n = args.env_context
    logits = []
    undo = rec.wrap(ac, "policy", "act/policy_logits", pick=lambda o: logits.append(o) or o)
    draws.start("act")
    if agent_name == "vector_visual":
        context_state = [tb["objects"][0, i] for i in range(n + 1)]
        context_obs = [tb["frames"][0, i] for i in range(n + 1)]
    else:
        key = "objects" if agent_name == "vector" else "frames"
        context_state = [tb[key][0, i] for i in range(n + 1)]
    # An episode's first action is NOOP (0), as its train.py takes it.
    dims = len(action_dims_of(args))
    context_action = [
        tb["actions"][0, i].reshape(dims).numpy().astype(np.int64) * (1 if i > 0 else 0) for i in range(n)
    ]
    if agent_name == "vector_visual":
        pairs = list(zip(context_state, context_obs))
        action = agent.sample_policy(pairs, context_action, greedy=False)
    else:
        action = agent.sample_policy(context_state, context_action, greedy=False)
    draws.phase = None
    undo()
    rec.put("act/action", np.asarray(action, np.float32).reshape(-1))


def reference_commit(src: Path) -> str:
    """The checkout's commit: from git, or from a COMMIT file beside an exported tree."""
    try:
        out = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except OSError:
        pass
    marker = src / "COMMIT"
    return marker.read_text().strip() if marker.exists() else "unknown"


def main():
    args = parse_args()
    sys.path.insert(0, str(args.reference_src.resolve()))
    stub_tqdm()
    warnings.filterwarnings("ignore", message=r".*GradScaler.*")
    warnings.filterwarnings("ignore", message=r".*autocast.*")
    warnings.filterwarnings("ignore", category=FutureWarning)
    import torch
    from safetensors.numpy import save_file

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    run_on_cpu(torch)
    commit = reference_commit(args.reference_src)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.state_dict is not None:
        if not args.agent or len(args.agent) != 1:
            sys.exit("--state-dict takes one --agent")
        torch.manual_seed(args.seed)
        wm, ac, _, _ = build(torch, args, args.agent[0])
        sd = {f"world_model.{n}": t for n, t in wm.state_dict().items()}
        sd.update({f"actor_critic.{n}": t for n, t in ac.state_dict().items()})
        args.state_dict.parent.mkdir(parents=True, exist_ok=True)
        torch.save(sd, args.state_dict)
        print(f"agents/{args.agent[0]}: {len(sd)} tensors -> {args.state_dict}")
        return
    for agent_name in args.agent or AGENTS:
        torch.manual_seed(args.seed)
        rng = np.random.default_rng(args.seed)
        draws = Draws(torch, args.seed)
        draws.install()
        wm, ac, policy_mod, feat = build(torch, args, agent_name)
        rec = Recorder()
        for name, t in wm.state_dict().items():
            if t.dtype.is_floating_point:
                rec.put(f"param/world_model.{name}", t)
        for name, t in ac.state_dict().items():
            if t.dtype.is_floating_point:
                rec.put(f"param/actor_critic.{name}", t)
        batch = make_batch(torch, args, agent_name, rng)
        for name, value in batch.items():
            rec.put(f"batch/{name}", value)
        tb = {name: torch.from_numpy(value) for name, value in batch.items()}
        record_update(torch, wm, agent_name, tb, rec, draws)
        imagined = record_imagination(torch, wm, ac, agent_name, tb, args, rec, draws)
        acting_ac = copy.deepcopy(ac)
        record_actor_critic(torch, ac, policy_mod, imagined, rec)
        record_acting(torch, None, wm, acting_ac, agent_name, tb, args, rec, draws)
        tensors = {**rec.values, **draws.recorded}
        stem = f"{agent_name}_keys" if args.keys else agent_name
        path = args.out / f"{stem}.safetensors"
        save_file(tensors, str(path), metadata={"reference_commit": commit})
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        manifest = {
            "agent": f"agents/{agent_name}",
            "reference_commit": commit,
            "torch": torch.__version__,
            "seed": args.seed,
            "command": " ".join(["python", "scripts/reference/make_goldens.py", *sys.argv[1:]]),
            "file": path.name,
            "sha256": digest,
            "shapes": {
                "batch": args.batch,
                "length": args.length,
                "objects": args.objects if agent_name != "visual" else 0,
                "object_dim": args.object_dim,
                "image": IMAGE,
                "actions": args.actions,
                "keys": args.keys,
                "object_latent": args.object_latent,
                "object_hidden": args.object_hidden,
                "object_embed": args.object_embed,
                "visual_latent": args.visual_latent,
                "stem_channels": args.stem_channels,
                "d_model": args.d_model,
                "layers": args.layers,
                "heads": args.heads,
                "max_length": args.max_length,
                "policy_hidden": args.policy_hidden,
                "policy_layers": args.policy_layers,
                "feature_dim": feat,
                "imagine_context": args.imagine_context,
                "imagine_horizon": args.imagine_horizon,
                "env_context": args.env_context,
            },
            "agent_settings": {"gamma": args.gamma, "lambda": args.lambd, "entropy_coef": args.entropy_coef},
            "tensors": {name: list(value.shape) for name, value in sorted(tensors.items())},
        }
        (args.out / f"{stem}.json").write_text(json.dumps(manifest, indent=1) + "\n")
        size = path.stat().st_size
        print(f"{agent_name}: {len(tensors)} tensors, {size / 1e6:.2f} MB -> {path}")


if __name__ == "__main__":
    main()
