"""Procedural optical-flow scenes with exact ground truth.

A scene is a moving textured background plus several textured foreground layers (ellipses, star-shaped
polygons, thresholded noise blobs), each with its own random affine motion (translation, rotation, scale).
Layers are composed back to front, so occlusions and dis-occlusions occur. The ground-truth flow at a
frame-1 pixel is the motion of the front-most layer covering that pixel (alpha > 0.5), evaluated exactly
from the layer's affine map, so it is also defined for pixels that get occluded or leave the image.

Every layer is rendered in each frame with one bilinear warp straight from its source texture (frame 1 and
frame 2 are resampled the same way, so sharpness is no cue). Textures are photos bundled with scikit-image
plus procedural noise, stripes, checkers and dots. Each frame gets its own photometric jitter and noise.

Everything is vectorised with OpenCV/numpy; a 256x320 scene takes a few milliseconds. A scene is a pure
function of its seed (``make_scene(seed, ...)`` with an int or a tuple of ints).

Conventions: images float32 HxWx3 RGB in [0, 255]; flow float32 HxWx2, channel 0 = x (column), 1 = y (row);
valid float32 HxW (1 everywhere: every frame-1 pixel has an exact motion).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import numpy as np

# Photos bundled in the scikit-image wheel. The Motorcycle stereo pair is held out (it is a validation pair).
PHOTO_NAMES = [
    "astronaut.png", "chelsea.png", "coffee.png", "rocket.jpg", "brick.png", "grass.png", "gravel.png",
    "camera.png", "coins.png", "moon.png", "hubble_deep_field.jpg", "retina.jpg", "ihc.png", "page.png",
    "text.png", "color.png", "cell.png", "clock_motion.png", "microaneurysms.png",
]

_PHOTOS: list[np.ndarray] | None = None


def _load_photos() -> list[np.ndarray]:
    """Loads the bundled photos once (float32 RGB 0..255; grey ones kept with 1 channel, tinted per use)."""
    global _PHOTOS
    if _PHOTOS is not None:
        return _PHOTOS
    import skimage

    data_dir = os.path.join(os.path.dirname(skimage.__file__), "data")
    photos = []
    for name in PHOTO_NAMES:
        path = os.path.join(data_dir, name)
        if not os.path.exists(path):
            continue
        im = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if im is None:
            continue
        if im.ndim == 3 and im.shape[2] == 4:
            im = im[:, :, :3]
        if im.ndim == 3:
            im = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
        if im.dtype == np.uint16:
            im = (im / 257.0).astype(np.float32)
        im = im.astype(np.float32)
        if im.ndim == 3 and np.abs(im - im.mean(axis=2, keepdims=True)).max() < 1:
            im = im[:, :, 0]
        if min(im.shape[:2]) < 64 or im.std() < 8:
            continue
        photos.append(np.ascontiguousarray(im))
    if not photos:
        raise RuntimeError(f"no texture photos found in {data_dir}")
    _PHOTOS = photos
    return photos


# ----------------------------------------------------------------------------------------------------------
# Procedural textures
# ----------------------------------------------------------------------------------------------------------

def _value_noise(rng: np.random.Generator, h: int, w: int, octaves: int, base_cells: float) -> np.ndarray:
    """Multi-octave value noise in roughly [0, 1], shape (h, w)."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    cells = base_cells
    for _ in range(octaves):
        gh, gw = max(2, int(round(h / cells))), max(2, int(round(w / cells)))
        grid = rng.random((gh, gw), dtype=np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= rng.uniform(0.4, 0.7)
        cells = max(1.5, cells / 2.0)
    out /= total
    lo, hi = np.percentile(out, [1, 99])
    return np.clip((out - lo) / max(hi - lo, 1e-3), 0.0, 1.0)


def _colourise(rng: np.random.Generator, grey01: np.ndarray) -> np.ndarray:
    """Maps a [0, 1] field through a random 2- or 3-colour gradient -> HxWx3 in 0..255."""
    n = int(rng.integers(2, 4))
    cols = rng.uniform(0, 255, (n, 3)).astype(np.float32)
    knots = np.linspace(0.0, 1.0, n)
    levels = np.linspace(0.0, 1.0, 1024)
    lut = np.stack([np.interp(levels, knots, cols[:, c]) for c in range(3)], axis=1).astype(np.float32)
    idx = np.clip(grey01 * 1023.0 + 0.5, 0, 1023).astype(np.int32)
    return lut[idx]


def _procedural_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    kind = rng.choice(["noise", "noise", "stripes", "checker", "dots", "colour_noise"])
    h = w = size
    if kind == "noise":
        g = _value_noise(rng, h, w, int(rng.integers(2, 6)), rng.uniform(4, 48))
        return _colourise(rng, g)
    if kind == "colour_noise":
        return np.stack([_value_noise(rng, h, w, int(rng.integers(2, 6)), rng.uniform(3, 40)) for _ in range(3)],
                        axis=2) * 255.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == "stripes":
        ang = rng.uniform(0, math.pi)
        period = rng.uniform(4, 40)
        u = xx * math.cos(ang) + yy * math.sin(ang)
        # Irregular stripes: phase modulated by low-frequency noise (avoids a perfectly periodic pattern).
        phase = _value_noise(rng, h, w, 2, rng.uniform(30, 90)) * rng.uniform(0, 4 * math.pi)
        g = 0.5 + 0.5 * np.sin(2 * math.pi * u / period + phase)
        if rng.random() < 0.5:
            g = (g > 0.5).astype(np.float32) * 0.8 + 0.2 * g
        g = 0.75 * g + 0.25 * _value_noise(rng, h, w, 3, 6)
        return _colourise(rng, g)
    if kind == "checker":
        cell = rng.uniform(6, 40)
        g = ((np.floor(xx / cell) + np.floor(yy / cell)) % 2).astype(np.float32)
        g = 0.7 * g + 0.3 * _value_noise(rng, h, w, 3, 8)
        return _colourise(rng, g)
    # dots: random discs of random colours over a noise background
    img = _colourise(rng, _value_noise(rng, h, w, 3, rng.uniform(8, 40))).astype(np.float32)
    n = int(rng.integers(40, 250))
    for _ in range(n):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        r = int(rng.integers(2, 14))
        cv2.circle(img, c, r, tuple(float(v) for v in rng.uniform(0, 255, 3)), -1, lineType=cv2.LINE_AA)
    return img


def _photo_texture(rng: np.random.Generator) -> np.ndarray:
    photos = _load_photos()
    im = photos[int(rng.integers(0, len(photos)))]
    # random window of at most 640x640 (keeps large photos cheap, varies the content)
    h, w = im.shape[:2]
    ch, cw = min(h, 640), min(w, 640)
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    im = im[y0:y0 + ch, x0:x0 + cw]
    if im.ndim == 2:
        # Grey photo: random tint (per-channel affine), sometimes through a colour gradient.
        if rng.random() < 0.5:
            im = _colourise(rng, im / 255.0)
        else:
            gain = rng.uniform(0.5, 1.2, 3).astype(np.float32)
            off = rng.uniform(-30, 60, 3).astype(np.float32)
            im = im[..., None] * gain + off
    else:
        if rng.random() < 0.3:
            im = im[:, :, rng.permutation(3)]
    if rng.random() < 0.5:
        im = im[:, ::-1]
    if rng.random() < 0.3:
        im = im[::-1]
    return np.ascontiguousarray(im, dtype=np.float32)


def random_texture(rng: np.random.Generator, proc_size: int = 384, photo_prob: float = 0.6) -> np.ndarray:
    if rng.random() < photo_prob:
        return _photo_texture(rng)
    return _procedural_texture(rng, proc_size)


# ----------------------------------------------------------------------------------------------------------
# Affine helpers (3x3 homogeneous matrices mapping source (x, y) to destination (x, y))
# ----------------------------------------------------------------------------------------------------------

def _T(tx: float, ty: float) -> np.ndarray:
    return np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]], np.float64)


