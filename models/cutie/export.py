#!/usr/bin/env python3
"""Exports Cutie as the four ONNX graphs of models/README.md and writes manifest.json.

    python models/cutie/export.py --cutie-src /path/to/Cutie --checkpoint cutie-small-mega.pth \\
        --model small --frame 420 320 --resize nearest --k-max 16 --out /tmp/cutie-export
    python models/cutie/export.py --cutie-src /path/to/Cutie --random-weights --seed 0 ...

A checkpoint is loaded strictly (weights.py): a plain state_dict, or one under "weights",
"network", "model" or "state_dict"; a missing, unexpected or misshapen tensor stops the export,
naming it. The manifest records the sha256 of the weights the graphs hold (`source.
weights_sha256`: every tensor of the network in name order), which check.py compares.

The graphs are torch wrapper modules (wrappers.py) around the sub-modules of Cutie's own
`CUTIE` network, imported from the checkout given with --cutie-src (Cutie is not on PyPI).
Before exporting, every wrapper is compared with Cutie's own code path (CUTIE.encode_mask,
pixel_fusion, readout_query with hooks, mask_decoder); after exporting, every graph is run in
ONNX Runtime against its wrapper on random inputs for several K (and memory sizes N). The
script prints the max abs difference of every output and exits non-zero above --tolerance.
Versions: requirements.txt beside this file.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import weights  # noqa: E402
import wrappers as W  # noqa: E402

OPSET = 18
GRAPHS = ("encode_image", "encode_mask", "readout", "decode")
INFERENCE = {"mem_every": 5, "max_working_frames": 4, "stagger_updates": 5, "top_k": 30}

IO = {
    "encode_image": (["image"], ["f16", "f8", "f4", "pix_feat", "key", "shrinkage", "selection"]),
    "encode_mask": (["image", "pix_feat", "sensory", "masks"], ["value", "sensory_out", "summary"]),
    "readout": (["key", "selection", "mem_key", "mem_shrinkage", "mem_value", "pix_feat",
                 "sensory", "last_mask", "obj_memory"], ["readout", "query", "fg_pixels"]),
    "decode": (["f8", "f4", "readout", "sensory"], ["logits", "sensory_out"]),
}


def parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cutie-src", required=True, help="a checkout of github.com/hkchengrex/Cutie")
    w = p.add_mutually_exclusive_group(required=True)
    w.add_argument("--checkpoint", help="Cutie weights (.pth), e.g. cutie-small-mega.pth")
    w.add_argument("--random-weights", action="store_true", help="torch's default init (testing)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weights and inputs")
    p.add_argument("--model", default="small", help="Cutie model config (cutie/config/model/*.yaml)")
    p.add_argument("--frame", type=int, nargs=2, default=[420, 320], metavar=("H", "W"),
                   help="size frames are resized to before padding (Atari: 420 320)")
    p.add_argument("--resize", choices=["nearest", "bilinear"], default="nearest")
    p.add_argument("--k-max", type=int, default=16, help="largest K checked (k_range [1, K])")
    p.add_argument("--out", required=True, help="output folder (graphs and manifest.json)")
    p.add_argument("--tolerance", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=0, help="torch / onnxruntime threads (0: default)")
    p.add_argument("--source-commit", help="Cutie's commit, when --cutie-src is not a git checkout")
    return p.parse_args()


def padded(n, d=16):
    return n + (d - n % d) % d


def git_commit(src):
    try:
        return subprocess.run(["git", "-C", src, "rev-parse", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def versions():
    import onnx
    import onnxruntime

    return {"torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "opset": OPSET}


# ------------------------------------------------------------------------------------------------
# Random but realistic inputs: produced by the wrappers themselves from random images and masks,
# so memory keys, values, sensory and object sums have the ranges the host will feed.
# ------------------------------------------------------------------------------------------------

def random_image(gen, H, W):
    base = torch.rand(1, 3, H // 8, W // 8, generator=gen)
    img = F.interpolate(base, size=(H, W), mode="bilinear", align_corners=False)
    return (img + 0.05 * torch.rand(1, 3, H, W, generator=gen)).clamp(0, 1)


def random_masks(gen, K, H, W):
    logits = torch.randn(K + 1, H // 16, W // 16, generator=gen) * 4
    prob = torch.softmax(F.interpolate(logits[None], size=(H, W), mode="bilinear",
                                       align_corners=False)[0], 0)
    return prob[1:].contiguous()


class Scenario:
    def __init__(self, mods, dims, H, W, seed):
        self.m, self.d, self.H, self.W = mods, dims, H, W
        self.gen = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def feeds(self, K, frames):
        H, W, d = self.H, self.W, self.d
        h, w = H // 16, W // 16
        sensory = torch.zeros(K, d["sensory"], h, w)
        obj = torch.zeros(K, d["queries"], d["embed"] + 1)
        keys, shrs, vals = [], [], []
        for _ in range(frames):
            img = random_image(self.gen, H, W)
            enc = self.m["encode_image"](img)
            masks = random_masks(self.gen, K, H, W)
            feed_mask = {"image": img, "pix_feat": enc[3], "sensory": sensory, "masks": masks}
            value, sensory, summary = self.m["encode_mask"](**feed_mask)
            obj = obj + summary
            keys.append(enc[4].flatten(2)[0])
            shrs.append(enc[5].flatten(2)[0])
            vals.append(value.flatten(2))
        img = random_image(self.gen, H, W)
        enc = self.m["encode_image"](img)
        readout_feed = {
            "key": enc[4], "selection": enc[6], "mem_key": torch.cat(keys, 1),
            "mem_shrinkage": torch.cat(shrs, 1), "mem_value": torch.cat(vals, 2),
            "pix_feat": enc[3], "sensory": sensory, "last_mask": random_masks(self.gen, K, H, W),
            "obj_memory": obj,
        }
        ro = self.m["readout"](**readout_feed)
        return {
            "encode_image": {"image": img},
            "encode_mask": feed_mask,
            "readout": readout_feed,
            "decode": {"f8": enc[1], "f4": enc[2], "readout": ro[0], "sensory": sensory},
        }


def max_diff(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).max()) if a.size else 0.0


@torch.no_grad()
def check_against_upstream(net, mods, feeds):
    """The wrappers against Cutie's own methods on the same inputs."""
    rows = []
    f = feeds["encode_mask"]
    value, sens, summ, _ = net.encode_mask(f["image"], f["pix_feat"], f["sensory"][None],
                                           f["masks"][None])
    ours = mods["encode_mask"](**f)
    rows += [("encode_mask", n, max_diff(a, b[0])) for n, a, b in
             zip(["value", "sensory_out", "summary"], ours, [value, sens, summ])]
    f = feeds["readout"]
    ref = W.upstream_readout(net, f)
    ours = mods["readout"](**f)
    rows += [("readout", n, max_diff(a, ref[n])) for n, a in zip(["readout", "query"], ours)]
    rows.append(("readout", "fg_pixels", fg_excess(ours[2], ref["fg_pixels"], ref["fg_ties"])))
    f = feeds["decode"]
    sens, logits = net.mask_decoder((None, f["f8"], f["f4"]), f["readout"][None], f["sensory"][None],
                                    update_sensory=True)
    ours = mods["decode"](**f)
    rows += [("decode", "logits", max_diff(ours[0], logits[0])),
             ("decode", "sensory_out", max_diff(ours[1], sens[0]))]
    return rows


