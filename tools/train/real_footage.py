#!/usr/bin/env python3
"""How believable a csflow model is on real footage, next to OpenCV DIS (MEDIUM preset) in the same run.

    cargo build --release
    python tools/train/real_footage.py [--model FILE] [--video vtest.avi] [--out DIR] [--json FILE]

Needs only numpy, opencv-python-headless and scikit-image (for Motorcycle); csflow runs through its CLI
(`target/release/csflow flow`, f32). Reports:
  * identical frames: the mean flow magnitude when a frame is given twice (the answer is 0): the sample frame,
    a held-out video frame, the Motorcycle left image;
  * held-out video from a static camera (vtest.avi, 768x576, frames 600 and later: training must only use
    frames 0-599): per consecutive pair, the warping error (mean |I1 - I2(x + flow)| in grey levels over pixels
    that land inside the frame) of csflow and DIS, and the share of the pixels DIS finds static (|flow| < 0.5 px)
    where csflow reports more than 1 px;
  * Motorcycle (Middlebury 2014 via scikit-image) at 436x1024, 24 iterations: EPE and Fl-all of both;
and writes the colour pictures (one colour scale for both methods) of the first held-out pair under --out.
vtest.avi is in Debian's opencv-doc: `apt-get download opencv-doc && dpkg-deb -x opencv-doc_*.deb DIR`.
"""

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
from metrics import flow_metrics  # noqa: E402

VIDEO_SEARCH = ["/usr/share/doc/opencv-doc/examples/data/vtest.avi", "/tmp/*/doc/usr/share/doc/opencv-doc/examples/data/vtest.avi"]
HELD_OUT_FIRST_FRAME = 600


def csflow_flow(exe, model, img1, img2, iters=None):
    """csflow's f32 flow of two RGB uint8 images (H x W x 2)."""
    with tempfile.TemporaryDirectory() as d:
        paths = [os.path.join(d, f"{i}.png") for i in (1, 2)]
        for p, img in zip(paths, (img1, img2)):
            cv2.imwrite(p, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out = os.path.join(d, "flow.flo")
        cmd = [exe, "flow", *paths, "-o", out, "--threads", "2"]
        cmd += ["--model", model] if model else []
        cmd += ["--iters", str(iters)] if iters else []
        subprocess.run(cmd, check=True, capture_output=True)
        with open(out, "rb") as f:
            data = f.read()
        w, h = np.frombuffer(data[4:12], np.int32).tolist()
        return np.frombuffer(data[12:], np.float32).reshape(h, w, 2).copy()


def dis_flow(img1, img2):
    grey = [cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) for i in (img1, img2)]
    return cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(grey[0], grey[1], None)


def warping_error(img1, img2, flow):
    """Mean |I1(x) - I2(x + flow(x))| in grey levels, over pixels whose target lies inside the frame."""
    g1, g2 = (cv2.cvtColor(i, cv2.COLOR_RGB2GRAY).astype(np.float32) for i in (img1, img2))
    h, w = g1.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    mx, my = xs + flow[..., 0], ys + flow[..., 1]
    warped = cv2.remap(g2, mx, my, cv2.INTER_LINEAR)
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    return float(np.abs(g1 - warped)[inside].mean())


def magnitude(flow):
    return np.sqrt((flow.astype(np.float64) ** 2).sum(-1))