def _RS(theta: float, sx: float, sy: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c * sx, -s * sy, 0], [s * sx, c * sy, 0], [0, 0, 1]], np.float64)


def _motion_about(cx: float, cy: float, theta: float, scale: float, tx: float, ty: float) -> np.ndarray:
    """Rotation + isotropic scale about (cx, cy), then translation by (tx, ty)."""
    return _T(cx + tx, cy + ty) @ _RS(theta, scale, scale) @ _T(-cx, -cy)


def _warp(src: np.ndarray, A: np.ndarray, w: int, h: int, border: int) -> np.ndarray:
    """Bilinear warp of src by A (source -> destination). When A shrinks the source, the source is first
    area-resized to about the destination scale, so that textures do not alias (aliasing would make the
    two frames disagree in ways no flow explains)."""
    scale = math.sqrt(abs(np.linalg.det(A[:2, :2])))
    if scale < 0.8 and min(src.shape[:2]) * scale >= 8:
        f = scale * 1.1
        sh, sw = src.shape[:2]
        nh, nw = max(1, int(round(sh * f))), max(1, int(round(sw * f)))
        src = cv2.resize(src, (nw, nh), interpolation=cv2.INTER_AREA)
        # pixel centres: x_small = (x_big + 0.5) * nw / sw - 0.5
        S = np.array([[nw / sw, 0, 0.5 * nw / sw - 0.5], [0, nh / sh, 0.5 * nh / sh - 0.5], [0, 0, 1]])
        A = A @ np.linalg.inv(S)
    return cv2.warpAffine(src, A[:2].astype(np.float64), (w, h), flags=cv2.INTER_LINEAR, borderMode=border,
                          borderValue=0)


