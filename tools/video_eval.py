"""Warm start on procedural videos: EPE against refinement iterations, with and without warm start.

Makes consistent multi-frame sequences with exact ground truth (tools/train/scenes.py make_sequence),
writes them to a temporary directory (PNG frames, .flo ground truth per pair), runs `csflow video` on each
with every iteration count and warm-start mode, and prints a Markdown table of the mean end-point error
over the pairs that warm start can change (every pair after a sequence's first).

    pip install numpy opencv-python-headless scikit-image
    python tools/video_eval.py [--csflow target/release/csflow] [--sequences 4] [--frames 8]

The bundled model was trained on pairs of these scenes, not on sequences; frames are 256x320 by default.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "train"))
import scenes  # noqa: E402

TAG = 202021.25


def write_flo(path: str, flow: np.ndarray) -> None:
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        np.array([TAG], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        flow.astype("<f4").tofile(f)


def read_flo(path: str) -> np.ndarray:
    with open(path, "rb") as f:
        tag = np.fromfile(f, "<f4", 1)[0]
        assert tag == TAG, f"{path}: not a .flo file"
        w, h = np.fromfile(f, "<i4", 2)
        return np.fromfile(f, "<f4", 2 * w * h).reshape(h, w, 2)


def export(root: str, n_sequences: int, n_frames: int, cfg: scenes.SceneConfig) -> list[str]:
    dirs = []
    for s in range(n_sequences):
        frames, flows = scenes.make_sequence((2026, 10, s), n_frames, cfg, motion_scale=1.0)
        d = os.path.join(root, f"seq{s}")
        os.makedirs(os.path.join(d, "frames"))
        for k, im in enumerate(frames):
            bgr = cv2.cvtColor(np.round(im).astype(np.uint8), cv2.COLOR_RGB2BGR)
            cv2.imwrite(os.path.join(d, "frames", f"{k:03d}.png"), bgr)
        for k, fl in enumerate(flows):
            write_flo(os.path.join(d, f"gt_{k:03d}.flo"), fl)
        dirs.append(d)
    return dirs


def epe(csflow: str, seq: str, iters: int, warm: str, precision: str) -> list[float]:
    out = os.path.join(seq, f"out-{warm}-{iters}-{precision}")
    cmd = [csflow, "video", os.path.join(seq, "frames"), "-o", out, "--iters", str(iters), "--quiet",
           "--precision", precision]
    if warm != "off":
        cmd += ["--warm-start-mode", warm]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    names = sorted(n for n in os.listdir(out) if n.endswith(".flo"))
    errors = []
    for k, name in enumerate(names):
        gt = read_flo(os.path.join(seq, f"gt_{k:03d}.flo"))
        est = read_flo(os.path.join(out, name))
        errors.append(float(np.linalg.norm(est - gt, axis=2).mean()))
    return errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--csflow", default="target/release/csflow")
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", type=int, nargs=2, default=[256, 320], metavar=("H", "W"))
    ap.add_argument("--max-motion-frac", type=float, default=0.04, help="largest per-frame motion / width")
    ap.add_argument("--iters", type=int, nargs="+", default=[1, 2, 4, 8, 12])
    ap.add_argument("--precision", default="f32")
    a = ap.parse_args()
    cfg = scenes.SceneConfig(a.size[0], a.size[1], a.max_motion_frac)
    modes = ["off", "add", "replace"]
    with tempfile.TemporaryDirectory(prefix="csflow-video-") as root:
        seqs = export(root, a.sequences, a.frames, cfg)
        mags = [np.linalg.norm(read_flo(os.path.join(s, f"gt_{k:03d}.flo")), axis=2).mean()
                for s in seqs for k in range(a.frames - 1)]
        print(f"{a.sequences} sequences of {a.frames} frames at {a.size[1]}x{a.size[0]}, mean motion "
              f"{np.mean(mags):.1f} px per frame, precision {a.precision}; EPE (px) over the "
              f"{a.sequences * (a.frames - 2)} pairs after each sequence's first\n")
        print("| iterations | " + " | ".join(f"warm start {m}" for m in modes) + " |")
        print("|---|" + "---|" * len(modes))
        for iters in a.iters:
            row = []
            for mode in modes:
                errs = [e for s in seqs for e in epe(a.csflow, s, iters, mode, a.precision)[1:]]
                row.append(f"{np.mean(errs):.2f}")
            print(f"| {iters} | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
