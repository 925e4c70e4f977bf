"""Validation for CSFlow training: held-out synthetic scenes and the Middlebury Motorcycle stereo pair.

    python tools/train/validate.py --weights FILE [--synthetic N] [--motorcycle] [--iters 24]

Metrics (spec section 6, KITTI-style): EPE = mean over valid pixels of |pred - gt|; Fl-all = percentage of valid
pixels with EPE > 3 px and EPE > 5 % of |gt|. Every set is also run through OpenCV DIS (MEDIUM preset, grey
images) in the same run, as the classical baseline.

Motorcycle (scikit-image's copy of Middlebury 2014, 741x500, disparity 7-60 px, inf = unknown): flow from the left
to the right image = (-disparity, 0). Evaluated
  * at 436x1024 (Sintel size): both images resized (bilinear), disparity resized (nearest) and scaled by 1024/741;
  * at the native 741x500, replicate-padded to 744x504 ('sintel' mode) and unpadded after the model.

Also importable: ``Validator`` (used by train.py), ``motorcycle_pairs()``, ``synthetic_set()``, ``flow_metrics()``.
"""

from __future__ import annotations

import os
import sys
import time

import cv2
import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "reference"))

from csflow_ref import CSFlow, InputPadder, load_weights  # noqa: E402
import scenes  # noqa: E402
from metrics import flow_metrics, pooled  # noqa: E402,F401  (numpy only; also used by tools/check_eval.py)

# Seeds of held-out scenes: training draws scenes with seed (train_seed, step, index), train_seed < 2**31,
# validation uses a first seed component no training run uses.
VAL_SEED = 2**40 + 7
DEFAULT_WEIGHTS = "/work/shared/pretrain/csflow-synthetic-pretrain.safetensors"