def colour(flow, scale):
    """Middlebury-style colour picture: hue = direction, saturation = magnitude / scale."""
    mag = magnitude(flow)
    hue = (np.degrees(np.arctan2(-flow[..., 1], -flow[..., 0])) + 180.0) / 2.0
    hsv = np.stack([hue, np.clip(mag / scale, 0, 1) * 255, np.full_like(mag, 255)], -1).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def video_pairs(path, count, gap):
    cap = cv2.VideoCapture(path)
    frames = []
    index = 0
    wanted = {HELD_OUT_FIRST_FRAME + k * 20 + d for k in range(count) for d in (0, gap)}
    while len(frames) < len(wanted):
        ok, bgr = cap.read()
        if not ok:
            break
        if index in wanted:
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        index += 1
    return [(frames[2 * k], frames[2 * k + 1]) for k in range(len(frames) // 2)]


def motorcycle():
    import skimage
    d = os.path.join(os.path.dirname(skimage.__file__), "data")
    left, right = (cv2.cvtColor(cv2.imread(os.path.join(d, f"motorcycle_{s}.png")), cv2.COLOR_BGR2RGB)
                   for s in ("left", "right"))
    disp = np.load(os.path.join(d, "motorcycle_disp.npz"))["arr_0"].astype(np.float32)
    h, w = 436, 1024
    left, right = (cv2.resize(i, (w, h), interpolation=cv2.INTER_LINEAR) for i in (left, right))
    disp = cv2.resize(disp, (w, h), interpolation=cv2.INTER_NEAREST) * (w / disp.shape[1])
    gt = np.stack([-disp, np.zeros_like(disp)], -1)
    return left, right, gt, np.isfinite(disp)


def evaluate(flow_fn, pairs, identical, moto, picture_dir=None):
    """The real-footage metrics of one flow method. flow_fn(img1, img2, iters) -> H x W x 2 (iters None: the
    model's default); pairs: held-out consecutive video frames; identical: {name: image} given twice; moto:
    motorcycle()'s (left, right, gt, valid). DIS medium runs on the same pairs. Returns the report dict."""
    report = {"identical_frames_mean_px": {k: float(magnitude(flow_fn(i, i, None)).mean())
                                           for k, i in identical.items()}}
    rows = []
    for k, (f1, f2) in enumerate(pairs):
        ours, dis = flow_fn(f1, f2, None), dis_flow(f1, f2)
        static = magnitude(dis) < 0.5
        rows.append({"pair": k, "csflow_warp": warping_error(f1, f2, ours), "dis_warp": warping_error(f1, f2, dis),
                     "zero_warp": warping_error(f1, f2, np.zeros_like(dis)),
                     "static_share": float(static.mean()),
                     "moving_on_static": float((magnitude(ours)[static] > 1.0).mean()),
                     "csflow_mean_px": float(magnitude(ours).mean()), "dis_mean_px": float(magnitude(dis).mean())})
        if k == 0 and picture_dir:
            scale = max(1.0, float(np.percentile(magnitude(dis), 99.5)))
            for name, flow in (("csflow", ours), ("dis", dis)):
                cv2.imwrite(os.path.join(picture_dir, f"video-pair0-{name}.png"), colour(flow, scale))
            cv2.imwrite(os.path.join(picture_dir, "video-pair0-frame1.png"), cv2.cvtColor(f1, cv2.COLOR_RGB2BGR))
    report["video_pairs"] = rows
    report["video_mean"] = {k: float(np.mean([r[k] for r in rows]))
                            for k in ("csflow_warp", "dis_warp", "moving_on_static")}
    left, right, gt, valid = moto
    report["motorcycle_436x1024"] = {"csflow": flow_metrics(flow_fn(left, right, 24), gt, valid),
                                     "dis": flow_metrics(dis_flow(left, right), gt, valid)}
    return report


def sample_frame():
    return cv2.cvtColor(cv2.imread(os.path.join(ROOT, "examples", "frame1.png")), cv2.COLOR_BGR2RGB)


def find_video(explicit=None):
    video = explicit or next((p for pat in VIDEO_SEARCH for p in sorted(glob.glob(pat))), None)
    if not video:
        raise SystemExit("no vtest.avi: pass --video, or get opencv-doc (see --help)")
    return video


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", help="csflow model file (default: the bundled model)")
    ap.add_argument("--video", help="a static-camera video (default: vtest.avi from opencv-doc)")
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--gap", type=int, default=1, help="frames between the two of a pair")
    ap.add_argument("--out", default=os.path.join(ROOT, "target", "real-footage"))
    ap.add_argument("--json")
    a = ap.parse_args()
    exe = os.path.join(ROOT, "target", "release", "csflow")
    video = find_video(a.video)
    os.makedirs(a.out, exist_ok=True)
    pairs = video_pairs(video, a.pairs, a.gap)
    moto = motorcycle()
    identical = {"sample frame1": sample_frame(), "video frame": pairs[0][0], "Motorcycle left": moto[0]}
    report = {"model": a.model or "bundled", "video": os.path.basename(video)}
    report.update(evaluate(lambda i1, i2, iters: csflow_flow(exe, a.model, i1, i2, iters), pairs, identical, moto,
                           a.out))
    rows = report["video_pairs"]
    print(f"model: {report['model']}; video: {report['video']} frames {HELD_OUT_FIRST_FRAME}+ (held out), "
          f"{len(rows)} pairs, gap {a.gap}")
    print("identical frames, csflow mean |flow| (px): " +
          ", ".join(f"{k} {v:.2f}" for k, v in report["identical_frames_mean_px"].items()))
    print(f"{'pair':<6}{'warp csflow':>12}{'warp DIS':>10}{'warp zero':>10}{'static':>8}"
          f"{'csflow >1px on static':>23}{'mean csflow':>12}{'mean DIS':>10}")
    for r in rows:
        print(f"{r['pair']:<6}{r['csflow_warp']:>12.2f}{r['dis_warp']:>10.2f}{r['zero_warp']:>10.2f}"
              f"{100 * r['static_share']:>7.1f}%{100 * r['moving_on_static']:>22.1f}%"
              f"{r['csflow_mean_px']:>12.2f}{r['dis_mean_px']:>10.2f}")
    mean = lambda key: report["video_mean"][key]  # noqa: E731
    print(f"{'mean':<6}{mean('csflow_warp'):>12.2f}{mean('dis_warp'):>10.2f}{'':>18}"
          f"{100 * mean('moving_on_static'):>22.1f}%")
    m = report["motorcycle_436x1024"]
    print(f"Motorcycle 436x1024, 24 iterations: csflow EPE {m['csflow']['epe']:.2f} px (Fl-all "
          f"{m['csflow']['fl']:.1f}%), DIS medium {m['dis']['epe']:.2f} px ({m['dis']['fl']:.1f}%)")
    print(f"pictures: {a.out}/video-pair0-{{frame1,csflow,dis}}.png")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