# ----------------------------------------------------------------------------------------------------------
# Shapes (rasterised on a canvas in frame-1 image coordinates plus a margin)
# ----------------------------------------------------------------------------------------------------------

def _shape_mask(rng: np.random.Generator, ch: int, cw: int, cx: float, cy: float, radius: float) -> np.ndarray:
    mask = np.zeros((ch, cw), np.float32)
    kind = rng.choice(["ellipse", "polygon", "polygon", "blob"])
    sh = 4  # sub-pixel bits for cv2 drawing
    if kind == "ellipse":
        ax = (int(radius * rng.uniform(0.5, 1.0) * (1 << sh)), int(radius * rng.uniform(0.3, 1.0) * (1 << sh)))
        cv2.ellipse(mask, (int(cx * (1 << sh)), int(cy * (1 << sh))), ax, float(rng.uniform(0, 180)), 0, 360,
                    1.0, -1, lineType=cv2.LINE_AA, shift=sh)
    elif kind == "polygon":
        k = int(rng.integers(3, 11))
        ang = np.sort(rng.uniform(0, 2 * math.pi, k))
        rad = radius * rng.uniform(0.35, 1.0, k)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)
        cv2.fillPoly(mask, [np.round(pts * (1 << sh)).astype(np.int32)], 1.0, lineType=cv2.LINE_AA, shift=sh)
    else:
        # Thresholded noise inside a soft disc: irregular blob, possibly with holes.
        r = int(math.ceil(radius))
        size = 2 * r + 1
        g = _value_noise(rng, size, size, 3, rng.uniform(radius / 4 + 2, radius / 1.5 + 3))
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float32)
        d = np.sqrt(xx * xx + yy * yy) / max(radius, 1.0)
        f = g - 0.9 * d * d
        blob = np.clip((f - rng.uniform(-0.2, 0.2)) * 8.0 + 0.5, 0, 1).astype(np.float32)
        x0, y0 = int(round(cx)) - r, int(round(cy)) - r
        xs0, ys0 = max(0, x0), max(0, y0)
        xs1, ys1 = min(cw, x0 + size), min(ch, y0 + size)
        if xs1 > xs0 and ys1 > ys0:
            mask[ys0:ys1, xs0:xs1] = blob[ys0 - y0:ys1 - y0, xs0 - x0:xs1 - x0]
    return mask


# ----------------------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------------------

