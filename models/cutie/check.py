#!/usr/bin/env python3
"""Compares octorm's Cutie features with Cutie's official PyTorch inference on the same frames.

    python models/cutie/check.py --octorm target/debug/octorm --config atari/pong.toml \\
        --export /tmp/cutie-export --annotations annotations/atari/pong --frames /tmp/pong-frames \\
        --cutie-src /path/to/Cutie [--checkpoint cutie-small-mega.pth] [--make-frames 60]

Reference side: Cutie's own `InferenceCore` (eval_config with the export's model, no long-term
memory, mem_every 5, max_mem_frames 5, top_k 30, stagger_updates 5), as OC-STORM drives it: every
annotation frame is stepped with its mask and `force_permanent=True`, then each frame is stepped
without a mask; `clear_non_permanent_memory()` runs at every episode start but the first (OC-STORM
clears when an episode ends; --reset-after-prompt clears before the first too, with octorm's
`objects.onnx.cutie_reset_after_prompt`). Two forward hooks read what InferenceCore does not
return: the queries after the object transformer's last block and the aux logits after it; an
object's feature is its first 8 queries flattened when it wins the aux argmax somewhere (fg
pixels > 0), else zeros and absent. Frames are resized exactly as octorm does (manifest `frame`
and `resize`), so both sides see the same pixels; InferenceCore pads them itself. The network's
weights are hashed and compared with the export's manifest (`source.weights_sha256`).

octorm side: `octorm extract --frames DIR [--episode-starts ...] --features OUT.jsonl --set
objects.extractor=cutie --set objects.model_dir=EXPORT [--set objects.annotations=ANN]`. With
--make-frames N the frames are first written by `octorm extract --steps N --save-frames DIR`
(the config's builtin extractor).

The verdict. Two correct implementations of Cutie do not agree to a fixed tolerance on real
frames: on flat backgrounds hundreds of query pixels tie at the top-k boundary, the tie order of
PyTorch's and ONNX Runtime's top-k differ, and with random weights the difference grows to 1e-2
and more and flips borderline foreground pixels. So the official code is run a second time with
every weight multiplied by (1 + 1e-7 n), n standard normal (seeded): a change as small as the
float32 rounding of the weights, which shows how far the official code drifts from itself on
these frames. octorm passes when it is another such run: its presence differs from the
official run's on at most twice as many object-frames as the perturbed run's does (at least 2),
and on every frame, over the objects all three runs agree on, its largest feature difference is
within max(--tolerance, --factor x the perturbed run's). Then the same is done on tie-free
inputs (--tie-free, the default): the annotation frames and the frames with seeded uniform
noise of +-2/255 added per pixel and channel, so no two pixels of a flat background are equal.
Both verdicts are printed; the exit status is 1 when either fails.
"""

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import hostio  # noqa: E402
import weights  # noqa: E402
import wrappers as W  # noqa: E402


def parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--octorm", required=True, help="the octorm binary")
    p.add_argument("--config", required=True, help="octorm config, e.g. atari/pong.toml")
    p.add_argument("--export", required=True, help="the Cutie export folder (manifest.json)")
    p.add_argument("--annotations", required=True, help="annotation set (frames/, masks/, objects.toml)")
    p.add_argument("--frames", required=True, help="folder of RGB frames 00000.png, ...")
    p.add_argument("--episode-starts", default="", metavar="I,J,...",
                   help="frame indices where episodes start (0 implied), as octorm extract takes")
    p.add_argument("--cutie-src", required=True, help="Cutie checkout (the official code)")
    p.add_argument("--checkpoint", help="Cutie weights, when the export was not random")
    p.add_argument("--make-frames", type=int, metavar="N",
                   help="first write N env frames to --frames with octorm --save-frames")
    p.add_argument("--seed", type=int, default=0, help="env seed for --make-frames")
    p.add_argument("--out", default="/tmp/octorm-cutie-check", help="octorm outputs go here")
    p.add_argument("--threads", type=int, default=2, help="torch and ONNX Runtime threads")
    p.add_argument("--tolerance", type=float, default=1e-4,
                   help="absolute floor of the feature tolerance")
    p.add_argument("--factor", type=float, default=10.0,
                   help="octorm may differ this many times as much as the perturbed official run")
    p.add_argument("--perturbation", type=float, default=1e-7,
                   help="relative size of the weight perturbation of the second official run")
    p.add_argument("--no-tie-free", dest="tie_free", action="store_false",
                   help="skip the second comparison, on the frames with noise added")
    p.add_argument("--reset-after-prompt", action="store_true",
                   help="clear before the first episode too (octorm: objects.onnx."
                        "cutie_reset_after_prompt=true)")
    p.add_argument("--quiet", action="store_true", help="summary only")
    return p.parse_args()