def fg_excess(got, want, ties):
    """fg_pixels is a pixel count: a near-tie pixel (|margin| < 1e-3) may flip between two float
    implementations. Returns the largest difference beyond each object's near-tie count (0 when
    every difference is explained by near ties), so the usual tolerance applies to it."""
    d = np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64))
    return float(np.maximum(d - np.asarray(ties, np.float64), 0).max())


def dynamic_shapes(name):
    K = torch.export.Dim("K", min=1, max=1024)
    N = torch.export.Dim("N", min=1, max=1 << 20)
    return {
        "encode_image": None,
        "encode_mask": (None, None, {0: K}, {0: K}),
        "readout": (None, None, {1: N}, {1: N}, {0: K, 2: N}, None, {0: K}, {0: K}, {0: K}),
        "decode": (None, None, {0: K}, {0: K}),
    }[name]


def export_graph(name, module, feed, path):
    ins, outs = IO[name]
    args = tuple(feed[n] for n in ins)
    t0 = time.time()
    with torch.no_grad():
        torch.onnx.export(module, args, str(path), input_names=ins, output_names=outs,
                          opset_version=OPSET, dynamo=True, dynamic_shapes=dynamic_shapes(name),
                          external_data=False, optimize=True)
    return time.time() - t0


def ort_session(path, threads):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def check_graph_shapes(path, name, K_is_dynamic):
    import onnx

    g = onnx.load(str(path), load_external_data=False).graph
    ins, outs = IO[name]
    assert [i.name for i in g.input] == ins, (path, [i.name for i in g.input])
    assert [o.name for o in g.output] == outs, (path, [o.name for o in g.output])
    if K_is_dynamic:
        for v in list(g.input) + list(g.output):
            dims = v.type.tensor_type.shape.dim
            if v.name in ("sensory", "masks", "mem_value", "last_mask", "obj_memory", "value",
                          "sensory_out", "summary", "readout", "query", "fg_pixels", "logits"):
                assert dims[0].dim_param, f"{path}: {v.name} has a fixed first axis"