@dataclass
class SceneConfig:
    height: int = 256
    width: int = 320
    max_motion_frac: float = 0.3      # largest layer translation as a fraction of the image width
                                      # (of 1.6 x the height for crops wider than that)
    min_layers: int = 2
    max_layers: int = 7
    photo_prob: float = 0.6           # texture from a bundled photo vs procedural
    horizontal_prob: float = 0.15     # stereo-like scenes: every motion a pure horizontal translation
    noise_max: float = 6.0            # max std of additive Gaussian noise per frame (0..255 scale)
    motion_power: float = 1.0         # translation magnitude = max * U(0,1)**power (higher: more small motions)
    background_motion: float = 0.8    # background translation limit relative to the layers'


def _sample_translation(rng: np.random.Generator, maxd: float, horizontal: bool,
                        power: float = 1.0) -> tuple[float, float]:
    mag = maxd * rng.random() ** power
    if horizontal:
        return (mag if rng.random() < 0.5 else -mag), 0.0
    ang = rng.uniform(0, 2 * math.pi)
    return mag * math.cos(ang), mag * math.sin(ang)


def _photometric(rng: np.random.Generator, imgs: list[np.ndarray], noise_max: float) -> list[np.ndarray]:
    """Shared colour jitter for both frames, plus a small independent per-frame change and noise."""
    contrast = rng.uniform(0.7, 1.3)
    bright = rng.uniform(-25, 25)
    sat = rng.uniform(0.6, 1.4)
    gains = rng.uniform(0.9, 1.1, 3).astype(np.float32)
    gamma = math.exp(rng.uniform(-0.25, 0.25))
    blur = rng.uniform(0.4, 1.2) if rng.random() < 0.15 else 0.0
    out = []
    for img in imgs:
        x = img
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * sat
        c = contrast * math.exp(rng.uniform(-0.05, 0.05))
        b = bright + rng.uniform(-5, 5)
        g = gains * rng.uniform(0.98, 1.02, 3).astype(np.float32)
        x = (x - 127.5) * c + 127.5 + b
        x = x * g
        x = 255.0 * np.power(np.clip(x, 0, 255) / 255.0, gamma)
        if blur > 0:
            x = cv2.GaussianBlur(x, (0, 0), blur)
        sigma = rng.uniform(0, noise_max)
        if sigma > 0:
            x = x + rng.normal(0, sigma, x.shape).astype(np.float32)
        out.append(np.clip(x, 0, 255).astype(np.float32))
    return out


def make_scene(seed, cfg: SceneConfig | None = None, motion_scale: float | None = None, layer_ids: bool = False):
    """Returns (img1, img2, flow, valid) for the given seed (int or tuple of ints).

    motion_scale in (0, 1] multiplies the largest translation for this scene; drawn from U(0.2, 1) if None.
    layer_ids=True also returns (ids1, ids2): the front-most layer (alpha > 0.5) per pixel of each frame,
    0 = background (for checks: a frame-1 pixel is visible in frame 2 when ids2 at its target equals ids1).
    """
    frames, flows, ids = _compose(seed, cfg or SceneConfig(), motion_scale, 2)
    valid = np.ones(flows[0].shape[:2], np.float32)
    if layer_ids:
        return frames[0], frames[1], flows[0], valid, ids[0], ids[1]
    return frames[0], frames[1], flows[0], valid


def make_sequence(seed, n_frames: int, cfg: SceneConfig | None = None, motion_scale: float | None = None):
    """A consistent video of `n_frames` frames: every layer keeps its affine motion from frame to frame
    (frame k shows each layer moved by its motion applied k times), so occlusions develop over time.
    Returns (frames, flows): the images, and for each consecutive pair the exact flow at the earlier
    frame's pixels (the motion of the front-most layer there). make_scene(seed) is this with 2 frames."""
    frames, flows, _ = _compose(seed, cfg or SceneConfig(), motion_scale, n_frames)
    return frames, flows


