"""Real-domain training pairs: consecutive video frames with OpenCV DIS proxy labels, and still pairs.

Videos (Debian opencv-doc, `examples/data/`), and which part each may be used for:
  * vtest.avi (768x576, static camera, pedestrians): frames 0-599 for training; frames 600 and later are held out
    for validation (tools/train/real_footage.py and train.py's real-footage pass use only those);
  * Megamind.avi (720x528, animation): all frames for training;
  * tree.avi (320x240): held out wholly, used by nothing here (kept clean for a later validation).

Three kinds of item, each a pure function of its seed:
  * "video": frames t and t + gap (gap 1-6, mostly small; order reversed half of the time), both resized by one
    random scale (at least enough to cover the crop: 432x1024 crops come from 1.33-1.6x upscaled vtest frames),
    cropped at one random place, mirrored half of the time. Label: DIS (MEDIUM preset) flow from frame 1 to 2,
    valid only where DIS's own forward-backward check passes (|fw(x) + bw(x + fw(x))|^2 < 0.01 (|fw|^2 + |bw|^2)
    + 0.25, the Sundaram et al. criterion) and the target lies inside the crop. DIS runs on the clean frames;
    independent sensor noise and JPEG compression are added to the network's inputs afterwards.
  * "still": one frame twice (a video frame, or the first frame of a procedural scene), each copy with its own
    noise, a small gain/offset change and JPEG compression half of the time. Label: zero flow everywhere.
  * "synthetic": a procedural scene of tools/train/scenes.py (exact flow), with its largest translation capped
    in pixels so that large crops do not get motions far beyond what the model meets (Motorcycle: <= 83 px).
"""

from __future__ import annotations

import glob
import math
import os
from dataclasses import dataclass

import cv2
import numpy as np

import scenes

VIDEO_DIRS = ["/usr/share/doc/opencv-doc/examples/data", "/tmp/*/doc/usr/share/doc/opencv-doc/examples/data"]
# name -> (first frame, end frame exclusive or None) usable for training
TRAIN_VIDEOS = {"vtest.avi": (0, 600), "Megamind.avi": (0, None)}
VIDEO_WEIGHTS = {"vtest.avi": 0.65, "Megamind.avi": 0.35}
GAPS = np.array([1, 2, 3, 4, 6])
GAP_WEIGHTS = np.array([0.4, 0.25, 0.15, 0.1, 0.1])


def find_video_dir(explicit: str | None = None) -> str:
    candidates = [explicit] if explicit else [d for pat in VIDEO_DIRS for d in sorted(glob.glob(pat))]
    for d in candidates:
        if d and all(os.path.exists(os.path.join(d, v)) for v in TRAIN_VIDEOS):
            return d
    raise FileNotFoundError("no opencv-doc videos (vtest.avi, Megamind.avi): pass --video-dir, or "
                            "`apt-get download opencv-doc && dpkg-deb -x opencv-doc_*.deb DIR`")


def read_frames(path: str, first: int, end: int | None) -> np.ndarray:
    """Frames [first, end) as one uint8 RGB array [N, H, W, 3]."""
    cap = cv2.VideoCapture(path)
    frames, index = [], 0
    while end is None or index < end:
        ok, bgr = cap.read()
        if not ok:
            break
        if index >= first:
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        index += 1
    if not frames:
        raise ValueError(f"{path}: no frames read")
    return np.stack(frames)


@dataclass
class MixConfig:
    video_prob: float = 0.4      # share of items from real video (DIS proxy labels)
    still_prob: float = 0.25     # share of still pairs (zero flow); the rest are procedural scenes
    max_motion_px: float = 128.0  # cap on the procedural scenes' largest translation
    max_motion_frac: float = 0.4
    noise_max: float = 3.0       # sensor noise std (grey levels) added to real frames
    jpeg_prob: float = 0.4
    horizontal_prob: float = 0.15  # share of stereo-like procedural scenes (purely horizontal motions)


def dis_with_check(img1: np.ndarray, img2: np.ndarray):
    """DIS MEDIUM flow 1->2 of uint8 RGB images and its forward-backward validity mask."""
    g1, g2 = (cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) for i in (img1, img2))
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    fw = dis.calc(g1, g2, None)
    bw = dis.calc(g2, g1, None)
    h, w = g1.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    tx, ty = xs + fw[..., 0], ys + fw[..., 1]
    bw_at = cv2.remap(bw, tx, ty, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    err = ((fw + bw_at) ** 2).sum(-1)
    bound = 0.01 * ((fw ** 2).sum(-1) + (bw_at ** 2).sum(-1)) + 0.25
    inside = (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    return fw, ((err < bound) & inside).astype(np.float32)


def _sensor(rng: np.random.Generator, img: np.ndarray, noise_max: float, jpeg_prob: float) -> np.ndarray:
    """Independent per-frame sensor noise and compression of a uint8 RGB image -> float32 0..255."""
    x = img
    if rng.random() < jpeg_prob:
        ok, buf = cv2.imencode(".jpg", x, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(50, 96))])
        x = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    x = x.astype(np.float32)
    sigma = rng.uniform(0, noise_max)
    if sigma > 0:
        x = x + rng.normal(0, sigma, x.shape).astype(np.float32)
    return np.clip(x, 0, 255)


