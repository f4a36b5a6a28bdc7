#!/usr/bin/env python3
"""PyTorch CPU time per frame of Cutie's own InferenceCore, per part, to compare with
`octorm bench extractor` on the same export and machine (run one after the other).

    python models/cutie/time_upstream.py --cutie-src /path/to/Cutie --export /tmp/cutie-export \\
        --annotations annotations/atari/pong --frames /tmp/pong-frames [--frames-timed 30] [--threads 2]

The annotation set is the prompt (permanent memory); the episode starts after a reset; each of
the first --frames-timed frames is stepped and timed. With a random-weight export the weights
are rebuilt from its manifest's seed (as check.py does).
"""

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import check as C  # noqa: E402
import hostio  # noqa: E402
import wrappers as W  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cutie-src", required=True)
    p.add_argument("--export", required=True)
    p.add_argument("--annotations", required=True)
    p.add_argument("--frames", required=True)
    p.add_argument("--checkpoint")
    p.add_argument("--frames-timed", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    W.add_cutie_to_path(a.cutie_src)
    torch.set_num_threads(a.threads)
    manifest = json.load(open(Path(a.export) / "manifest.json"))
    names, ann = hostio.load_annotations(a.annotations)
    ref = C.OfficialCutie(a.cutie_src, manifest, a.checkpoint)
    net, core = ref.net, ref.core
    acc = collections.defaultdict(float)

    def timed(obj, name, label):
        f = getattr(obj, name)

        def g(*args, **kw):
            t = time.perf_counter()
            r = f(*args, **kw)
            acc[label] += time.perf_counter() - t
            return r

        setattr(obj, name, g)

    timed(net, "encode_image", "encode_image (pixel encoder)")
    timed(net, "transform_key", "encode_image (key projection)")
    timed(core.memory, "read", "readout (memory, fusion, object transformer)")
    timed(net, "segment", "decode (mask decoder, aggregate)")
    timed(net, "encode_mask", "encode_mask (memory frames only)")
    ref.prompt(ann, len(names))
    ref.reset()
    paths = hostio.frame_paths(a.frames)[: a.frames_timed]
    acc.clear()
    tot = []
    for path in paths:
        rgb = hostio.load_rgb(path)
        t = time.perf_counter()
        ref.step(rgb)
        tot.append(time.perf_counter() - t)
    n = len(paths)
    print(f"{n} frames: mean {np.mean(tot) * 1000:.0f} ms, median {np.median(tot) * 1000:.0f} ms, "
          f"min {np.min(tot) * 1000:.0f} ms per frame ({a.threads} threads)")
    for k, v in acc.items():
        print(f"  {k:50s} {v / n * 1000:7.1f} ms/frame")


if __name__ == "__main__":
    main()
