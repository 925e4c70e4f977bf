#!/usr/bin/env python3
"""Time PyTorch eager CPU inference of the reference CSFlow (baseline for the Rust engine).

    python tools/bench_torch.py --model models/csflow-default.safetensors --height 436 --width 1024 --iters 12 \
        --threads 2 --runs 5 --frames examples/frame1.png examples/frame2.png

Frames are resized to HEIGHT x WIDTH if needed (bilinear), padded in 'sintel' mode, and run with torch.no_grad()
and test_mode=True. One warm-up run is excluded. Timed: padding + forward + unpadding (not image decoding).
In test mode the reference runs the mask head and the convex upsampling on the last iteration only (as csflow does);
the official code runs them every iteration, which costs about 10% more at 12 iterations.
Prints one JSON line.
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import cv2
import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "reference"))
from csflow_ref import CSFlow, InputPadder, load_weights  # noqa: E402


def read_rgb(path, height, width):
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit(f"cannot read {path}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[:2] != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="models/csflow-default.safetensors")
    ap.add_argument("--height", type=int, default=436)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--iters", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--frames", nargs=2, default=["examples/frame1.png", "examples/frame2.png"])
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    model = CSFlow().eval()
    load_weights(model, args.model)
    im1 = read_rgb(args.frames[0], args.height, args.width)
    im2 = read_rgb(args.frames[1], args.height, args.width)

    def once():
        padder = InputPadder(im1.shape, mode="sintel")
        a, b = padder.pad(im1, im2)
        _, up, _ = model(a, b, iters=args.iters, test_mode=True)
        return padder.unpad(up)

    times = []
    with torch.no_grad():
        once()  # warm-up, excluded
        for _ in range(args.runs):
            t0 = time.perf_counter()
            once()
            times.append(time.perf_counter() - t0)

    print(json.dumps({
        "runtime": "pytorch",
        "median_s": round(statistics.median(times), 4),
        "runs": [round(t, 4) for t in times],
        "threads": args.threads,
        "iters": args.iters,
        "height": args.height,
        "width": args.width,
        "model": os.path.basename(args.model),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "mask_last_iteration_only": True,
    }))


if __name__ == "__main__":
    main()