def main():
    a = parse()
    if a.threads:
        torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fh, fw = a.frame
    H, Wd = padded(fh), padded(fw)
    h, w = H // 16, Wd // 16
    print(f"frame {fh}x{fw} -> resolution {H}x{Wd} (h x w = {h} x {w})")

    t0 = time.time()
    net, cfg = W.load_cutie(a.cutie_src, a.model, a.checkpoint, a.seed)
    digest = weights.weights_sha256(net)
    print(f"weights sha256 {digest}")
    dims = W.dims_of(net, cfg)
    print(f"Cutie-{a.model}: {sum(p.numel() for p in net.parameters()) / 1e6:.1f} M parameters "
          f"({'random, seed %d' % a.seed if a.random_weights else a.checkpoint}); "
          f"built in {time.time() - t0:.1f} s")
    mods = {
        "encode_image": W.EncodeImage(net).eval(),
        "encode_mask": W.EncodeMask(net).eval(),
        "readout": W.Readout(net, h, w, INFERENCE["top_k"]).eval(),
        "decode": W.Decode(net).eval(),
    }
    scen = Scenario(mods, dims, H, Wd, a.seed + 1)
    failed = []

    print("wrappers vs Cutie's own code (K=3, 3 memory frames): max abs diff "
          "(fg_pixels: beyond near-tie pixels)")
    for g, o, d in check_against_upstream(net, mods, scen.feeds(3, 3)):
        print(f"  {g:13s} {o:12s} {d:.3g}")
        if not d <= a.tolerance:
            failed.append(f"upstream {g}.{o}")

    export_feeds = scen.feeds(2, 2)
    times, sizes = {}, {}
    for name in GRAPHS:
        path = out / f"{name}.onnx"
        times[name] = export_graph(name, mods[name], export_feeds[name], path)
        check_graph_shapes(path, name, name != "encode_image")
        sizes[name] = path.stat().st_size
        print(f"exported {path.name}: {sizes[name] / 2**20:.1f} MiB in {times[name]:.1f} s")

    print("ONNX Runtime vs PyTorch wrapper: max abs diff per output")
    sessions = {n: ort_session(out / f"{n}.onnx", a.threads) for n in GRAPHS}
    cases = sorted({(1, 1), (3, 6), (a.k_max, 10), (2, 1)})
    for K, frames in cases:
        feeds = scen.feeds(K, frames)
        for name in GRAPHS:
            if name == "encode_image" and K != cases[0][0]:
                continue
            feed = feeds[name]
            with torch.no_grad():
                ref = mods[name](**feed)
            t1 = time.time()
            got = sessions[name].run(None, {k: v.numpy() for k, v in feed.items()})
            dt = time.time() - t1
            diffs = [max_diff(g, r) for g, r in zip(got, ref)]
            if name == "readout":
                with torch.no_grad():
                    ties = W.near_ties(mods[name].features(**feed)[2])[0].numpy()
                raw = diffs[2]
                diffs[2] = fg_excess(got[2], ref[2], ties)
                if raw:
                    print(f"  (fg_pixels differ by {raw:g} at near-tie pixels: {ties.tolist()})")
            n_tok = feed["mem_key"].shape[1] if name == "readout" else None
            tag = f"K={K}" + (f" N={n_tok}" if n_tok else "")
            print(f"  {name:13s} {tag:13s} ort {dt * 1000:7.1f} ms  " +
                  "  ".join(f"{o}={d:.2g}" for o, d in zip(IO[name][1], diffs)))
            for o, d in zip(IO[name][1], diffs):
                if not d <= a.tolerance:
                    failed.append(f"{name}.{o} ({tag}): {d:.3g}")

    manifest = {
        "format": 1,
        "model": "cutie",
        "resolution": [H, Wd],
        "frame": [fh, fw],
        "resize": a.resize,
        "feature_dim": dims["feature_queries"] * dims["embed"],
        "k_range": [1, a.k_max],
        "graphs": {n: f"{n}.onnx" for n in GRAPHS},
        "dims": dims,
        "inference": INFERENCE,
        "source": {
            "repo": "https://github.com/hkchengrex/Cutie",
            "commit": a.source_commit or git_commit(a.cutie_src),
            "checkpoint": Path(a.checkpoint).name if a.checkpoint else "none",
            "random_weights": bool(a.random_weights),
            "model": a.model,
            "seed": a.seed,
            "weights_sha256": digest,
        },
        "exporter": versions(),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"wrote {out / 'manifest.json'}; export time {sum(times.values()):.1f} s in all")
    if failed:
        print("FAILED (above tolerance %g):\n  " % a.tolerance + "\n  ".join(failed))
        sys.exit(1)
    print(f"all outputs within {a.tolerance:g}")


if __name__ == "__main__":
    main()