class RealMix:
    """Draws training items of the three kinds (see the module docstring) at a requested size."""

    def __init__(self, cfg: MixConfig, video_dir: str | None = None):
        self.cfg = cfg
        d = find_video_dir(video_dir)
        self.videos = {name: read_frames(os.path.join(d, name), *span) for name, span in TRAIN_VIDEOS.items()}

    def _frames(self, rng, h, w, gap):
        """Two frames `gap` apart of a random training video, scaled, cropped to h x w and mirrored alike."""
        names = list(self.videos)
        name = names[int(rng.choice(len(names), p=[VIDEO_WEIGHTS[n] for n in names]))]
        v = self.videos[name]
        t = int(rng.integers(0, len(v) - gap))
        a, b = v[t], v[t + gap]
        if rng.random() < 0.5:
            a, b = b, a
        fh, fw = a.shape[:2]
        need = max(h / fh, w / fw)
        scale = max(need, rng.uniform(0.6, 1.25)) * (1.0 + 0.15 * rng.random() if need > 1 else 1.0)
        sh, sw = max(h, int(round(fh * scale))), max(w, int(round(fw * scale)))
        y0, x0 = int(rng.integers(0, sh - h + 1)), int(rng.integers(0, sw - w + 1))
        flip = rng.random() < 0.5
        out = []
        for img in (a, b):
            img = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
            img = np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w])
            out.append(np.ascontiguousarray(img[:, ::-1]) if flip else img)
        return out

    def video(self, seed, h, w):
        rng = np.random.default_rng(seed)
        for _ in range(4):  # a scene cut (Megamind) leaves almost nothing valid: draw another pair
            gap = int(rng.choice(GAPS, p=GAP_WEIGHTS))
            a, b = self._frames(rng, h, w, gap)
            flow, valid = dis_with_check(a, b)
            if valid.mean() >= 0.3:
                break
        c = self.cfg
        return _sensor(rng, a, c.noise_max, c.jpeg_prob), _sensor(rng, b, c.noise_max, c.jpeg_prob), flow, valid

    def still(self, seed, h, w):
        rng = np.random.default_rng(seed)
        if rng.random() < 0.7:
            a = self._frames(rng, h, w, 1)[0]
        else:
            cfg = scenes.SceneConfig(h, w, 0.0)
            a = np.clip(scenes.make_scene(seed, cfg)[0], 0, 255).astype(np.uint8)
        c = self.cfg
        pair = []
        for _ in range(2):
            x = _sensor(rng, a, c.noise_max, 0.5)
            pair.append(np.clip(x * rng.uniform(0.97, 1.03) + rng.uniform(-3, 3), 0, 255).astype(np.float32))
        return pair[0], pair[1], np.zeros((h, w, 2), np.float32), np.ones((h, w), np.float32)

    def synthetic(self, seed, h, w):
        c = self.cfg
        frac = min(c.max_motion_frac, c.max_motion_px / min(w, 1.6 * h))
        return scenes.make_scene(seed, scenes.SceneConfig(h, w, frac, horizontal_prob=c.horizontal_prob))

    def kind_for(self, seed) -> str:
        u = np.random.default_rng((*np.atleast_1d(seed), 2**21)).random()
        c = self.cfg
        return "video" if u < c.video_prob else "still" if u < c.video_prob + c.still_prob else "synthetic"

    def item(self, seed, h, w):
        kind = self.kind_for(seed)
        return kind, getattr(self, kind)(seed, h, w)

    def batch(self, seeds, h, w):
        """Stacked like scenes.make_batch: img [B,3,H,W], flow [B,2,H,W], valid [B,H,W], plus the kinds."""
        kinds, items = zip(*(self.item(s, h, w) for s in seeds))
        im1 = np.stack([i[0] for i in items]).transpose(0, 3, 1, 2)
        im2 = np.stack([i[1] for i in items]).transpose(0, 3, 1, 2)
        flow = np.stack([i[2] for i in items]).transpose(0, 3, 1, 2)
        valid = np.stack([i[3] for i in items])
        arrays = (np.ascontiguousarray(x, dtype=np.float32) for x in (im1, im2, flow, valid))
        return (*arrays, list(kinds))


if __name__ == "__main__":
    import argparse
    import time

    ap = argparse.ArgumentParser(description="Draw a few mixed items, time them, write previews")
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--size", type=int, nargs=2, default=[432, 1024])
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    t0 = time.time()
    mix = RealMix(MixConfig())
    print(f"videos loaded in {time.time() - t0:.1f} s: " +
          ", ".join(f"{k} {v.shape}" for k, v in mix.videos.items()))
    for i in range(a.n):
        t0 = time.time()
        kind, (im1, im2, fl, va) = mix.item((99, i), *a.size)
        mag = np.linalg.norm(fl, axis=2)
        print(f"item {i}: {kind}, {time.time() - t0:.2f} s, |flow| mean {mag.mean():.2f} p99 "
              f"{np.percentile(mag, 99):.1f} px, valid {100 * va.mean():.0f}%")
        if a.out:
            os.makedirs(a.out, exist_ok=True)
            viz = np.concatenate([im1, im2, np.repeat(va[..., None] * 255, 3, 2)], axis=1)
            cv2.imwrite(os.path.join(a.out, f"item{i}.png"), cv2.cvtColor(viz.astype(np.uint8), cv2.COLOR_RGB2BGR))
    assert math.isfinite(float(mag.mean()))
