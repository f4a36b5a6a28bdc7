#!/usr/bin/env python3
"""Exports SAM2 as the five ONNX graphs of models/README.md and writes manifest.json.

    python models/sam2/export.py --config sam2.1_hiera_s --checkpoint sam2.1_hiera_small.pt \\
        --size 1024 --k-max 8 --out /tmp/sam2-export
    python models/sam2/export.py --config sam2.1_hiera_s --random-weights --seed 0 --size 512 ...

The checkpoint is loaded strictly (models/cutie/weights.py): {"model": state_dict} as the
released checkpoints are, or a plain state_dict; a missing, unexpected or misshapen tensor stops
the export, naming it. The manifest records the sha256 of the weights the graphs hold.

The graphs are torch wrapper modules (wrappers.py) around the modules of the official `sam2`
package (pip install sam2==1.1.0), built as SAM2VideoPredictor builds them
(build_sam2_video_predictor, default post-processing options) with image_size = --size: every
position encoding and RoPE table follows the size. Before exporting, every wrapper is compared
with SAM2Base's own methods (_prepare_memory_conditioned_features on an output_dict holding the
same memories, _forward_sam_heads, _encode_new_memory, _use_mask_as_output); after exporting,
each graph is run in ONNX Runtime against its wrapper on random inputs for several K, M and P.
Prints the max abs difference of every output; exits non-zero above --tolerance.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(1, str(HERE.parent / "cutie"))
import weights  # noqa: E402  (models/cutie/weights.py: strict loading, the weights' hash)
import wrappers as W  # noqa: E402

OPSET = 18
GRAPHS = ("encode_image", "memory_attention", "decode", "encode_memory", "prompt")
IO = {
    "encode_image": (["image"], ["vision_feat", "high_res_0", "high_res_1"]),
    "memory_attention": (["vision_feat", "memory", "memory_tpos", "obj_ptrs", "ptr_offsets"],
                         ["fused_feat"]),
    "decode": (["fused_feat", "high_res_0", "high_res_1"], ["mask_logits", "obj_ptr", "object_score"]),
    "encode_memory": (["vision_feat", "mask", "object_score"], ["maskmem"]),
    "prompt": (["vision_feat", "high_res_0", "high_res_1", "mask"], ["obj_ptr"]),
}


def parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="sam2.1_hiera_s", help="sam2 package config name or path")
    w = p.add_mutually_exclusive_group(required=True)
    w.add_argument("--checkpoint", help="SAM2 weights (.pt), e.g. sam2.1_hiera_small.pt")
    w.add_argument("--random-weights", action="store_true", help="torch's default init (testing)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=1024, help="square input S (a multiple of 32)")
    p.add_argument("--k-max", type=int, default=8, help="largest K checked (k_range [1, K])")
    p.add_argument("--out", required=True)
    p.add_argument("--tolerance", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--object-score-bias", type=float, default=0.0, metavar="B",
                   help="add B to the object-score head's last bias (random weights only: seed 0 "
                        "at 512 gives every object a logit of about -0.05, all absent; see "
                        "models/README.md); recorded in the manifest for check.py")
    p.add_argument("--no-postprocessing", action="store_true",
                   help="build without build_sam2's apply_postprocessing overrides (dynamic "
                        "multimask via stability on single-mask outputs: the prompt graph)")
    return p.parse_args()


def versions():
    import onnx
    import onnxruntime

    return {"torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "opset": OPSET}


def max_diff(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).max()) if a.size else 0.0


# ------------------------------------------------------------------------------------------------

def random_image(gen, S):
    base = torch.rand(1, 3, S // 16, S // 16, generator=gen)
    img = F.interpolate(base, size=(S, S), mode="bilinear", align_corners=False)
    return (img + 0.05 * torch.rand(1, 3, S, S, generator=gen)).clamp(0, 1)


def random_masks(gen, K, S, empty=()):
    logits = torch.randn(K, S // 32, S // 32, generator=gen) * 3 - 1.5
    m = (F.interpolate(logits[None], size=(S, S), mode="bilinear", align_corners=False)[0] > 0)
    m = m.float()
    for i in empty:
        if i < K:
            m[i] = 0
    return m


class Scenario:
    """Random inputs made by the wrappers themselves from random images and masks."""

    def __init__(self, mods, S, seed):
        self.m, self.S = mods, S
        self.gen = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def image(self):
        img = random_image(self.gen, self.S)
        return img, self.m["encode_image"](img)

    @torch.no_grad()
    def feeds(self, K, M, P):
        S = self.S
        mems, ptrs = [], []
        for i in range(max(M, 1)):
            _, (vf, hr0, hr1) = self.image()
            masks = random_masks(self.gen, K, S, empty=(1,) if i == 0 else ())
            score = torch.where(masks.flatten(1).amax(1) > 0, 10.0, -10.0)
            mems.append(self.m["encode_memory"](vf, masks, score))
            ptrs.append(self.m["prompt"](vf, hr0, hr1, masks))
        while len(ptrs) < P:
            ptrs.append(ptrs[len(ptrs) % len(mems)] + 0.1 * torch.randn(ptrs[0].shape, generator=self.gen))
        img, (vf, hr0, hr1) = self.image()
        memory = torch.stack(mems[:M], 1)
        tpos = torch.tensor(([6] + list(range(M - 1)))[:M], dtype=torch.int64)
        offsets = torch.tensor(list(range(1, P + 1))[::-1], dtype=torch.int64)
        obj_ptrs = torch.stack(ptrs[:P], 1)
        fused = self.m["memory_attention"](vf, memory, tpos, obj_ptrs, offsets)
        logits, _, score = self.m["decode"](fused, hr0, hr1)
        up = F.interpolate(logits[:, None], scale_factor=4, mode="bilinear", align_corners=False)
        masks = random_masks(self.gen, K, S, empty=(0,))
        return {
            "encode_image": {"image": img},
            "memory_attention": {"vision_feat": vf, "memory": memory, "memory_tpos": tpos,
                                 "obj_ptrs": obj_ptrs, "ptr_offsets": offsets},
            "decode": {"fused_feat": fused, "high_res_0": hr0, "high_res_1": hr1},
            "encode_memory": {"vision_feat": vf, "mask": torch.sigmoid(up[:, 0]),
                              "object_score": score},
            "prompt": {"vision_feat": vf, "high_res_0": hr0, "high_res_1": hr1, "mask": masks},
        }


@torch.no_grad()
def check_against_upstream(model, mods, S, seed):
    """Each wrapper against SAM2Base's own methods on the same inputs."""
    gen = torch.Generator().manual_seed(seed)
    g = S // 16
    rows = []
    K = 3
    img = random_image(gen, S)
    vf, hr0, hr1 = mods["encode_image"](img)
    feats = [x.flatten(2).permute(2, 0, 1) for x in (hr0, hr1, vf)]  # (HW)BC, as upstream
    # prompt == _use_mask_as_output's pointer
    masks = random_masks(gen, K, S, empty=(1,))
    hr = [hr0.expand(K, -1, -1, -1), hr1.expand(K, -1, -1, -1)]
    up = model._use_mask_as_output(vf.expand(K, -1, -1, -1), hr, masks[:, None])
    got = mods["prompt"](vf, hr0, hr1, masks)
    rows.append(("prompt", "obj_ptr", max_diff(got, up[5])))
    # The mask propagate_in_video_preflight encodes from pred_masks (= up[3]), against the
    # formula the host implements (wrappers.prompt_memory_mask).
    hi = F.interpolate(up[3], size=(S, S), mode="bilinear", align_corners=False)[:, 0]
    want = (hi > 0).float() if model.binarize_mask_from_pts_for_mem_enc else torch.sigmoid(hi)
    rows.append(("prompt", "memory_mask", max_diff(W.prompt_memory_mask(model, masks), want)))
    # encode_memory == _encode_new_memory(sigmoid logits)
    logits = torch.randn(K, 1, S, S, generator=gen) * 5
    score = torch.tensor([2.0, -1.0, 0.5])[:K, None]
    want, _ = model._encode_new_memory([f.expand(-1, K, -1) for f in feats], [(g, g)], logits,
                                       score, is_mask_from_pts=False)
    got = mods["encode_memory"](vf, torch.sigmoid(logits[:, 0]), score[:, 0])
    rows.append(("encode_memory", "maskmem", max_diff(got, want)))
    # memory_attention == _prepare_memory_conditioned_features with an output_dict:
    # two conditioning frames (0, 1), then tracking frames 2..9, current frame 10
    frame_idx, cond, recent = 10, [0, 1], list(range(2, 10))
    out = {"cond_frame_outputs": {}, "non_cond_frame_outputs": {}}
    pos_enc = model.memory_encoder.position_encoding(torch.zeros(1, model.mem_dim, g, g))
    store = {}
    for t in cond + recent:
        _, (v_t, h0_t, h1_t) = (None, mods["encode_image"](random_image(gen, S)))
        m_t = random_masks(gen, K, S)
        sc = torch.where(m_t.flatten(1).amax(1) > 0, 10.0, -10.0)
        mm = mods["encode_memory"](v_t, m_t, sc)
        ptr = mods["prompt"](v_t, h0_t, h1_t, m_t)
        store[t] = (mm, ptr)
        key = "cond_frame_outputs" if t in cond else "non_cond_frame_outputs"
        out[key][t] = {"maskmem_features": mm, "maskmem_pos_enc": [pos_enc.expand(K, -1, -1, -1)],
                       "obj_ptr": ptr}
    pos = model.image_encoder.neck.position_encoding(vf)
    want = model._prepare_memory_conditioned_features(
        frame_idx=frame_idx, is_init_cond_frame=False, current_vision_feats=[feats[2].expand(-1, K, -1)],
        current_vision_pos_embeds=[pos.flatten(2).permute(2, 0, 1).expand(-1, K, -1)],
        feat_sizes=[(g, g)], output_dict=out, num_frames=100)
    mem_frames = [(t, model.num_maskmem - 1) for t in cond] + \
        [(frame_idx - r, r - 1) for r in range(1, model.num_maskmem) if frame_idx - r in recent]
    ptr_frames = [(t, frame_idx - t) for t in cond] + \
        [(frame_idx - r, r) for r in range(1, model.max_obj_ptrs_in_encoder) if frame_idx - r in recent]
    got = mods["memory_attention"](
        vf, torch.stack([store[t][0] for t, _ in mem_frames], 1),
        torch.tensor([p for _, p in mem_frames]), torch.stack([store[t][1] for t, _ in ptr_frames], 1),
        torch.tensor([o for _, o in ptr_frames]))
    rows.append(("memory_attention", "fused_feat", max_diff(got, want)))
    # decode == _forward_sam_heads(multimask) on that feature
    up = model._forward_sam_heads(backbone_features=want, high_res_features=hr, multimask_output=True)
    got = mods["decode"](want, hr0, hr1)
    rows += [("decode", "mask_logits", max_diff(got[0], up[3][:, 0])),
             ("decode", "obj_ptr", max_diff(got[1], up[5])),
             ("decode", "object_score", max_diff(got[2], up[6][:, 0]))]
    return rows


