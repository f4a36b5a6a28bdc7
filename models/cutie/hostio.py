"""What the check scripts (cutie/check.py, sam2/check.py) share: reading frames and annotation
sets, octorm's frame preprocessing (src/objects/onnx.rs `Preprocess`) in numpy, running
`octorm extract`, and comparing its features with a reference run."""

import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from PIL import Image

F32 = np.float32


# --- images and annotation sets -----------------------------------------------------------------

def load_rgb(path):
    im = Image.open(path)
    if im.mode != "RGB":
        sys.exit(f"{path}: an RGB PNG expected, found mode {im.mode}")
    return np.asarray(im, np.uint8)


def load_ids(path):
    im = Image.open(path)
    if im.mode not in ("P", "L"):
        sys.exit(f"{path}: an 8-bit palette PNG expected, found mode {im.mode}")
    return np.asarray(im, np.uint8)


def frame_paths(folder):
    paths = []
    i = 0
    while (Path(folder) / f"{i:05d}.png").is_file():
        paths.append(Path(folder) / f"{i:05d}.png")
        i += 1
    if not paths:
        sys.exit(f"{folder}: no frames 00000.png, 00001.png, ...")
    return paths


def load_annotations(folder):
    """(names, [(rgb uint8 [h, w, 3], ids uint8 [h, w])...]) of DIR/frames, DIR/masks and
    DIR/objects.toml."""
    folder = Path(folder)
    meta = tomllib.loads((folder / "objects.toml").read_text())
    names = list(meta["names"])
    frames = []
    for f in sorted((folder / "frames").glob("*.png")):
        rgb = load_rgb(f)
        ids = load_ids(folder / "masks" / f.name)
        if ids.shape != rgb.shape[:2]:
            sys.exit(f"{folder / 'masks' / f.name}: size {ids.shape} differs from its frame")
        frames.append((rgb, ids))
    if not frames:
        sys.exit(f"{folder}/frames: no annotation frames")
    return names, frames


# --- octorm's preprocessing -----------------------------------------------------------------------

def nearest_index(dst, src):
    """octorm's nearest rule: source index floor((i + 0.5) * src / dst), clamped."""
    i = np.arange(dst, dtype=np.float64)
    return np.minimum(np.floor((i + 0.5) * src / dst).astype(np.int64), src - 1)


def _taps(dst, src):
    scale = F32(src) / F32(dst)
    s = np.maximum((np.arange(dst, dtype=F32) + F32(0.5)) * scale - F32(0.5), F32(0))
    i0 = np.minimum(np.floor(s).astype(np.int64), src - 1)
    i1 = np.minimum(i0 + 1, src - 1)
    return i0, i1, (s - i0.astype(F32)).astype(F32)


def bilinear(planes, dh, dw):
    """[C, sh, sw] float32 -> [C, dh, dw]: half-pixel centres, clamped, no antialiasing; each
    output is lerp_y(lerp_x(row y0), lerp_x(row y1)) in float32, as octorm computes it."""
    _, sh, sw = planes.shape
    y0, y1, ly = _taps(dh, sh)
    x0, x1, lx = _taps(dw, sw)

    def rows(r):
        return r[:, :, x0] * (F32(1) - lx) + r[:, :, x1] * lx

    top, bottom = rows(planes[:, y0]), rows(planes[:, y1])
    ly = ly[None, :, None]
    return (top * (F32(1) - ly) + bottom * ly).astype(F32)


def prep_frame(rgb, frame, resize):
    """uint8 [h, w, 3] -> float32 [3, fh, fw] in [0, 1], resized as the manifest says (not
    padded: both upstream inference paths pad themselves, by the same rule)."""
    fh, fw = frame
    x = rgb.astype(F32).transpose(2, 0, 1) / F32(255)
    if x.shape[1:] == (fh, fw):
        return np.ascontiguousarray(x)
    if resize == "nearest":
        return np.ascontiguousarray(x[:, nearest_index(fh, x.shape[1])][:, :, nearest_index(fw, x.shape[2])])
    return bilinear(x, fh, fw)


def prep_ids(ids, frame):
    fh, fw = frame
    return ids[nearest_index(fh, ids.shape[0])][:, nearest_index(fw, ids.shape[1])]


# --- octorm --------------------------------------------------------------------------------------

