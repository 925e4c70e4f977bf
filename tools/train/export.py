"""Export a train.py checkpoint to safetensors with the official bare keys (f32), plus training metadata.

    python tools/train/export.py runs/ft/best.pt -o runs/ft/csflow-ft.safetensors
    python tools/train/export.py runs/ft/best.pt -o runs/ft/csflow-ft.safetensors \
        --model-out models/csflow-default.safetensors          # also runs tools/convert.py --dtype f16

The f32 file holds all 203 state_dict entries of spec Appendix A (float32, `num_batches_tracked` int64), loads
strictly with csflow_ref.load_weights, and carries string metadata: format, trained_by, init, step, steps, crop,
batch, iters, lr, wdecay, gamma, max_motion_frac, data, train_seconds and the validation numbers of the exported
step (val_*: synthetic and Motorcycle EPE / Fl-all, OpenCV DIS-medium on the same pairs). tools/convert.py copies
that metadata into the bundled model as train.<key>.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.abspath(os.path.join(HERE, "..", ".."))
sys.path.insert(0, os.path.join(HERE, "..", "reference"))

from csflow_ref import CSFlow, load_weights  # noqa: E402


def describe_data(args: dict) -> str:
    crops = ", ".join(f"{h}x{w}" for h, w in args["crop"])
    return (f"procedural layered scenes (tools/train/scenes.py: textured background + 2-7 foreground layers with "
            f"random affine motions, occlusions; scikit-image photos and procedural textures), crops {crops}, "
            f"translations up to {args['max_motion_frac']} x min(W, 1.6 H), "
            f"{int(round(100 * args['horizontal_prob']))} % stereo-like horizontal scenes, seed {args['seed']}"
            + real_data_note(args))


def real_data_note(args: dict) -> str:
    video, still = args.get("video_prob", 0.0), args.get("still_prob", 0.0)
    if not video and not still:
        return ""
    return (f"; mixed per item (tools/train/realdata.py): {round(100 * video)} % real video pairs (vtest.avi frames "
            f"0-599, Megamind.avi; gaps 1-6, scaled/cropped/mirrored, sensor noise and JPEG) labelled by OpenCV DIS "
            f"medium where its forward-backward check passes, {round(100 * still)} % still pairs (one frame twice, "
            f"independent noise, zero flow), the rest procedural (translations capped at {args.get('max_motion_px')} "
            f"px); batch {args['batch']} up to {args.get('max_batch_pixels')} pixels; {args['iters']} iterations, "
            f"{args.get('iters_large')} above {args.get('large_pixels')} pixels")


def export(ckpt_path: str, out_path: str) -> dict:
    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    if "model" not in ck:
        raise SystemExit(f"{ckpt_path}: not a train.py checkpoint (no 'model' entry)")
    model = CSFlow()
    model.load_state_dict(ck["model"], strict=True)
    # state_dict() order = spec Appendix A order; clone so the duplicated BatchNorm entries
    # (layerX.0.norm3 / downsample.1) do not share storage, which safetensors refuses
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu().clone().contiguous()
        state[k] = v if k.endswith("num_batches_tracked") else v.float()
    args = ck["args"]
    meta = {
        "format": "csflow-state-dict",
        "trained_by": "tools/train/train.py",
        "init": os.path.basename(str(args.get("init"))),
        "step": str(ck["step"]),
        "steps": str(args["steps"]),
        "crop": json.dumps(args["crop"]),
        "batch": str(args["batch"]),
        "iters": str(args["iters"]),
        "lr": str(args["lr"]),
        "wdecay": str(args["wdecay"]),
        "gamma": str(args["gamma"]),
        "max_motion_frac": str(args["max_motion_frac"]),
        "data": describe_data(args),
        "loss": "official sequence loss, gamma-weighted L1 over upflow8(V0) and every iteration, |gt| < 400",
        "optimizer": "AdamW eps 1e-8, OneCycleLR pct_start 0.05 linear, clip 1.0, BatchNorm frozen (eval)",
    }
    if "elapsed" in ck:
        meta["train_seconds"] = str(round(ck["elapsed"]))
    val = ck.get("val") or {}
    if not val and ck.get("history"):
        val = ck["history"][-1]
    for k, v in val.items():
        if k.startswith("val_") and not k.endswith("_s"):
            meta[k] = str(v)
    if val:
        meta["val_step"] = str(val.get("step"))
    from safetensors.torch import save_file
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    save_file(state, out_path, metadata=meta)
    # round trip: strict load through the reference loader, bit-identical tensors
    check = load_weights(CSFlow(), out_path).state_dict()
    for k, v in model.state_dict().items():
        if not torch.equal(check[k], v):
            raise SystemExit(f"round trip mismatch on {k}")
    return meta


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", nargs="?", default="runs/ft/best.pt", help="train.py .pt (best.pt, last.pt, ...)")
    ap.add_argument("-o", "--output", default=None, help="f32 safetensors (default: CHECKPOINT with .safetensors)")
    ap.add_argument("--model-out", default=None,
                    help="also write the bundled model with tools/convert.py --dtype f16 (e.g. "
                         "models/csflow-default.safetensors)")
    ap.add_argument("--dtype", default="f16", choices=["f16", "f32"], help="dtype for --model-out")
    a = ap.parse_args(argv)
    out = a.output or os.path.splitext(a.checkpoint)[0] + ".safetensors"
    meta = export(a.checkpoint, out)
    print(f"wrote {out} (step {meta['step']} of {meta['steps']})")
    for k in sorted(meta):
        if k.startswith("val_"):
            print(f"  {k} = {meta[k]}")
    if a.model_out:
        convert = os.path.join(REPO, "tools", "convert.py")
        if not os.path.exists(convert):
            raise SystemExit(f"{convert} not found: run it yourself on {out}")
        note = f"fine-tuned on procedural scenes, step {meta['step']}"
        subprocess.run([sys.executable, convert, out, "--dtype", a.dtype, "-o", a.model_out, "--note", note],
                       check=True)


if __name__ == "__main__":
    main()