_TIES = {"count": None}


def _watch_topk():
    """Wraps the memory manager's do_softmax (once) to count, per frame, the query pixels whose
    top-k boundary is a tie (k-th and (k+1)-th similarity within 1e-6): there the tokens chosen
    depend on the top-k implementation's tie order (PyTorch's and ONNX Runtime's differ), the
    main reason two correct implementations part on flat backgrounds."""
    from cutie.inference import memory_manager

    original = memory_manager.do_softmax
    if getattr(original, "octorm_counting", False):
        return

    def counting(similarity, top_k=None, **kwargs):
        if top_k is not None and similarity.shape[1] > top_k:
            v = torch.topk(similarity, k=top_k + 1, dim=1)[0]
            _TIES["count"] = int(((v[:, top_k - 1] - v[:, top_k]).abs() < 1e-6).sum())
        return original(similarity, top_k=top_k, **kwargs)

    counting.octorm_counting = True
    memory_manager.do_softmax = counting


class OfficialCutie:
    """Cutie's InferenceCore with hooks for the features; with `perturb`, every weight
    multiplied by (1 + perturb * n), n standard normal from a fixed seed."""

    def __init__(self, src, manifest, checkpoint, perturb=0.0):
        from cutie.inference.inference_core import InferenceCore

        source = manifest["source"]
        if source.get("random_weights"):
            ckpt, seed = None, int(source.get("seed", 0))
        elif checkpoint:
            ckpt, seed = checkpoint, 0
        else:
            sys.exit("the export has real weights: give --checkpoint")
        self.net, cfg = W.load_cutie(src, source.get("model", "small"), ckpt, seed)
        if perturb:
            gen = torch.Generator().manual_seed(12345)
            with torch.no_grad():
                for p in self.net.parameters():
                    p.mul_(1 + perturb * torch.randn(p.shape, generator=gen))
        else:
            weights.check_hash(self.net, source, "the official network")
        self.cfg = cfg
        self.tap = W.TransformerTap(self.net)
        _watch_topk()
        self.frame = manifest["frame"]
        self.resize = manifest["resize"]
        self.fq = manifest["dims"]["feature_queries"]
        self.hw = (manifest["resolution"][0] // 16) * (manifest["resolution"][1] // 16)
        self.core = InferenceCore(self.net, cfg)

    def image(self, rgb):
        return torch.from_numpy(hostio.prep_frame(rgb, self.frame, self.resize))

    @torch.no_grad()
    def prompt(self, annotations, k):
        for rgb, ids in annotations:
            ids = hostio.prep_ids(ids, self.frame)
            onehot = torch.from_numpy(np.stack([ids == i + 1 for i in range(k)]).astype(np.float32))
            self.core.step(self.image(rgb), onehot, objects=list(range(1, k + 1)),
                           idx_mask=False, force_permanent=True)

    def reset(self):
        self.core.clear_non_permanent_memory()

    @torch.no_grad()
    def step(self, rgb):
        self.tap.query = self.tap.aux = None
        _TIES["count"] = None
        self.core.step(self.image(rgb))
        if self.tap.query is None:
            sys.exit("the object transformer did not run on a tracking frame")
        fg = self.tap.fg_pixels()[0].numpy()
        query = self.tap.query.numpy()  # [K, Q, C]
        present = fg > 0
        feats = np.where(present[:, None], query[:, : self.fq].reshape(len(fg), -1), 0).astype(np.float32)
        return present, feats, {"fg": fg.tolist(), "fg_near_ties": self.tap.near_ties()[0].tolist(),
                                "topk_ties": _TIES["count"]}

    def run(self, annotations, frames, starts, k, reset_after_prompt):
        """Prompt, then every frame (clearing at each start but the first, unless
        reset_after_prompt); returns ([(present, feats)], notes, seconds per frame)."""
        t0 = time.time()
        self.prompt(annotations, k)
        t_prompt = time.time() - t0
        out, notes, times = [], [], []
        for i, rgb in enumerate(frames):
            if i in starts and (i > 0 or reset_after_prompt):
                self.reset()
            t1 = time.time()
            present, feats, info = self.step(rgb)
            times.append(time.time() - t1)
            out.append((present, feats))
            notes.append(f"topk-ties {info['topk_ties']}/{self.hw} fg {info['fg']} near-ties "
                         f"{info['fg_near_ties']}")
        return out, notes, t_prompt, times


def noisy_copy(annotations_dir, frames, out, seed=7, amplitude=2):
    """Writes the annotation set and the frames with seeded uniform integer noise in
    [-amplitude, amplitude] per pixel and channel (clipped to 0..255) to out/annotations and
    out/frames; masks and objects.toml are copied as they are."""
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    rng = np.random.default_rng(seed)

    def noisy(rgb):
        n = rng.integers(-amplitude, amplitude + 1, size=rgb.shape)
        return np.clip(rgb.astype(np.int16) + n, 0, 255).astype(np.uint8)

    src = Path(annotations_dir)
    ann = out / "annotations"
    (ann / "frames").mkdir(parents=True)
    shutil.copytree(src / "masks", ann / "masks")
    shutil.copy(src / "objects.toml", ann / "objects.toml")
    for f in sorted((src / "frames").glob("*.png")):
        Image.fromarray(noisy(hostio.load_rgb(f))).save(ann / "frames" / f.name)
    (out / "frames").mkdir()
    for i, rgb in enumerate(frames):
        Image.fromarray(noisy(rgb)).save(out / "frames" / f"{i:05d}.png")
    return ann, out / "frames"


def verdict(label, official, perturbed, records, names, a, notes):
    """Prints the comparison of octorm with the official run, beside the official run's own
    drift; returns whether octorm is within the official code's noise (see the module doc)."""
    k = len(names)
    n = min(len(records), len(official))
    print(f"--- {label}: octorm and the perturbed official run, each against the official run")
    if len(records) != len(official):
        print(f"octorm wrote {len(records)} frames, the reference has {len(official)}")
    print("frame  presence (official / perturbed / octorm)  max |feature diff| over the objects "
          "all three find present or all absent: perturbed, octorm, allowed")
    above, ours_w, sens_w = [], [], []
    flips_ours = flips_sens = 0
    for i in range(n):
        (rp, rf), (pp, pf) = official[i], perturbed[i]
        op = np.array([bool(v) for v in records[i]["present"]])
        of = np.asarray(records[i]["features"], np.float32)
        flips_ours += int((op != rp).sum())
        flips_sens += int((pp != rp).sum())
        same = (op == rp) & (pp == rp)
        ours = float(np.abs(of[same] - rf[same]).max()) if same.any() else 0.0
        sens = float(np.abs(pf[same] - rf[same]).max()) if same.any() else 0.0
        allowed = max(a.tolerance, a.factor * sens)
        ours_w.append(ours)
        sens_w.append(sens)
        if ours > allowed:
            above.append(i)
        flip = bool((op != rp).any())
        if not a.quiet or ours > allowed or flip:
            pres = " / ".join("".join("#" if p else "." for p in x) for x in (rp, pp, op))
            mark = ("  ABOVE" if ours > allowed else "") + ("  presence differs" if flip else "")
            print(f"{i:5d}  {pres:{3 * k + 6}s}  {sens:10.3g}  {ours:10.3g}  {allowed:9.3g}{mark}"
                  + (f"  [{notes[i]}]" if notes and not a.quiet else ""))
    ours_w, sens_w = np.asarray(ours_w), np.asarray(sens_w)
    # A presence flip is a sample of the same noise: octorm's flips are not the perturbed run's,
    # only as many (with slack for small counts).
    flips_allowed = max(2, 2 * flips_sens)
    print(f"summary ({label}): {n} frames, {n * k} object-frames; presence differs from the "
          f"official run on {flips_ours} (octorm) and {flips_sens} (perturbed official); "
          f"allowed for octorm {flips_allowed}")
    if n:
        print(f"  max |feature diff| where presence agrees: octorm {ours_w.max():.3g} (median "
              f"{np.median(ours_w):.3g}), perturbed official {sens_w.max():.3g} (median "
              f"{np.median(sens_w):.3g})")
        for name, w in (("octorm", ours_w), ("perturbed", sens_w)):
            first = next((i for i, v in enumerate(w) if v > a.tolerance), None)
            print(f"  first frame where {name} is above {a.tolerance:g}: "
                  f"{'none' if first is None else first}")
    ok = n == len(official) and not above and flips_ours <= flips_allowed
    why = []
    if above:
        why.append(f"features above the allowance on {len(above)} frames (first {above[0]})")
    if flips_ours > flips_allowed:
        why.append(f"{flips_ours} presence flips, allowed {flips_allowed}")
    print(f"  verdict ({label}): {'PASS' if ok else 'FAIL: ' + '; '.join(why)}")
    return ok


def compare_on(label, a, manifest, names, annotations_dir, frame_dir, starts):
    _, annotations = hostio.load_annotations(annotations_dir)
    k = len(names)
    frames = [hostio.load_rgb(p) for p in hostio.frame_paths(frame_dir)]
    ref = OfficialCutie(a.cutie_src, manifest, a.checkpoint)
    official, notes, t_prompt, times = ref.run(annotations, frames, starts, k, a.reset_after_prompt)
    print(f"official PyTorch ({a.threads} threads): prompt {t_prompt:.2f} s, "
          f"{np.mean(times) * 1000:.0f} ms per frame (median {np.median(times) * 1000:.0f})")
    del ref
    pert = OfficialCutie(a.cutie_src, manifest, a.checkpoint, a.perturbation)
    perturbed, _, _, _ = pert.run(annotations, frames, starts, k, a.reset_after_prompt)
    del pert
    extra = []
    if starts - {0}:
        extra += ["--episode-starts", ",".join(str(s) for s in sorted(starts))]
    if a.reset_after_prompt:
        extra += ["--set", "objects.onnx.cutie_reset_after_prompt=true"]
    records, dt = hostio.run_octorm(a.octorm, a.config, frame_dir, a.export, annotations_dir,
                                    "cutie", Path(a.out) / label.replace(" ", "-"), a.threads,
                                    extra)
    print(f"octorm: {dt:.1f} s for {len(records)} frames (prompt and start-up included)")
    ok = verdict(label, official, perturbed, records, names, a, notes)
    if not a.quiet:
        print("  (topk-ties: query pixels whose top-k boundary is a tie in the official run; "
              "near-ties: pixels within 1e-3 of flipping an object's fg decision)")
    return ok


def main():
    a = parse()
    torch.set_num_threads(a.threads)
    W.add_cutie_to_path(a.cutie_src)
    manifest = json.loads((Path(a.export) / "manifest.json").read_text())
    if manifest["model"] != "cutie":
        sys.exit(f"{a.export}: an export of {manifest['model']}, not cutie")
    names, annotations = hostio.load_annotations(a.annotations)
    if a.make_frames:
        hostio.save_frames(a.octorm, a.config, a.make_frames, a.frames, a.seed)
    if not hostio.octorm_has_features(a.octorm):
        sys.exit(f"{a.octorm} extract has no --features yet: cannot compare")
    paths = hostio.frame_paths(a.frames)
    starts = {0} | {int(x) for x in a.episode_starts.split(",") if x.strip()}
    print(f"{len(annotations)} annotation frames, {len(paths)} frames, K = {len(names)} "
          f"({', '.join(names)}); episodes start at {sorted(starts)}; frame {manifest['frame']} "
          f"({manifest['resize']}), resolution {manifest['resolution']}")
    results = {"frames as given": compare_on("frames as given", a, manifest, names, a.annotations,
                                             a.frames, starts)}
    if a.tie_free:
        ann, frames = noisy_copy(a.annotations, [hostio.load_rgb(p) for p in paths],
                                 Path(a.out) / "tie-free-inputs")
        results["tie-free frames"] = compare_on("tie-free frames", a, manifest, names, ann, frames,
                                                starts)
    print("verdicts: " + "; ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in results.items()))
    sys.exit(0 if all(results.values()) else 1)


if __name__ == "__main__":
    main()
