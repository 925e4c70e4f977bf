"""Flow metrics of the validation (spec section 6, KITTI-style), in numpy only so that tools without PyTorch
(tools/check_eval.py) can use them: EPE = mean over valid pixels of |pred - gt|; Fl-all = percentage of valid
pixels with EPE > 3 px and EPE > 5 % of |gt|."""

from __future__ import annotations

import numpy as np


def flow_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    """pred, gt [H,W,2]; valid [H,W] bool. Returns EPE, Fl-all (%) and pixel count over valid pixels."""
    epe = np.sqrt(((pred - gt) ** 2).sum(axis=2))[valid]
    mag = np.sqrt((gt ** 2).sum(axis=2))[valid]
    out = (epe > 3.0) & (epe > 0.05 * mag)
    return {"epe": float(epe.mean()), "fl": float(100.0 * out.mean()), "n": int(valid.sum()),
            "sum_epe": float(epe.sum()), "sum_out": int(out.sum())}


def pooled(metrics: list[dict]) -> dict:
    """EPE averaged per image (as the KITTI protocol does), Fl-all pooled over pixels."""
    return {"epe": float(np.mean([m["epe"] for m in metrics])),
            "fl": float(100.0 * sum(m["sum_out"] for m in metrics) / max(1, sum(m["n"] for m in metrics)))}
