#!/usr/bin/env python3
"""Compares octorm's Cutie features with Cutie's official PyTorch inference on the same frames.

    python models/cutie/check.py --octorm target/debug/octorm --config atari/pong.toml \\
        --export /tmp/cutie-export --annotations annotations/atari/pong --frames /tmp/pong-frames \\
        --cutie-src /path/to/Cutie [--checkpoint cutie-small-mega.pth] [--make-frames 60]

Reference side: Cutie's own `InferenceCore` (eval_config with the export's model, no long-term
memory, mem_every 5, max_mem_frames 5, top_k 30, stagger_updates 5), as OC-STORM drives it: every
annotation frame is stepped with its mask and `force_permanent=True`, then
`clear_non_permanent_memory()` starts the episode and each frame is stepped without a mask. Two
forward hooks read what InferenceCore does not return: the queries after the object
transformer's last block and the aux logits after it; an object's feature is its first 8 queries
flattened when it wins the aux argmax somewhere (fg pixels > 0), else zeros and absent. Frames
are resized exactly as octorm does (manifest `frame` and `resize`), so both sides see the same
pixels; InferenceCore pads them itself.

octorm side: `octorm extract --frames DIR --features OUT.jsonl --set objects.extractor=cutie
--set objects.model_dir=EXPORT [--set objects.annotations=ANN]` (one episode, reset before the
first frame). With --make-frames N the frames are first written by
`octorm extract --steps N --save-frames DIR` (the config's builtin extractor).

Prints per frame the presence of each object on both sides and the max abs feature difference,
then a summary; exits 1 when presence differs or a feature differs by more than --tolerance.
The weights are the export's: its manifest's seed when it was exported with random weights,
else --checkpoint.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import hostio  # noqa: E402
import wrappers as W  # noqa: E402


def parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--octorm", required=True, help="the octorm binary")
    p.add_argument("--config", required=True, help="octorm config, e.g. atari/pong.toml")
    p.add_argument("--export", required=True, help="the Cutie export folder (manifest.json)")
    p.add_argument("--annotations", required=True, help="annotation set (frames/, masks/, objects.toml)")
    p.add_argument("--frames", required=True, help="folder of RGB frames 00000.png, ...")
    p.add_argument("--cutie-src", required=True, help="Cutie checkout (the official code)")
    p.add_argument("--checkpoint", help="Cutie weights, when the export was not random")
    p.add_argument("--make-frames", type=int, metavar="N",
                   help="first write N env frames to --frames with octorm --save-frames")
    p.add_argument("--seed", type=int, default=0, help="env seed for --make-frames")
    p.add_argument("--out", default="/tmp/octorm-cutie-check", help="octorm outputs go here")
    p.add_argument("--threads", type=int, default=2, help="torch and ONNX Runtime threads")
    p.add_argument("--tolerance", type=float, default=1e-3)
    p.add_argument("--quiet", action="store_true", help="summary only")
    return p.parse_args()


class OfficialCutie:
    """Cutie's InferenceCore with hooks for the features."""

    def __init__(self, src, manifest, checkpoint):
        from cutie.inference.inference_core import InferenceCore

        source = manifest["source"]
        if source.get("random_weights"):
            ckpt, seed = None, int(source.get("seed", 0))
        elif checkpoint:
            ckpt, seed = checkpoint, 0
        else:
            sys.exit("the export has real weights: give --checkpoint")
        self.net, cfg = W.load_cutie(src, source.get("model", "small"), ckpt, seed)
        self.core = InferenceCore(self.net, cfg)
        self.tap = W.TransformerTap(self.net)
        self.top_k = int(cfg.top_k)
        self.ties = None
        self._watch_topk()
        self.frame = manifest["frame"]
        self.resize = manifest["resize"]
        self.fq = manifest["dims"]["feature_queries"]
        self.hw = (manifest["resolution"][0] // 16) * (manifest["resolution"][1] // 16)

    def _watch_topk(self):
        """Wraps the memory manager's do_softmax to count, per frame, the query pixels whose
        top-k boundary is a tie (k-th and (k+1)-th similarity within 1e-6): there the tokens
        chosen depend on the top-k implementation's tie order (PyTorch's and ONNX Runtime's
        differ), the main reason two correct implementations part on flat backgrounds."""
        from cutie.inference import memory_manager

        original = memory_manager.do_softmax

        def counting(similarity, top_k=None, **kwargs):
            if top_k is not None and similarity.shape[1] > top_k:
                v = torch.topk(similarity, k=top_k + 1, dim=1)[0]
                self.ties = int(((v[:, top_k - 1] - v[:, top_k]).abs() < 1e-6).sum())
            return original(similarity, top_k=top_k, **kwargs)

        memory_manager.do_softmax = counting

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
        self.core.step(self.image(rgb))
        if self.tap.query is None:
            sys.exit("the object transformer did not run on a tracking frame")
        fg = self.tap.fg_pixels()[0].numpy()
        query = self.tap.query.numpy()  # [K, Q, C]
        present = fg > 0
        feats = np.where(present[:, None], query[:, : self.fq].reshape(len(fg), -1), 0).astype(np.float32)
        return present, feats, {"fg": fg.tolist(), "fg_near_ties": self.tap.near_ties()[0].tolist(),
                                "topk_ties": self.ties}


def main():
    a = parse()
    torch.set_num_threads(a.threads)
    W.add_cutie_to_path(a.cutie_src)
    manifest = json.loads((Path(a.export) / "manifest.json").read_text())
    if manifest["model"] != "cutie":
        sys.exit(f"{a.export}: an export of {manifest['model']}, not cutie")
    names, annotations = hostio.load_annotations(a.annotations)
    k = len(names)

    if a.make_frames:
        hostio.save_frames(a.octorm, a.config, a.make_frames, a.frames, a.seed)
    paths = hostio.frame_paths(a.frames)
    print(f"{len(annotations)} annotation frames, {len(paths)} frames, K = {k} ({', '.join(names)}); "
          f"frame {manifest['frame']} ({manifest['resize']}), resolution {manifest['resolution']}")

    ref = OfficialCutie(a.cutie_src, manifest, a.checkpoint)
    t0 = time.time()
    ref.prompt(annotations, k)
    t_prompt = time.time() - t0
    ref.reset()
    reference, t_frames, notes = [], [], []
    for p in paths:
        t1 = time.time()
        present, feats, info = ref.step(hostio.load_rgb(p))
        t_frames.append(time.time() - t1)
        reference.append((present, feats))
        notes.append(f"topk-ties {info['topk_ties']}/{ref.hw} fg {info['fg']} near-ties "
                     f"{info['fg_near_ties']}")
    print(f"official PyTorch ({a.threads} threads): prompt {t_prompt:.2f} s, "
          f"{np.mean(t_frames) * 1000:.0f} ms per frame (median {np.median(t_frames) * 1000:.0f})")

    if not hostio.octorm_has_features(a.octorm):
        sys.exit(f"{a.octorm} extract has no --features yet: cannot compare")
    records, dt = hostio.run_octorm(a.octorm, a.config, a.frames, a.export, a.annotations,
                                    "cutie", a.out, a.threads)
    print(f"octorm: {dt:.1f} s for {len(records)} frames (prompt and start-up included)")
    ok = hostio.compare(reference, records, names, a.tolerance, verbose=not a.quiet, notes=notes)
    print("  (topk-ties: query pixels whose top-k boundary is a tie in the official run; "
          "near-ties: pixels within 1e-3 of flipping an object's fg decision)")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