def dis_flow(img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
    g1 = cv2.cvtColor(np.clip(img1, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    g2 = cv2.cvtColor(np.clip(img2, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(g1, g2, None)


def load_motorcycle():
    """(left, right, disparity) as float32 RGB 0..255, float32 px (inf = unknown)."""
    try:
        from skimage import data
        left, right, disp = data.stereo_motorcycle()
    except Exception:
        import skimage
        d = os.path.join(os.path.dirname(skimage.__file__), "data")
        left = cv2.cvtColor(cv2.imread(os.path.join(d, "motorcycle_left.png")), cv2.COLOR_BGR2RGB)
        right = cv2.cvtColor(cv2.imread(os.path.join(d, "motorcycle_right.png")), cv2.COLOR_BGR2RGB)
        disp = np.load(os.path.join(d, "motorcycle_disp.npz"))["arr_0"]
    return left.astype(np.float32), right.astype(np.float32), disp.astype(np.float32)


def motorcycle_pairs(sizes=("436x1024", "741x500")) -> dict:
    """{name: (img1, img2, gt_flow [H,W,2], valid [H,W] bool, padding mode or None)}."""
    left, right, disp = load_motorcycle()
    out = {}
    for size in sizes:
        if size == "741x500":
            d = disp
            l, r = left, right
        elif size == "436x1024":
            l = cv2.resize(left, (1024, 436), interpolation=cv2.INTER_LINEAR)
            r = cv2.resize(right, (1024, 436), interpolation=cv2.INTER_LINEAR)
            d = cv2.resize(disp, (1024, 436), interpolation=cv2.INTER_NEAREST) * (1024.0 / 741.0)
        else:
            raise ValueError(size)
        valid = np.isfinite(d)
        gt = np.zeros(d.shape + (2,), np.float32)
        gt[..., 0] = np.where(valid, -d, 0.0)
        out[f"motorcycle_{size}"] = (l, r, gt, valid)
    return out


def synthetic_set(n: int = 16, height: int = 256, width: int = 320, max_motion_frac: float = 0.3):
    """Fixed held-out scenes: list of (img1, img2, flow, valid bool)."""
    cfg = scenes.SceneConfig(height, width, max_motion_frac)
    items = []
    for i in range(n):
        a, b, f, v = scenes.make_scene((VAL_SEED, i), cfg)
        items.append((a, b, f, v > 0.5))
    return items


@torch.no_grad()
def run_model(model, img1: np.ndarray, img2: np.ndarray, iters: int, device="cpu", mode="sintel"):
    """img [H,W,3] float 0..255 -> (flow [H,W,2], mean |V0| in full-resolution px)."""
    t1 = torch.from_numpy(np.ascontiguousarray(img1.transpose(2, 0, 1)))[None].float().to(device)
    t2 = torch.from_numpy(np.ascontiguousarray(img2.transpose(2, 0, 1)))[None].float().to(device)
    padder = InputPadder(t1.shape, mode=mode)
    t1, t2 = padder.pad(t1, t2)
    _, up, v0 = model(t1, t2, iters=iters, test_mode=True)
    flow = padder.unpad(up)[0].permute(1, 2, 0).cpu().numpy()
    return flow, float(8.0 * v0.abs().mean())


class eval_mode:
    """Context manager: model.eval() inside, and afterwards every module's own training flag restored exactly
    (a plain model.train() afterwards would unfreeze the BatchNorms that training keeps in eval mode)."""

    def __init__(self, model):
        self.model = model

    def __enter__(self):
        self.flags = [(m, m.training) for m in self.model.modules()]
        self.model.eval()
        return self.model

    def __exit__(self, *exc):
        for m, flag in self.flags:
            m.training = flag
        return False


class Validator:
    """Holds the fixed validation data; ``synthetic(model)`` / ``motorcycle(model)`` return flat metric dicts."""

    def __init__(self, n_synthetic=16, synthetic_size=(256, 320), max_motion_frac=0.3, synthetic_iters=12,
                 motorcycle_iters=24, device="cpu"):
        self.device = device
        self.synthetic_iters = synthetic_iters
        self.motorcycle_iters = motorcycle_iters
        self.syn = synthetic_set(n_synthetic, synthetic_size[0], synthetic_size[1], max_motion_frac) \
            if n_synthetic > 0 else []
        self.syn_dis = None
        self.moto = None
        self.moto_dis = None

    def _baseline(self, items):
        return [flow_metrics(dis_flow(a, b), f, v) for a, b, f, v in items]

    def synthetic(self, model) -> dict:
        if not self.syn:
            return {}
        t0 = time.time()
        with eval_mode(model):
            ms = [flow_metrics(run_model(model, a, b, self.synthetic_iters, self.device)[0], f, v)
                  for a, b, f, v in self.syn]
        if self.syn_dis is None:
            self.syn_dis = pooled(self._baseline(self.syn))
        p = pooled(ms)
        return {"val_syn_epe": round(p["epe"], 4), "val_syn_fl": round(p["fl"], 3),
                "val_syn_dis_epe": round(self.syn_dis["epe"], 4), "val_syn_s": round(time.time() - t0, 1)}

    def motorcycle(self, model) -> dict:
        if self.moto is None:
            self.moto = motorcycle_pairs()
        with eval_mode(model):
            return self._motorcycle(model)

    def _motorcycle(self, model) -> dict:
        out = {}
        first_dis = self.moto_dis is None
        if first_dis:
            self.moto_dis = {}
        for name, (a, b, f, v) in self.moto.items():
            tag = name.replace("motorcycle_", "moto")
            t0 = time.time()
            flow, v0 = run_model(model, a, b, self.motorcycle_iters, self.device, "sintel")
            m = flow_metrics(flow, f, v)
            out[f"val_{tag}_epe"] = round(m["epe"], 4)
            out[f"val_{tag}_fl"] = round(m["fl"], 3)
            out[f"val_{tag}_v0"] = round(v0, 2)
            out[f"val_{tag}_s"] = round(time.time() - t0, 1)
            if first_dis:
                t0 = time.time()
                d = flow_metrics(dis_flow(a, b), f, v)
                self.moto_dis[tag] = (d["epe"], d["fl"], time.time() - t0)
            out[f"val_{tag}_dis_epe"] = round(self.moto_dis[tag][0], 4)
            out[f"val_{tag}_dis_fl"] = round(self.moto_dis[tag][1], 3)
        return out


def main(argv=None):
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Validation EPE / Fl-all of CSFlow weights vs OpenCV DIS medium")
    ap.add_argument("--weights", default=DEFAULT_WEIGHTS,
                    help="safetensors / .pth / train.py checkpoint (.pt with a 'model' entry)")
    ap.add_argument("--synthetic", type=int, default=16, help="number of held-out synthetic scenes (0: skip)")
    ap.add_argument("--synthetic-size", type=int, nargs=2, default=[256, 320], metavar=("H", "W"))
    ap.add_argument("--max-motion-frac", type=float, default=0.3)
    ap.add_argument("--synthetic-iters", type=int, default=12)
    ap.add_argument("--no-motorcycle", action="store_true")
    ap.add_argument("--iters", type=int, default=24, help="iterations for Motorcycle")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cv2.setNumThreads(a.threads)
    model = CSFlow()
    load_any(model, a.weights)
    model.to(a.device).eval()
    v = Validator(a.synthetic, tuple(a.synthetic_size), a.max_motion_frac, a.synthetic_iters, a.iters, a.device)
    res = {"weights": a.weights}
    res.update(v.synthetic(model))
    if not a.no_motorcycle:
        res.update(v.motorcycle(model))
    print(json.dumps(res))


def load_any(model, path):
    """Loads a train.py checkpoint (.pt dict with 'model') or anything csflow_ref.load_weights reads."""
    if path.endswith(".pt"):
        ck = torch.load(path, map_location="cpu", weights_only=False)
        if isinstance(ck, dict) and "model" in ck:
            model.load_state_dict(ck["model"], strict=True)
            return model
    return load_weights(model, path)


if __name__ == "__main__":
    main()