def _compose(seed, cfg: SceneConfig, motion_scale: float | None, n_frames: int):
    """Renders `n_frames` frames of the scene of `seed`; returns (frames, flows, layer ids per frame)."""
    rng = np.random.default_rng(seed)
    H, W = cfg.height, cfg.width
    if motion_scale is None:
        motion_scale = rng.uniform(0.2, 1.0)
    maxd = cfg.max_motion_frac * min(W, 1.6 * H) * motion_scale
    horizontal = rng.random() < cfg.horizontal_prob

    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    ident = np.eye(3)

    # ---- background: a texture covering everything, with a mild camera-like affine motion -------------------
    tex = random_texture(rng, photo_prob=cfg.photo_prob)
    th, tw = tex.shape[:2]
    # texture -> frame-1 image: random scale so the texture covers the image, random rotation and offset
    s = max(W / tw, H / th) * rng.uniform(1.0, 2.0) if rng.random() < 0.7 else rng.uniform(0.5, 2.0)
    theta0 = rng.uniform(-math.pi, math.pi) if rng.random() < 0.3 else rng.uniform(-0.2, 0.2)
    P1 = _T(W / 2 + rng.uniform(-W / 4, W / 4), H / 2 + rng.uniform(-H / 4, H / 4)) @ _RS(theta0, s, s) \
        @ _T(-tw / 2, -th / 2)
    if horizontal:
        M = _T(*_sample_translation(rng, maxd * cfg.background_motion, True, cfg.motion_power))
    else:
        tx, ty = _sample_translation(rng, maxd * cfg.background_motion, False, cfg.motion_power)
        M = _motion_about(rng.uniform(0, W), rng.uniform(0, H), rng.uniform(-0.08, 0.08),
                          math.exp(rng.uniform(-0.08, 0.08)), tx, ty)
    # The motion applied k times moves frame 1 to frame k + 1 (M^0 = I and M^1 = M exactly).
    steps = lambda M: [np.linalg.matrix_power(M, k) for k in range(n_frames)]  # noqa: E731
    frames = [_warp(tex, Mk @ P1, W, H, cv2.BORDER_REFLECT_101) for Mk in steps(M)]
    frames = [f if f.ndim == 3 else np.repeat(f[..., None], 3, axis=2) for f in frames]
    flows = [np.empty((H, W, 2), np.float32) for _ in range(n_frames - 1)]
    D = M - ident
    for flow in flows:
        flow[..., 0] = D[0, 0] * xs + D[0, 1] * ys + D[0, 2]
        flow[..., 1] = D[1, 0] * xs + D[1, 1] * ys + D[1, 2]

    # ---- foreground layers, back to front ---------------------------------------------------------------------
    margin = int(0.25 * max(H, W))
    ch, cw = H + 2 * margin, W + 2 * margin
    C2I = _T(-margin, -margin)  # canvas -> frame-1 image coordinates
    n_layers = int(rng.integers(cfg.min_layers, cfg.max_layers + 1))
    ids = [np.zeros((H, W), np.int16) for _ in range(n_frames)]
    for li in range(n_layers):
        radius = min(H, W) * rng.uniform(0.06, 0.45)
        cx = rng.uniform(-0.1 * W, 1.1 * W) + margin
        cy = rng.uniform(-0.1 * H, 1.1 * H) + margin
        mask = _shape_mask(rng, ch, cw, cx, cy, radius)
        tex = random_texture(rng, photo_prob=cfg.photo_prob)
        th, tw = tex.shape[:2]
        s = rng.uniform(0.3, 1.5) * (2 * radius) / min(th, tw) * rng.uniform(1.0, 3.0)
        Ttex = _T(cx + rng.uniform(-radius, radius), cy + rng.uniform(-radius, radius)) \
            @ _RS(rng.uniform(-math.pi, math.pi), s, s) @ _T(-tw / 2, -th / 2)  # texture -> canvas
        if horizontal:
            M = _T(*_sample_translation(rng, maxd, True, cfg.motion_power))
        else:
            tx, ty = _sample_translation(rng, maxd, False, cfg.motion_power)
            M = _motion_about(cx - margin, cy - margin, rng.uniform(-0.3, 0.3) * (rng.random() < 0.7),
                              math.exp(rng.uniform(-0.2, 0.2) * (rng.random() < 0.7)), tx, ty)
        brightness_change = rng.uniform(0.93, 1.07) if rng.random() < 0.3 else 1.0
        alphas = []
        for k, Mk in enumerate(steps(M)):
            Pk = Mk @ C2I
            a = _warp(mask, Pk, W, H, cv2.BORDER_CONSTANT)
            t = _warp(tex, Pk @ Ttex, W, H, cv2.BORDER_REFLECT_101)
            if t.ndim == 2:
                t = np.repeat(t[..., None], 3, axis=2)
            if k >= 1 and brightness_change != 1.0:
                t = t * brightness_change ** k
            frames[k] = frames[k] * (1 - a[..., None]) + t * a[..., None]
            alphas.append(a)
            ids[k][a > 0.5] = li + 1
        D = M - ident
        for k, flow in enumerate(flows):
            sel = alphas[k] > 0.5
            if sel.any():
                flow[..., 0] = np.where(sel, D[0, 0] * xs + D[0, 1] * ys + D[0, 2], flow[..., 0])
                flow[..., 1] = np.where(sel, D[1, 0] * xs + D[1, 1] * ys + D[1, 2], flow[..., 1])

    return _photometric(rng, frames, cfg.noise_max), flows, ids


