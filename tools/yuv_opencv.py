"""Compares csflow's YUV-to-RGB conversion with OpenCV's cvtColor and writes the fixture that
tests/yuv.rs checks the engine against.

    pip install opencv-python-headless numpy
    python tools/yuv_opencv.py [--out tests/fixtures/yuv/opencv-bt601-limited.bin]

A seeded random 64x32 frame (every code value 0..255, footroom and headroom included) is encoded as
NV12, NV21, I420 (one 4:2:0 chroma) and YUYV, UYVY (one 4:2:2 chroma), converted to RGB by
cvtColor (BT.601 limited range, the only matrix cvtColor has for these formats) and by the formula
documented in src/yuv.rs (re-implemented here in numpy), and the largest differences are printed.
The fixture holds the inputs and OpenCV's outputs, in this order, as raw bytes:
Y (32x64), U420, V420 (16x32 each), U422, V422 (32x32 each), then the RGB of NV12, NV21, I420,
YUYV, UYVY (32x64x3 each).
"""
import argparse

import cv2
import numpy as np

W, H = 64, 32
# BT.601 limited range: y0, cy, rv, gu, gv, bu (round(2^16 * c), see csflow::yuv::Coefficients).
COEFFICIENTS = (16, 76309, 104597, -25675, -53279, 132201)


def formula(y, u, v, clamp_footroom=False):
    y0, cy, rv, gu, gv, bu = COEFFICIENTS
    y = y.astype(np.int64)
    if clamp_footroom:
        y = np.maximum(y, 16)
    luma = cy * (y - y0) + (1 << 15)
    u, v = u.astype(np.int64) - 128, v.astype(np.int64) - 128
    channel = lambda s: np.clip(s >> 16, 0, 255).astype(np.uint8)
    return np.stack([channel(luma + rv * v), channel(luma + gu * u + gv * v), channel(luma + bu * u)], -1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="tests/fixtures/yuv/opencv-bt601-limited.bin")
    args = parser.parse_args()
    rng = np.random.default_rng(16)
    y = rng.integers(0, 256, (H, W), dtype=np.uint8)
    u420, v420 = (rng.integers(0, 256, (H // 2, W // 2), dtype=np.uint8) for _ in range(2))
    u422, v422 = (rng.integers(0, 256, (H, W // 2), dtype=np.uint8) for _ in range(2))

    def interleave(a, b):
        return np.stack([a, b], -1).reshape(a.shape[0], -1)

    def pairs(*samples):  # 4:2:2 packed: four samples per pair of pixels, as a 2-channel image
        return np.stack(samples, -1).reshape(H, W, 2)

    frames = {
        "NV12": (np.concatenate([y, interleave(u420, v420)]), cv2.COLOR_YUV2RGB_NV12),
        "NV21": (np.concatenate([y, interleave(v420, u420)]), cv2.COLOR_YUV2RGB_NV21),
        "I420": (np.concatenate([y, u420.reshape(H // 4, W), v420.reshape(H // 4, W)]), cv2.COLOR_YUV2RGB_I420),
        "YUYV": (pairs(y[:, 0::2], u422, y[:, 1::2], v422), cv2.COLOR_YUV2RGB_YUY2),
        "UYVY": (pairs(u422, y[:, 0::2], v422, y[:, 1::2]), cv2.COLOR_YUV2RGB_UYVY),
    }
    up420 = lambda c: np.repeat(np.repeat(c, 2, 0), 2, 1)
    up422 = lambda c: np.repeat(c, 2, 1)
    outputs = []
    print(f"OpenCV {cv2.__version__}, {W}x{H} random frame, BT.601 limited range")
    for name, (data, code) in frames.items():
        theirs = cv2.cvtColor(data, code)
        u, v = (up422(u422), up422(v422)) if name in ("YUYV", "UYVY") else (up420(u420), up420(v420))
        d = np.abs(theirs.astype(int) - formula(y, u, v).astype(int))
        dc = np.abs(theirs.astype(int) - formula(y, u, v, clamp_footroom=True).astype(int))
        print(f"{name}: max |csflow - cvtColor| = {d.max()} over all pixels, {d[y >= 16].max()} where Y >= 16 "
              f"({(d[y >= 16] > 0).mean():.1%} of those differ by 1); with luma clamped to 16 like cvtColor: {dc.max()}")
        outputs.append(theirs)
    with open(args.out, "wb") as f:
        for a in [y, u420, v420, u422, v422, *outputs]:
            f.write(np.ascontiguousarray(a).tobytes())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