def ort_library():
    """The ONNX Runtime shared library of the Python package, for octorm (ORT_DYLIB_PATH)."""
    if os.environ.get("ORT_DYLIB_PATH"):
        return os.environ["ORT_DYLIB_PATH"]
    import onnxruntime

    capi = Path(onnxruntime.__file__).parent / "capi"
    libs = sorted(capi.glob("libonnxruntime.so*")) + sorted(capi.glob("onnxruntime.dll")) + \
        sorted(capi.glob("libonnxruntime*.dylib"))
    return str(libs[0]) if libs else None


def octorm_env():
    env = dict(os.environ)
    lib = ort_library()
    if lib:
        env["ORT_DYLIB_PATH"] = lib
    return env


def octorm_has_features(binary):
    r = subprocess.run([binary, "extract", "--help"], capture_output=True, text=True)
    return "--features" in r.stdout


def save_frames(binary, config, steps, folder, seed=0, extra=()):
    """`octorm extract --steps N --save-frames DIR` with the builtin extractor (cheap)."""
    cmd = [binary, "extract", "--config", config, "--steps", str(steps), "--seed", str(seed),
           "--save-frames", str(folder), "--out", str(Path(folder).parent / "save-frames-run"),
           *extra]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=octorm_env())


def run_octorm(binary, config, frames, export, annotations, extractor, out_dir, threads=0,
               extra=()):
    """Runs `octorm extract --frames` with the export (and `extra` arguments, e.g.
    `--episode-starts 0,40`); returns (records, seconds)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    features = out_dir / f"{extractor}-features.jsonl"
    cmd = [binary, "extract", "--config", config, "--frames", str(frames),
           "--features", str(features), "--out", str(out_dir / f"{extractor}-extract"),
           "--set", f"objects.extractor={extractor}",
           "--set", f"objects.model_dir={Path(export).resolve()}",
           "--set", f"objects.onnx.threads={threads}"]
    if annotations:
        cmd += ["--set", f"objects.annotations={Path(annotations).resolve()}"]
    cmd += list(extra)
    print("+", " ".join(cmd), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True, env=octorm_env())
    dt = time.time() - t0
    records = [json.loads(line) for line in features.read_text().splitlines() if line.strip()]
    return records, dt


# --- comparison ----------------------------------------------------------------------------------

def compare(reference, records, names, feature_tol=1e-3, verbose=True, notes=None):
    """reference: per frame (present [K] bools, features [K, D] float32). records: octorm's JSON
    lines. Prints a line per frame and a summary; returns True when every frame agrees on
    presence and every feature is within feature_tol."""
    if len(records) != len(reference):
        print(f"octorm wrote {len(records)} frames, the reference has {len(reference)}")
    n = min(len(records), len(reference))
    k = len(names)
    worst, agree_frames, agree_objects = [], 0, 0
    print(f"frame  presence (reference / octorm; objects {', '.join(names)})  max |feature diff|"
          + ("  per object" if verbose else ""))
    for i in range(n):
        rp, rf = reference[i]
        rec = records[i]
        if rec.get("frame", i) != i:
            print(f"  record {i} names frame {rec.get('frame')}")
        op = [bool(v) for v in rec["present"]]
        of = np.asarray(rec["features"], np.float32)
        per = [float(np.abs(of[j] - rf[j]).max()) if of[j].size else 0.0 for j in range(k)]
        worst.append(max(per))
        same = [op[j] == bool(rp[j]) for j in range(k)]
        agree_objects += sum(same)
        agree_frames += all(same)
        if verbose:
            pres = "".join("#" if p else "." for p in rp) + " / " + "".join("#" if p else "." for p in op)
            mark = "" if all(same) else "  PRESENCE DIFFERS"
            note = f"  [{notes[i]}]" if notes else ""
            print(f"{i:5d}  {pres:9s}  {max(per):10.3g}  " + " ".join(f"{d:.2g}" for d in per) + mark + note)
    w = np.asarray(worst, np.float64)
    print("summary:")
    print(f"  frames compared: {n}; presence agrees on {agree_frames}/{n} frames, "
          f"{agree_objects}/{n * k} object-frames")
    if n:
        print(f"  max |feature diff| per frame: median {np.median(w):.3g}, mean {w.mean():.3g}, "
              f"max {w.max():.3g} (frame {int(w.argmax())}); frames above {feature_tol:g}: "
              f"{int((w > feature_tol).sum())}")
        first = next((i for i, v in enumerate(w) if v > feature_tol), None)
        if first is not None:
            print(f"  first frame above {feature_tol:g}: {first}")
    return n == len(reference) and agree_frames == n and bool((w <= feature_tol).all())
