#!/usr/bin/env python3
"""csflow against PyTorch eager on the same weights, size, iterations and threads, measured in one run.

    python tools/bench_compare.py [--height 436 --width 1024 --iters 12 --threads 2 --runs 5 --model FILE]

Builds nothing: run `cargo build --release` first. Prints each runtime's JSON line, then a summary line with
the medians and the ratio. PyTorch is optional: without it only csflow is timed.
"""

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_json(cmd):
    out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
    line = [l for l in out.splitlines() if l.startswith("{")][-1]
    print(line, flush=True)
    return json.loads(line)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/csflow-default.safetensors")
    ap.add_argument("--height", type=int, default=436)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--iters", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--frames", nargs=2, default=["examples/frame1.png", "examples/frame2.png"])
    a = ap.parse_args()
    size = ["--height", str(a.height), "--width", str(a.width), "--iters", str(a.iters),
            "--threads", str(a.threads), "--runs", str(a.runs)]
    ours = run_json([os.path.join("target", "release", "csflow"), "bench", *a.frames, "--model", a.model, *size])
    try:
        import torch  # noqa: F401
    except ImportError:
        print("PyTorch is not installed: peer not measured", file=sys.stderr)
        return
    peer = run_json([sys.executable, "tools/bench_torch.py", "--model", a.model, "--frames", *a.frames, *size])
    print(f"{a.height}x{a.width}, {a.iters} iterations, {a.threads} threads: csflow {ours['median_s']:.3f} s, "
          f"PyTorch {peer['median_s']:.3f} s, speed-up x{peer['median_s'] / ours['median_s']:.2f}")


if __name__ == "__main__":
    main()
