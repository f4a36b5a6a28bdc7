"""Loading a checkpoint strictly, and a hash of the weights a module holds.

Shared by cutie/export.py, cutie/check.py, sam2/export.py and sam2/check.py. Cutie's own
`load_weights` loads non-strictly (it logs unknown keys and keeps torch's initialisation for the
missing ones), so a checkpoint in an unexpected layout would export random weights without a
word; here every tensor of the module must come from the checkpoint, every tensor of the
checkpoint must go into the module, and the shapes must agree, or the script stops naming the
keys. The hash goes into the manifest, so an export says which weights it holds, and the check
scripts compare it with the network they rebuild.
"""

import hashlib
import sys

import torch

# Wrappers a training script may put around a state_dict, in the order they are tried.
WRAPPERS = ("model", "network", "weights", "state_dict", "module")


def _is_state_dict(obj):
    return isinstance(obj, dict) and obj and all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())


def _describe(obj):
    if isinstance(obj, dict):
        keys = list(obj)
        shown = ", ".join(repr(k) for k in keys[:8]) + (", ..." if len(keys) > 8 else "")
        return f"a dict with keys {shown}"
    return f"a {type(obj).__name__}"


def load_state(path, wrappers=WRAPPERS, expected="a state_dict"):
    """The state_dict inside the checkpoint at `path`: the checkpoint itself when it is one,
    else the first of `wrappers` it holds (one level; a "module." prefix on every key, from
    DataParallel, is dropped). Returns (state_dict, layout) with layout a short description, e.g.
    '{"network": state_dict}'. Stops with a message naming `expected` and what was found
    otherwise."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 (torch raises many kinds; the message says which)
        sys.exit(f"{path}: cannot load it with torch.load(weights_only=True): {e}")
    layout = "a plain state_dict"
    if not _is_state_dict(obj):
        inner = None
        if isinstance(obj, dict):
            for key in wrappers:
                if _is_state_dict(obj.get(key)):
                    inner, layout = obj[key], f'{{"{key}": state_dict, ...}}'
                    break
        if inner is None:
            sys.exit(f"{path}: expected {expected}, found {_describe(obj)} (no tensor "
                     f"dict under any of {', '.join(repr(w) for w in wrappers)})")
        obj = inner
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
        layout += ' (keys prefixed "module.", dropped)'
    return obj, layout


def _listing(keys, limit=12):
    keys = sorted(keys)
    return ", ".join(keys[:limit]) + (f", ... ({len(keys)} in all)" if len(keys) > limit else "")


def strict_load(module, state, path):
    """Loads `state` into `module`, refusing any missing, unexpected or misshapen tensor (all
    of them named, up to a dozen of each kind)."""
    own = module.state_dict()
    missing = set(own) - set(state)
    unexpected = set(state) - set(own)
    misshapen = [f"{k} (checkpoint {tuple(state[k].shape)}, model {tuple(own[k].shape)})"
                 for k in sorted(set(own) & set(state)) if state[k].shape != own[k].shape]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing: {_listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected: {_listing(unexpected)}")
    if misshapen:
        problems.append(f"{len(misshapen)} of another shape: " + "; ".join(misshapen[:12]))
    if problems:
        sys.exit(f"{path}: the checkpoint does not fit the model ({len(own)} tensors):\n  "
                 + "\n  ".join(problems))
    module.load_state_dict(state, strict=True)


def weights_sha256(module):
    """sha256 over the module's state_dict in sorted name order: each tensor's name, dtype,
    shape and bytes (contiguous, on the CPU). Equal hashes mean equal weights bit for bit."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def check_hash(module, manifest_source, what):
    """Compares the hash of the weights `module` was built with against the export's manifest
    (exports made before the hash existed have none: says so and goes on)."""
    want = manifest_source.get("weights_sha256")
    got = weights_sha256(module)
    if want is None:
        print(f"note: the export's manifest records no weights_sha256; {what} has {got[:16]}...")
    elif want != got:
        sys.exit(f"{what} has weights {got[:16]}..., the export {want[:16]}...: not the weights "
                 "the export holds (another checkpoint, seed or torch version)")
    else:
        print(f"{what}: weights sha256 {got[:16]}... as in the export's manifest")
    return got