def make_batch(seeds, cfg: SceneConfig | None = None):
    """Stacks scenes into numpy arrays: img [B,3,H,W], flow [B,2,H,W], valid [B,H,W] (float32)."""
    items = [make_scene(s, cfg) for s in seeds]
    im1 = np.stack([i[0] for i in items]).transpose(0, 3, 1, 2)
    im2 = np.stack([i[1] for i in items]).transpose(0, 3, 1, 2)
    flow = np.stack([i[2] for i in items]).transpose(0, 3, 1, 2)
    valid = np.stack([i[3] for i in items])
    return (np.ascontiguousarray(im1), np.ascontiguousarray(im2), np.ascontiguousarray(flow),
            np.ascontiguousarray(valid))


def warp_check(img1: np.ndarray, img2: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Backward-warps img2 by the frame-1 flow: reconstructs img1 wherever the pixel stays visible."""
    H, W = flow.shape[:2]
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    return cv2.remap(img2, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


if __name__ == "__main__":
    import argparse
    import time

    ap = argparse.ArgumentParser(description="Generate a few scenes, time them, check GT by warping, save PNGs")
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--size", type=int, nargs=2, default=[256, 320])
    ap.add_argument("--max-motion-frac", type=float, default=0.3)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    cfg = SceneConfig(a.size[0], a.size[1], a.max_motion_frac)
    _load_photos()
    t0 = time.time()
    scenes = [make_scene((123, i), cfg) for i in range(a.n)]
    dt = (time.time() - t0) / a.n
    for i, (im1, im2, fl, va) in enumerate(scenes):
        mag = np.linalg.norm(fl, axis=2)
        rec = warp_check(im1, im2, fl)
        err = np.abs(rec - im1).mean(axis=2)
        inside = ((np.mgrid[0:fl.shape[0], 0:fl.shape[1]][1] + fl[..., 0]) >= 0)
        print(f"scene {i}: |flow| mean {mag.mean():.1f} max {mag.max():.1f} px, "
              f"median warp error {np.median(err[inside]):.2f}")
        if a.out:
            os.makedirs(a.out, exist_ok=True)
            viz = np.concatenate([im1, im2, rec], axis=1)
            cv2.imwrite(os.path.join(a.out, f"scene{i}.png"), cv2.cvtColor(viz.astype(np.uint8), cv2.COLOR_RGB2BGR))
    print(f"{dt * 1000:.1f} ms per scene at {a.size[0]}x{a.size[1]}")
    # determinism
    b = make_scene((123, 0), cfg)
    assert all(np.array_equal(x, y) for x, y in zip(scenes[0], b)), "not deterministic"
    print("deterministic: ok")
