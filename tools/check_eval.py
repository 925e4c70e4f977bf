"""Tools-side check of `csflow eval`: recomputes its per-pair metrics with the training validation's own
metric code (tools/train/metrics.py, the functions tools/train/validate.py uses) and numpy, from flows that
`csflow flow` computes for the same pairs with the same settings, and the ground truth read here.

    cargo run --release -- eval --dataset DATASET ROOT --precision f32,int8 --json eval.json
    python tools/check_eval.py eval.json [--csflow target/release/csflow] [--tolerance 1e-5]

Checks per pair and profile: EPE and Fl-all (validate.py's flow_metrics), the Middlebury angular error
(numpy here: validate.py has none) and, per set, the summary EPE (KITTI: validate.py's per-image mean; the
others pooled over pixels) and Fl-all. Needs numpy and opencv-python-headless (KITTI PNGs). Exit 1 on a
disagreement. Not part of CI.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "train"))
from metrics import flow_metrics, pooled  # noqa: E402


def read_flo(path):
    data = np.fromfile(path, np.float32)
    if data[0] != np.float32(202021.25):
        raise ValueError(f"{path}: bad .flo magic")
    w, h = data[1:3].view(np.int32)
    return data[3:].reshape(h, w, 2)


def read_pfm(path):
    with open(path, "rb") as f:
        magic = f.readline().strip()
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        channels = 3 if magic == b"PF" else 1
        data = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4").reshape(h, w, channels)
    return np.flipud(data)


def read_gt(path):
    """(flow [H,W,2], valid [H,W]) as csflow's formats module defines them."""
    if path.endswith(".flo"):
        flow = read_flo(path)
        valid = np.all(np.abs(flow) <= 1e9, axis=2)
    elif path.endswith(".png"):
        import cv2
        raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64)  # BGR -> (u, v, valid)
        valid = raw[..., 2] > 0
        flow = np.where(valid[..., None], (raw[..., :2] - 2**15) / 64.0, 0.0)
    elif path.endswith(".pfm"):
        data = read_pfm(path)
        flow = np.stack([-data[..., 0], np.zeros_like(data[..., 0])], axis=2) if data.shape[2] == 1 else data[..., :2]
        valid = np.all(np.isfinite(flow), axis=2)
    else:
        raise ValueError(f"{path}: unknown format")
    return flow.astype(np.float64), valid


def angular_error(pred, gt, valid):
    u, v, gu, gv = pred[..., 0], pred[..., 1], gt[..., 0], gt[..., 1]
    with np.errstate(invalid="ignore", over="ignore"):  # unknown ground truth (1e10) is masked out below
        cos = (u * gu + v * gv + 1) / np.sqrt((u * u + v * v + 1) * (gu * gu + gv * gv + 1))
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1)))[valid].mean())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json")
    ap.add_argument("--csflow", default=os.path.join(HERE, "..", "target", "release", "csflow"))
    ap.add_argument("--tolerance", type=float, default=1e-5, help="relative")
    args = ap.parse_args()
    report = json.load(open(args.json))
    common = ["--iters", str(report["iters"]), "--pad", report["pad"], "--threads", str(report["threads"])]
    if report["model"] != "bundled":
        common += ["--model", report["model"]]
    worst = 0.0
    per_set = {}
    with tempfile.TemporaryDirectory() as tmp:
        for pair in report["pairs"]:
            if pair["gt"] is None:
                continue
            gt, valid = read_gt(pair["gt"])
            for precision, profile in pair["profiles"].items():
                out = os.path.join(tmp, "flow.flo")
                subprocess.run([args.csflow, "flow", pair["frame1"], pair["frame2"], "-o", out,
                                "--precision", precision, *common], check=True, capture_output=True)
                pred = read_flo(out).astype(np.float64)
                m = flow_metrics(pred, gt, valid)
                per_set.setdefault((pair["set"], precision), []).append(m)
                ours = {"epe": m["epe"], "fl_all_percent": m["fl"], "angular_error_deg": angular_error(pred, gt, valid)}
                for key, value in ours.items():
                    theirs = profile["gt"][key]
                    err = abs(theirs - value) / max(1.0, abs(value))
                    worst = max(worst, err)
                    flag = "" if err <= args.tolerance else "   <-- DISAGREES"
                    print(f"{pair['set']:<10} {pair['name']:<24} {precision:<5} {key:<18} csflow eval {theirs:12.6f}"
                          f"  tools {value:12.6f}{flag}")
    for summary in report["summary"]:
        metrics = per_set.get((summary["set"], summary["precision"]))
        if not metrics:
            continue
        p = pooled(metrics)
        epe = p["epe"] if report["dataset"] == "kitti" else sum(m["sum_epe"] for m in metrics) / sum(m["n"] for m in metrics)
        for key, value in (("epe", epe), ("fl_all_percent", p["fl"])):
            err = abs(summary[key] - value) / max(1.0, abs(value))
            worst = max(worst, err)
            print(f"summary {summary['set']:<10} {summary['precision']:<5} {key:<15} csflow eval {summary[key]:12.6f}"
                  f"  tools {value:12.6f}{'' if err <= args.tolerance else '   <-- DISAGREES'}")
    print(f"largest relative difference: {worst:.2e} (tolerance {args.tolerance:g})")
    sys.exit(0 if worst <= args.tolerance else 1)


if __name__ == "__main__":
    main()
