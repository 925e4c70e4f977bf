#!/usr/bin/env python3
"""Render a deterministic, real-looking frame pair with exact ground-truth optical flow.

    python tools/make_sample_frames.py [--height 436] [--width 1024] [--out examples]

Writes OUT/frame1.png, OUT/frame2.png (RGB8) and OUT/frame1_gt.flo (Middlebury .flo, flow from frame 1 to 2).

Scene: a photo background (skimage's rocket, with gravel detail) that drifts by a few pixels, plus four textured
foreground layers (two ellipses, a polygon, a rotated box) each translating by its own sub-pixel amount (5 to 40 px,
different directions), composed back to front with anti-aliased edges. Each layer is rendered on a canvas with a
margin so nothing is cut off when it moves. The flow of a frame-1 pixel is the motion of the top-most layer covering
it (alpha >= 0.5).
"""

import argparse
import os

import cv2
import numpy as np
import skimage.data

MARGIN = 64
SUPERSAMPLE = 4

# (shape, texture, centre (fx, fy) as fractions of W/H, size (fx, fy), rotation deg, motion (dx, dy) at 436x1024)
LAYERS = [
    ("ellipse", "coffee", (0.78, 0.70), (0.20, 0.42), 20.0, (-6.25, -5.5)),
    ("box", "brick", (0.18, 0.35), (0.17, 0.50), -12.0, (8.5, -29.75)),
    ("polygon", "astronaut", (0.52, 0.40), (0.24, 0.62), 0.0, (-21.5, 13.25)),
    ("ellipse", "chelsea", (0.33, 0.74), (0.19, 0.36), -8.0, (37.75, 6.5)),
]
BACKGROUND_MOTION = (3.5, -1.25)


def _texture(name):
    img = getattr(skimage.data, name)()
    if img.ndim == 2:  # grey textures get a colour tint
        tint = {"brick": (1.0, 0.72, 0.55), "gravel": (0.9, 0.9, 0.85), "grass": (0.6, 0.95, 0.5)}[name]
        img = np.clip(img[..., None].astype(np.float32) * np.array(tint, np.float32), 0, 255)
    return img[..., :3].astype(np.float32)


def _cover(img, h, w):
    """Resize keeping the aspect ratio so that img covers h x w, then centre-crop."""
    s = max(h / img.shape[0], w / img.shape[1])
    nh, nw = int(np.ceil(img.shape[0] * s)), int(np.ceil(img.shape[1] * s))
    r = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC)
    y0, x0 = (nh - h) // 2, (nw - w) // 2
    return r[y0:y0 + h, x0:x0 + w]


def _mask(shape, ch, cw, cx, cy, sx, sy, angle, rng):
    """Anti-aliased alpha mask in [0, 1] on a ch x cw canvas."""
    ss = SUPERSAMPLE
    m = np.zeros((ch * ss, cw * ss), np.uint8)
    centre = (cx * ss, cy * ss)
    if shape == "ellipse":
        cv2.ellipse(m, (int(round(centre[0])), int(round(centre[1]))),
                    (int(round(sx * ss / 2)), int(round(sy * ss / 2))), angle, 0, 360, 255, -1)
    else:
        if shape == "box":
            pts = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
        else:  # irregular polygon
            n = 7
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = rng.uniform(0.32, 0.5, n)
            pts = np.stack([np.cos(ang) * rad, np.sin(ang) * rad], 1)
        t = np.deg2rad(angle)
        rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        pts = (pts * np.array([sx, sy])) @ rot.T * ss + np.array(centre)
        cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 255)
    return cv2.resize(m.astype(np.float32) / 255.0, (cw, ch), interpolation=cv2.INTER_AREA)


def _shift(img, dx, dy):
    """out(p) = img(p - d), bilinear, replicate border."""
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float64)
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def render_pair(height=436, width=1024, motion_scale=None, seed=1234):
    """Return (frame1 uint8 [H,W,3], frame2 uint8 [H,W,3], flow float32 [H,W,2] = (u, v))."""
    rng = np.random.default_rng(seed)
    if motion_scale is None:
        motion_scale = min(height / 436.0, width / 1024.0)
    ch, cw = height + 2 * MARGIN, width + 2 * MARGIN

    bg = _cover(_texture("rocket"), ch, cw)
    detail = _cover(_texture("gravel"), ch, cw)[..., :1] / 255.0
    bg = np.clip(bg * (0.75 + 0.5 * detail), 0, 255)

    dbg = np.array(BACKGROUND_MOTION) * motion_scale
    f1 = bg.copy()
    f2 = _shift(bg, *dbg)
    flow = np.empty((ch, cw, 2), np.float32)
    flow[...] = dbg

    for shape, tex, (fx, fy), (fsx, fsy), angle, motion in LAYERS:
        cx, cy = MARGIN + fx * width, MARGIN + fy * height
        sx, sy = fsx * width, fsy * height
        alpha = _mask(shape, ch, cw, cx, cy, sx, sy, angle, rng)
        # texture: photo covering the object's bounding box, placed on the full canvas
        ext = int(np.ceil(max(sx, sy) * 1.2)) + 2
        patch = _cover(_texture(tex), ext, ext)
        patch = patch * rng.uniform(0.85, 1.15, 3).astype(np.float32)  # per-object colour cast
        layer = np.zeros((ch, cw, 3), np.float32)
        x0, y0 = int(round(cx - ext / 2)), int(round(cy - ext / 2))
        xa, ya = max(x0, 0), max(y0, 0)
        xb, yb = min(x0 + ext, cw), min(y0 + ext, ch)
        layer[ya:yb, xa:xb] = patch[ya - y0:yb - y0, xa - x0:xb - x0]
        d = np.array(motion) * motion_scale
        a1 = alpha[..., None]
        a2 = _shift(alpha, *d)[..., None]
        f1 = f1 * (1 - a1) + layer * a1
        f2 = f2 * (1 - a2) + _shift(layer, *d) * a2
        flow[alpha >= 0.5] = d

    crop = (slice(MARGIN, MARGIN + height), slice(MARGIN, MARGIN + width))
    to8 = lambda x: np.clip(np.round(x[crop]), 0, 255).astype(np.uint8)
    return to8(f1), to8(f2), np.ascontiguousarray(flow[crop])


def write_flo(path, flow):
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        np.array([202021.25], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        flow.astype("<f4").tofile(f)


def read_flo(path):
    with open(path, "rb") as f:
        assert np.fromfile(f, "<f4", 1)[0] == 202021.25, "bad .flo magic"
        w, h = np.fromfile(f, "<i4", 2)
        return np.fromfile(f, "<f4", 2 * w * h).reshape(h, w, 2)


def write_png(path, rgb):
    cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--height", type=int, default=436)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples"))
    args = ap.parse_args()
    f1, f2, flow = render_pair(args.height, args.width)
    os.makedirs(args.out, exist_ok=True)
    write_png(os.path.join(args.out, "frame1.png"), f1)
    write_png(os.path.join(args.out, "frame2.png"), f2)
    write_flo(os.path.join(args.out, "frame1_gt.flo"), flow)
    mag = np.linalg.norm(flow, axis=-1)
    print(f"wrote {args.out}/frame1.png, frame2.png, frame1_gt.flo ({args.height}x{args.width}), "
          f"|flow| max {mag.max():.2f} px")


if __name__ == "__main__":
    main()
