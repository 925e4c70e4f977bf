#!/usr/bin/env python3
"""Regenerate the golden test fixtures under tests/fixtures/ (deterministic).

    python tools/reference/make_fixtures.py

Writes
  tests/fixtures/random-weights.safetensors   seeded random model (PyTorch default conv init, randomised BatchNorm),
                                               f16, same format as tools/convert.py writes
  tests/fixtures/{bundled,random}-{sintel-12,kitti-1}.safetensors
      image1, image2  U8  [H, W, 3]  RGB input pair (131 x 165: not multiples of 8, and the padding splits unevenly)
      v0              F32 [h, w, 2]  CRI initial flow on the padded 1/8 grid (channel 0 = u/x, 1 = v/y)
      flow_low        F32 [h, w, 2]  coords1 - coords0 after the last iteration (incl. V0)
      flow_up         F32 [H, W, 2]  full-resolution flow, unpadded back to H x W
      __metadata__: model, model_file, pad, iters (+ f32-vs-f64 noise figures)
The bundled cases use models/csflow-default.safetensors (run tools/convert.py first). Every case is computed in float32
with torch.set_num_threads(1), from the weights exactly as stored (f16 values widened to f32), and re-run in float64
to measure the inherent float32 noise, which is printed and stored in the metadata.
"""

import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", ".."))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tools"))

from csflow_ref import CSFlow, InputPadder, count_parameters, load_weights  # noqa: E402
from convert import build_model_file, reference_table, write_safetensors  # noqa: E402
from make_sample_frames import render_pair  # noqa: E402

FIXTURES = os.path.join(ROOT, "tests", "fixtures")
RANDOM_WEIGHTS = "tests/fixtures/random-weights.safetensors"
BUNDLED_WEIGHTS = "models/csflow-default.safetensors"
RANDOM_SEED = 20240611
HEIGHT, WIDTH = 131, 165
CASES = [  # (model, pad, iters)
    ("bundled", "sintel", 12),
    ("bundled", "kitti", 1),
    ("random", "sintel", 12),
    ("random", "kitti", 1),
]


def make_random_weights(path):
    torch.manual_seed(RANDOM_SEED)
    model = CSFlow()
    gen = torch.Generator().manual_seed(RANDOM_SEED + 1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.reset_parameters()  # PyTorch default init (uses the global seed)
            elif isinstance(m, torch.nn.BatchNorm2d):  # norm3 / downsample.1 are one object: visited once
                c = m.num_features
                m.weight.copy_(torch.rand(c, generator=gen) + 0.5)               # U(0.5, 1.5)
                m.bias.copy_(torch.randn(c, generator=gen) * 0.1)                # N(0, 0.1)
                m.running_mean.copy_(torch.randn(c, generator=gen) * 0.1)        # N(0, 0.1)
                m.running_var.copy_(torch.rand(c, generator=gen) * 1.5 + 0.5)    # U(0.5, 2.0)
                m.num_batches_tracked.fill_(0)
    state = {k: v.numpy() for k, v in model.state_dict().items()}
    tensors, meta = build_model_file(state, reference_table(), "f16", f"random init, seed {RANDOM_SEED}",
                                     "random weights for parity tests: PyTorch default conv init, BatchNorm "
                                     "weight~U(0.5,1.5) bias~N(0,0.1) mean~N(0,0.1) var~U(0.5,2)")
    write_safetensors(path, tensors, meta)


def run(model, img1, img2, pad, iters, dtype):
    t1 = torch.from_numpy(img1).permute(2, 0, 1)[None].to(dtype)
    t2 = torch.from_numpy(img2).permute(2, 0, 1)[None].to(dtype)
    padder = InputPadder(t1.shape, mode=pad)
    t1, t2 = padder.pad(t1, t2)
    with torch.no_grad():
        low, up, v0 = model.to(dtype)(t1, t2, iters=iters, test_mode=True)
    hwc = lambda x: x[0].permute(1, 2, 0).contiguous().numpy()
    return hwc(v0), hwc(low), hwc(padder.unpad(up))


def noise(a32, a64):
    d = np.abs(a32.astype(np.float64) - a64)
    big = np.abs(a64) > 1.0
    rel = (d[big] / np.abs(a64[big])).max() if big.any() else 0.0
    return d.max(), d.max() / max(np.abs(a64).max(), 1e-30), rel


def main():
    torch.set_num_threads(1)
    os.makedirs(FIXTURES, exist_ok=True)
    make_random_weights(os.path.join(ROOT, RANDOM_WEIGHTS))
    img1, img2, _ = render_pair(HEIGHT, WIDTH, motion_scale=0.4, seed=7)

    for name, pad, iters in CASES:
        model_file = BUNDLED_WEIGHTS if name == "bundled" else RANDOM_WEIGHTS
        model = CSFlow().eval()
        load_weights(model, os.path.join(ROOT, model_file))
        assert count_parameters(model) == 5_604_672
        v0, low, up = run(model, img1, img2, pad, iters, torch.float32)
        v0d, lowd, upd = run(model, img1, img2, pad, iters, torch.float64)
        for arr, what in ((v0, "v0"), (low, "flow_low"), (up, "flow_up")):
            if not np.all(np.isfinite(arr)):
                raise RuntimeError(f"{name}-{pad}-{iters}: non-finite {what}")
        assert (v0 >= 0).all()
        nu, nv = noise(up, upd), noise(v0, v0d)
        meta = {
            "model": name,
            "model_file": model_file,
            "pad": pad,
            "iters": str(iters),
            "height": str(HEIGHT),
            "width": str(WIDTH),
            "generator": "tools/reference/make_fixtures.py (PyTorch float32, 1 thread)",
            "f64_flow_up_max_abs": f"{nu[0]:.3e}",
            "f64_flow_up_max_rel": f"{nu[2]:.3e}",
            "f64_v0_max_abs": f"{nv[0]:.3e}",
            "f64_v0_max_rel": f"{nv[2]:.3e}",
        }
        tensors = {"image1": img1, "image2": img2, "v0": v0, "flow_low": low, "flow_up": up}
        out = os.path.join(FIXTURES, f"{name}-{pad}-{iters}.safetensors")
        write_safetensors(out, tensors, meta)
        mag = np.linalg.norm(up, axis=-1)
        print(f"{os.path.relpath(out, ROOT)}: |flow_up| max {mag.max():.1f} mean {mag.mean():.1f}, "
              f"|v0| max {np.abs(v0).max():.1f}; f32-f64 flow_up max abs {nu[0]:.2e} (normwise {nu[1]:.1e}, "
              f"elementwise rel {nu[2]:.1e}), v0 max abs {nv[0]:.2e} (normwise {nv[1]:.1e}, "
              f"elementwise rel {nv[2]:.1e})")


if __name__ == "__main__":
    main()
