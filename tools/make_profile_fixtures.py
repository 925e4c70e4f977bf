#!/usr/bin/env python3
"""Small frame pairs with exact ground-truth flow for the precision-profile tolerance tests (tests/profiles.rs).

    python tools/make_profile_fixtures.py [--out tests/fixtures/pairs] [--height H --width W]
    python tools/make_profile_fixtures.py --calibration 6 --out models/calibration --height 256 --width 320

The second form writes the int8 calibration pairs of the bundled model (other seeds, no ground truth).

Renders three procedural scenes with tools/train/scenes.py (the training generator: textured layers with
random affine motions over a moving background) and writes, per scene NAME,

    NAME_1.png, NAME_2.png   frames 1 and 2, RGB8
    NAME_gt.flo              exact flow from frame 1 to frame 2 (Middlebury .flo, float32 (u, v))

The seeds' first component is one no training or validation run uses, so these scenes are held out. The output
is a pure function of the seeds and the library versions (numpy, OpenCV, the scikit-image photos), printed
at the end. The size is kept small (the network needs 121x121 or more) because a .flo is 8 bytes per pixel.
"""

import argparse
import os
import sys

import cv2
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tools", "train"))
import scenes  # noqa: E402

# Training uses seeds (train_seed < 2**31, step, index); validation (2**40 + 7, index).
FIXTURE_SEED = 2**40 + 101
CALIBRATION_SEED = 2**40 + 202

# name, seed index, motion scale (x the generator's largest translation: 0.3 x the smaller side-ish)
PAIRS = [
    ("small", 0, 0.3),
    ("medium", 1, 0.6),
    ("large", 2, 0.9),
]


def write_flo(path, flow):
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        np.array([202021.25], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        np.ascontiguousarray(flow, "<f4").tofile(f)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(ROOT, "tests", "fixtures", "pairs"))
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--calibration", type=int, default=0, help="write this many calibration pairs instead")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    os.makedirs(a.out, exist_ok=True)
    cfg = scenes.SceneConfig(a.height, a.width)
    total = 0
    seed, pairs = FIXTURE_SEED, PAIRS
    if a.calibration:
        seed = CALIBRATION_SEED
        pairs = [(f"calib{i:02d}", i, PAIRS[i % 3][2]) for i in range(a.calibration)]
    for name, index, motion_scale in pairs:
        img1, img2, flow, _ = scenes.make_scene((seed, index), cfg, motion_scale=motion_scale)
        paths = [os.path.join(a.out, f"{name}_{k}.png") for k in (1, 2)]
        for path, img in zip(paths, (img1, img2)):
            rgb = np.clip(np.round(img), 0, 255).astype(np.uint8)
            cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if not a.calibration:
            paths.append(os.path.join(a.out, f"{name}_gt.flo"))
            write_flo(paths[-1], flow)
        size = sum(os.path.getsize(p) for p in paths)
        total += size
        mag = np.linalg.norm(flow, axis=2)
        print(f"{name}: {a.height}x{a.width} (HxW), |flow| mean {mag.mean():.1f} px, max {mag.max():.1f} px, "
              f"{size / 1024:.0f} KiB")
    import skimage

    print(f"total {total / 1024:.0f} KiB in {a.out} (numpy {np.__version__}, OpenCV {cv2.__version__}, "
          f"scikit-image {skimage.__version__})")


if __name__ == "__main__":
    main()