def dynamic_shapes(name):
    K = torch.export.Dim("K", min=1, max=1024)
    M = torch.export.Dim("M", min=1, max=4096)
    P = torch.export.Dim("P", min=1, max=4096)
    return {
        "encode_image": None,
        "memory_attention": (None, {0: K, 1: M}, {0: M}, {0: K, 1: P}, {0: P}),
        "decode": ({0: K}, None, None),
        "encode_memory": (None, {0: K}, {0: K}),
        "prompt": (None, None, None, {0: K}),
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


def check_graph_io(path, name):
    import onnx

    g = onnx.load(str(path), load_external_data=False).graph
    ins, outs = IO[name]
    assert [i.name for i in g.input] == ins, (path, [i.name for i in g.input])
    assert [o.name for o in g.output] == outs, (path, [o.name for o in g.output])
    for v in list(g.input) + list(g.output):
        dims = v.type.tensor_type.shape.dim
        if v.name in ("memory", "obj_ptrs", "fused_feat", "mask_logits", "obj_ptr", "object_score",
                      "mask", "maskmem", "memory_tpos", "ptr_offsets"):
            assert dims[0].dim_param, f"{path}: {v.name} has a fixed first axis"


def ort_session(path, threads):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def main():
    a = parse()
    if a.threads:
        torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    S, g = a.size, a.size // 16
    t0 = time.time()
    if a.object_score_bias and not a.random_weights:
        sys.exit("--object-score-bias is for random weights (testing), not a checkpoint")
    model = W.load_sam2(a.config, a.checkpoint, a.seed, S, not a.no_postprocessing,
                        a.object_score_bias)
    digest = weights.weights_sha256(model)
    print(f"weights sha256 {digest}")
    print(f"SAM2 {a.config} at {S}x{S} (h = w = {g}): "
          f"{sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters "
          f"({'random, seed %d' % a.seed if a.random_weights else a.checkpoint}); "
          f"built in {time.time() - t0:.1f} s")
    mods = {
        "encode_image": W.EncodeImage(model).eval(),
        "memory_attention": W.MemoryAttention(model, g).eval(),
        "decode": W.Decode(model).eval(),
        "encode_memory": W.EncodeMemory(model).eval(),
        "prompt": W.Prompt(model).eval(),
    }
    failed = []
    print("wrappers vs SAM2Base's own methods (K=3): max abs diff")
    for gname, o, d in check_against_upstream(model, mods, S, a.seed + 1):
        print(f"  {gname:16s} {o:12s} {d:.3g}")
        if not d <= a.tolerance:
            failed.append(f"upstream {gname}.{o}: {d:.3g}")

    scen = Scenario(mods, S, a.seed + 2)
    export_feeds = scen.feeds(2, 2, 3)
    times, sizes = {}, {}
    for name in GRAPHS:
        path = out / f"{name}.onnx"
        times[name] = export_graph(name, mods[name], export_feeds[name], path)
        check_graph_io(path, name)
        sizes[name] = path.stat().st_size
        print(f"exported {path.name}: {sizes[name] / 2**20:.1f} MiB in {times[name]:.1f} s", flush=True)

    print("ONNX Runtime vs PyTorch wrapper: max abs diff per output")
    sessions = {n: ort_session(out / f"{n}.onnx", a.threads) for n in GRAPHS}
    cases = [(1, 1, 1), (3, 7, 16)]
    if a.k_max not in (1, 3):
        cases.append((a.k_max, 3, 5))
    for K, M, P in cases:
        feeds = scen.feeds(K, M, P)
        for name in GRAPHS:
            if name == "encode_image" and K != 1:
                continue
            feed = feeds[name]
            with torch.no_grad():
                ref = mods[name](**feed)
            ref = ref if isinstance(ref, tuple) else (ref,)
            t1 = time.time()
            got = sessions[name].run(None, {k: v.numpy() for k, v in feed.items()})
            dt = time.time() - t1
            diffs = [max_diff(x, r) for x, r in zip(got, ref)]
            tag = f"K={K}" + (f" M={M} P={P}" if name == "memory_attention" else "")
            print(f"  {name:16s} {tag:15s} ort {dt * 1000:8.1f} ms  " +
                  "  ".join(f"{o}={d:.2g}" for o, d in zip(IO[name][1], diffs)), flush=True)
            for o, d in zip(IO[name][1], diffs):
                if not d <= a.tolerance:
                    failed.append(f"{name}.{o} ({tag}): {d:.3g}")

    dims = W.dims_of(model)
    manifest = {
        "format": 1,
        "model": "sam2",
        "resolution": [S, S],
        "frame": [S, S],
        "resize": "bilinear",
        "feature_dim": dims["pointer"],
        "k_range": [1, a.k_max],
        "graphs": {n: f"{n}.onnx" for n in GRAPHS},
        "dims": dims,
        "inference": W.inference_of(model),
        "source": {
            "repo": "https://github.com/facebookresearch/sam2 (PyPI sam2)",
            "commit": "sam2 " + _sam2_version(),
            "checkpoint": Path(a.checkpoint).name if a.checkpoint else "none",
            "random_weights": bool(a.random_weights),
            "config": a.config,
            "seed": a.seed,
            "postprocessing": not a.no_postprocessing,
            "object_score_bias": a.object_score_bias,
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


def _sam2_version():
    from importlib.metadata import version

    try:
        return version("sam2")
    except Exception:  # noqa: BLE001
        return "unknown"


if __name__ == "__main__":
    main()
