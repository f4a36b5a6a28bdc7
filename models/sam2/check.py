#!/usr/bin/env python3
"""Compares octorm's SAM2 features with the official SAM2VideoPredictor on the same frames.

    python models/sam2/check.py --octorm target/debug/octorm --config atari/pong.toml \\
        --export /tmp/sam2-export --annotations annotations/atari/pong --frames /tmp/pong-frames \\
        [--checkpoint sam2.1_hiera_small.pt] [--make-frames 60]

Reference side: the `sam2` package's SAM2VideoPredictor, built as the export was (config, size,
post-processing, weights: the manifest's seed when random), driven as a video made of the
annotation frames followed by the frames: add_new_mask for every object on every annotation
frame (frame i), then propagate_in_video; a tracked frame's feature is each object's obj_ptr when
its object_score_logits > 0, else zeros and absent. The predictor normally reads a folder of
JPEGs and resizes them with PIL; here its frame loader (sam2_video_predictor.load_video_frames)
is replaced at run time by one returning the frames resized exactly as octorm resizes them
(bilinear to S x S, ImageNet-normalised), so both sides see the same pixels. The masks are
nearest-resized to S x S as octorm does (the predictor then uses them as they are).

octorm follows the predictor by default: memories rounded to bfloat16, an annotation frame's
memory encoded from the mask's round trip (x20-10, antialiased x1/4 down, bilinear x4 up,
binarised). --fp32-memory keeps memories in float32 on both sides (the predictor by resolving
`torch.bfloat16` to float32 inside sam2_video_predictor only; octorm with
objects.onnx.sam2_fp32_memory); --binary-prompt-mask encodes the binary mask on both sides (the
predictor's memory encoder is handed the binary mask on the annotation frames; octorm with
objects.onnx.sam2_binary_prompt_mask).

Random weights: every object-score logit is then about the same (seed 0 at 512: -0.05), so every
object is absent and a comparison passes on all-zero features. An export made with
--object-score-bias B (export.py; recorded in its manifest) has B added to the object-score
head's last bias, and the predictor here is built with the same B, so objects are present and
their pointers are compared. The network's weights are hashed and compared with the manifest.

octorm side: `octorm extract --frames DIR --features OUT.jsonl --set objects.extractor=sam2
--set objects.model_dir=EXPORT [--set objects.annotations=ANN]`. Prints per frame the presence
of each object on both sides and the max abs feature difference, then a summary; exits 1 when
presence differs or a feature differs by more than --tolerance.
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
sys.path.insert(1, str(HERE.parent / "cutie"))
import hostio  # noqa: E402  (models/cutie/hostio.py: frames, annotations, octorm, comparison)
import weights  # noqa: E402  (models/cutie/weights.py)
import wrappers as W  # noqa: E402


def parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--octorm", required=True)
    p.add_argument("--config", required=True, help="octorm config, e.g. atari/pong.toml")
    p.add_argument("--export", required=True, help="the SAM2 export folder (manifest.json)")
    p.add_argument("--annotations", required=True)
    p.add_argument("--frames", required=True)
    p.add_argument("--checkpoint", help="SAM2 weights, when the export was not random")
    p.add_argument("--make-frames", type=int, metavar="N")
    p.add_argument("--seed", type=int, default=0, help="env seed for --make-frames")
    p.add_argument("--out", default="/tmp/octorm-sam2-check")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--tolerance", type=float, default=1e-3)
    p.add_argument("--fp32-memory", action="store_true",
                   help="keep spatial memories in float32 on both sides (upstream: bfloat16)")
    p.add_argument("--binary-prompt-mask", action="store_true",
                   help="encode annotation frames' memory from the binary mask on both sides")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args()


class _Float32ForBfloat16:
    """Stands in for `torch` inside sam2_video_predictor: everything is torch's, except that
    `torch.bfloat16` (the dtype memories are stored in) is float32."""

    def __getattr__(self, name):
        return torch.float32 if name == "bfloat16" else getattr(torch, name)


class OfficialSam2:
    def __init__(self, manifest, checkpoint, fp32_memory, binary_prompt_mask):
        import sam2.sam2_video_predictor as vp

        source = manifest["source"]
        if source.get("random_weights"):
            ckpt, seed = None, int(source.get("seed", 0))
        elif checkpoint:
            ckpt, seed = checkpoint, 0
        else:
            sys.exit("the export has real weights: give --checkpoint")
        self.S = manifest["resolution"][0]
        self.vp = vp
        self.predictor = W.load_sam2(source.get("config", "sam2.1_hiera_s"), ckpt, seed, self.S,
                                     source.get("postprocessing", True),
                                     float(source.get("object_score_bias", 0.0)))
        weights.check_hash(self.predictor, source, "the official predictor")
        if fp32_memory:
            vp.torch = _Float32ForBfloat16()
        self.binary_prompt_mask = binary_prompt_mask
        self.mean = torch.tensor(W.IMAGENET_MEAN).view(3, 1, 1)
        self.std = torch.tensor(W.IMAGENET_STD).view(3, 1, 1)

    def image(self, rgb):
        x = torch.from_numpy(hostio.prep_frame(rgb, (self.S, self.S), "bilinear"))
        return (x - self.mean) / self.std

    @torch.inference_mode()
    def run(self, annotations, frames, k):
        S, n = self.S, len(annotations)
        images = torch.stack([self.image(rgb) for rgb, _ in annotations] +
                             [self.image(rgb) for rgb in frames])

        def load_video_frames(video_path, image_size, **kwargs):
            assert image_size == S
            return images, S, S

        self.vp.load_video_frames = load_video_frames
        p = self.predictor
        if self.binary_prompt_mask:
            # propagate_in_video_preflight encodes each object's annotation frames in turn
            # (object 0's frames 0..n-1, then object 1's, ...), batch 1: hand its encoder the
            # binary mask as logits (+1 / -1, binarised > 0) instead of the round trip.
            original, calls = p._run_memory_encoder, [0]
            binary = [torch.from_numpy(hostio.prep_ids(ids, (S, S))) for _, ids in annotations]

            def memory_encoder(inference_state, frame_idx, batch_size, high_res_masks,
                               object_score_logits, is_mask_from_pts):
                if is_mask_from_pts and frame_idx < n:
                    obj = calls[0] // n
                    calls[0] += 1
                    m = (binary[frame_idx] == obj + 1).float()[None, None]
                    high_res_masks = m * 2 - 1
                return original(inference_state, frame_idx, batch_size, high_res_masks,
                                object_score_logits, is_mask_from_pts)

            p._run_memory_encoder = memory_encoder
        state = p.init_state(video_path="octorm frames")
        t0 = time.time()
        for i, (_, ids) in enumerate(annotations):
            ids = hostio.prep_ids(ids, (S, S))
            for obj in range(1, k + 1):
                p.add_new_mask(state, frame_idx=i, obj_id=obj, mask=torch.from_numpy(ids == obj))
        out, times, last = [], [], time.time()
        for frame_idx, _, _ in p.propagate_in_video(state):
            if frame_idx < n:
                last = time.time()
                continue
            present, feats = [], []
            for obj_idx in range(k):
                o = state["output_dict_per_obj"][obj_idx]["non_cond_frame_outputs"][frame_idx]
                score = float(o["object_score_logits"].flatten()[0])
                present.append(score > 0)
                feats.append(o["obj_ptr"][0].float().numpy() if score > 0 else
                             np.zeros(o["obj_ptr"].shape[-1], np.float32))
            out.append((np.array(present), np.stack(feats).astype(np.float32)))
            now = time.time()
            times.append(now - last)
            last = now
        return out, times, t0


def main():
    a = parse()
    torch.set_num_threads(a.threads)
    manifest = json.loads((Path(a.export) / "manifest.json").read_text())
    if manifest["model"] != "sam2":
        sys.exit(f"{a.export}: an export of {manifest['model']}, not sam2")
    names, annotations = hostio.load_annotations(a.annotations)
    k = len(names)
    if a.make_frames:
        hostio.save_frames(a.octorm, a.config, a.make_frames, a.frames, a.seed)
    paths = hostio.frame_paths(a.frames)
    print(f"{len(annotations)} annotation frames, {len(paths)} frames, K = {k} ({', '.join(names)}); "
          f"S = {manifest['resolution'][0]}; memories in "
          f"{'float32 (--fp32-memory)' if a.fp32_memory else 'bfloat16 (as upstream)'}; "
          f"annotation memory from the "
          f"{'binary mask (--binary-prompt-mask)' if a.binary_prompt_mask else 'round trip (as upstream)'}; "
          f"object-score bias {manifest['source'].get('object_score_bias', 0.0)}")
    if len(annotations) + len(paths) < manifest["inference"]["max_obj_ptrs"]:
        print("note: the video is shorter than max_obj_ptrs; upstream then divides pointer "
              "offsets by (frames - 1), the graphs by (max_obj_ptrs - 1)")

    ref = OfficialSam2(manifest, a.checkpoint, a.fp32_memory, a.binary_prompt_mask)
    reference, times, _ = ref.run(annotations, [hostio.load_rgb(p) for p in paths], k)
    print(f"official PyTorch ({a.threads} threads): {np.mean(times) * 1000:.0f} ms per tracked "
          f"frame (median {np.median(times) * 1000:.0f})")

    if not hostio.octorm_has_features(a.octorm):
        sys.exit(f"{a.octorm} extract has no --features yet: cannot compare")
    extra = []
    if a.fp32_memory:
        extra += ["--set", "objects.onnx.sam2_fp32_memory=true"]
    if a.binary_prompt_mask:
        extra += ["--set", "objects.onnx.sam2_binary_prompt_mask=true"]
    records, dt = hostio.run_octorm(a.octorm, a.config, a.frames, a.export, a.annotations,
                                    "sam2", a.out, a.threads, extra)
    present = sum(int(p.sum()) for p, _ in reference)
    print(f"the official predictor finds {present} of {len(reference) * k} object-frames present")
    print(f"octorm: {dt:.1f} s for {len(records)} frames (prompt and start-up included)")
    ok = hostio.compare(reference, records, names, a.tolerance, verbose=not a.quiet)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
