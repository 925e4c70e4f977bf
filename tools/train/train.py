"""Fine-tune CSFlow on procedural scenes (tools/train/scenes.py), from the CPU warm start.

    python tools/train/train.py --steps 2000 --out runs/ft               # new run (warm start by default)
    python tools/train/train.py --out runs/ft --resume                   # continue runs/ft/last.pt

Training recipe of the official code (spec sections 2.5 and 4):
  * loss: sequence loss over [upflow8(V0), flow after each iteration], weight gamma^(n-1-i) (V0 gets gamma^iters,
    the last prediction 1), each term the mean over B x 2 x H x W of valid-masked |pred - gt| (valid = |gt| < 400);
  * AdamW (eps 1e-8), OneCycleLR (total steps + 100, pct_start 0.05, linear anneal, no momentum cycling),
    gradient-norm clip 1.0;
  * every BatchNorm in eval mode (running stats 0/1 stay untouched, affine weights are trained), as the official
    wrapper effectively does.

Each step draws `--batch` fresh scenes with seeds (seed, step, index): the data are a pure function of the step, so a
resumed run sees exactly the scenes it would have seen. With several `--crop H W` pairs, each step picks one of them
(deterministically from the step).

Output directory: last.pt (resumable: model, optimizer, scheduler, step, RNG states, validation history; written
every --ckpt-every steps, on SIGINT/SIGTERM and at the end), best.pt (model + metadata at the best value of
--best-metric), log.jsonl (one JSON record per step; validation records carry val_* keys), config.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import sys
import threading
import time
import queue

import cv2
import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "reference"))

from csflow_ref import CSFlow, freeze_batchnorm, load_weights  # noqa: E402
import scenes  # noqa: E402
import real_footage  # noqa: E402
import realdata  # noqa: E402
from validate import DEFAULT_WEIGHTS, Validator, eval_mode, run_model  # noqa: E402

MAX_FLOW = 400.0

# Options that define the optimisation: on --resume the checkpoint's values are used.
SCHEDULE_KEYS = ["steps", "lr", "wdecay", "batch", "crop", "iters", "gamma", "seed", "max_motion_frac", "init",
                 "horizontal_prob", "photo_prob", "clip", "video_prob", "still_prob", "max_motion_px",
                 "iters_large", "large_pixels", "max_batch_pixels"]


def sequence_loss(preds, gt, valid, gamma=0.8, max_flow=MAX_FLOW):
    """Official sequence loss. preds: list of [B,2,H,W]; gt [B,2,H,W]; valid [B,H,W]. Returns (loss, metrics)."""
    n = len(preds)
    mag = torch.sqrt((gt ** 2).sum(dim=1))
    v = ((valid >= 0.5) & (mag < max_flow)).float()[:, None]
    loss = 0.0
    for i, p in enumerate(preds):
        w = gamma ** (n - 1 - i)
        loss = loss + w * (v * (p - gt).abs()).mean()
    with torch.no_grad():
        epe = torch.sqrt(((preds[-1] - gt) ** 2).sum(dim=1))[v[:, 0] > 0]
        epe0 = torch.sqrt(((preds[0] - gt) ** 2).sum(dim=1))[v[:, 0] > 0]
        metrics = {"epe": float(epe.mean()), "1px": float((epe < 1).float().mean()),
                   "3px": float((epe < 3).float().mean()), "epe_v0": float(epe0.mean()),
                   "gt_mag": float(mag[v[:, 0] > 0].mean())}
    return loss, metrics


class Batches:
    """Generates the batches ahead of training on `workers` background threads (OpenCV releases the GIL): worker
    k makes steps start + k, start + k + workers, ... into its own queue, so the order is fixed."""

    def __init__(self, args, start_step, workers=1):
        self.args = args
        self.mix = None
        if args.video_prob > 0 or args.still_prob > 0:
            self.mix = realdata.RealMix(realdata.MixConfig(args.video_prob, args.still_prob, args.max_motion_px,
                                                           args.max_motion_frac,
                                                           horizontal_prob=args.horizontal_prob), args.video_dir)
        self.start = start_step
        self.workers = workers
        self.queues = [queue.Queue(maxsize=2) for _ in range(workers)]
        self.stop = False
        self.threads = [threading.Thread(target=self._run, args=(k,), daemon=True) for k in range(workers)]
        for t in self.threads:
            t.start()

    def crop_for(self, step):
        crops = self.args.crop
        if len(crops) == 1:
            return crops[0]
        return crops[int(np.random.default_rng((self.args.seed, step, 2**20)).integers(0, len(crops)))]

    def batch_for(self, step):
        """Items per step: --batch, fewer for large crops (--max-batch-pixels), at least one."""
        h, w = self.crop_for(step)
        if not self.args.max_batch_pixels:
            return self.args.batch
        return max(1, min(self.args.batch, self.args.max_batch_pixels // (h * w)))

    def iters_for(self, step):
        h, w = self.crop_for(step)
        large = self.args.iters_large and h * w > self.args.large_pixels
        return self.args.iters_large if large else self.args.iters

    def make(self, step):
        h, w = self.crop_for(step)
        seeds = [(self.args.seed, step, b) for b in range(self.batch_for(step))]
        if self.mix is not None:
            return self.mix.batch(seeds, h, w)
        cfg = scenes.SceneConfig(h, w, self.args.max_motion_frac, photo_prob=self.args.photo_prob,
                                 horizontal_prob=self.args.horizontal_prob)
        return (*scenes.make_batch(seeds, cfg), ["synthetic"] * len(seeds))

    def _run(self, k):
        step = self.start + k
        while not self.stop:
            item = (step, self.make(step))
            while not self.stop:
                try:
                    self.queues[k].put(item, timeout=0.5)
                    break
                except queue.Full:
                    pass
            step += self.workers

    def close(self):
        """Stops the workers and waits for them (a thread still inside OpenCV at exit aborts the interpreter)."""
        self.stop = True
        for t in self.threads:
            t.join()

    def get(self, step):
        s, item = self.queues[(step - self.start) % self.workers].get()
        if s != step:
            raise RuntimeError(f"batch for step {s}, expected {step}")
        return item


def atomic_save(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def build_parser():
    ap = argparse.ArgumentParser(description="Fine-tune CSFlow on procedural scenes (official sequence loss)")
    ap.add_argument("--out", required=True, help="run directory (checkpoints, log.jsonl)")
    ap.add_argument("--init", default=DEFAULT_WEIGHTS,
                    help="warm-start weights (.safetensors with bare keys, .pth, .ckpt, or a train.py .pt); "
                         "'none' for random initialisation")
    ap.add_argument("--resume", nargs="?", const="auto", default=None,
                    help="resume from a checkpoint (default OUT/last.pt); the checkpoint's schedule options win")
    ap.add_argument("--steps", type=int, default=2000, help="total optimisation steps (the schedule length)")
    ap.add_argument("--crop", type=int, nargs=2, action="append", metavar=("H", "W"),
                    help="training crop size (multiples of 8); repeat to mix sizes, one per step (default 256 320)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--iters", type=int, default=8, help="GRU iterations during training")
    ap.add_argument("--lr", type=float, default=2e-4, help="OneCycle max learning rate")
    ap.add_argument("--wdecay", type=float, default=1e-4)
    ap.add_argument("--gamma", type=float, default=0.8)
    ap.add_argument("--clip", type=float, default=1.0)
    ap.add_argument("--max-motion-frac", type=float, default=0.3,
                    help="largest layer translation as a fraction of the crop width (min(W, 1.6 H))")
    ap.add_argument("--horizontal-prob", type=float, default=0.15, help="share of stereo-like (horizontal) scenes")
    ap.add_argument("--photo-prob", type=float, default=0.6, help="share of photo textures (vs procedural)")
    ap.add_argument("--video-prob", type=float, default=0.0,
                    help="share of items from real video (vtest.avi frames 0-599, Megamind.avi) with OpenCV DIS "
                         "proxy labels where DIS's forward-backward check passes (tools/train/realdata.py)")
    ap.add_argument("--still-prob", type=float, default=0.0,
                    help="share of still pairs (one frame twice, independent noise, zero flow)")
    ap.add_argument("--max-motion-px", type=float, default=128.0,
                    help="with --video-prob/--still-prob: cap (px) on the procedural scenes' largest translation")
    ap.add_argument("--video-dir", help="folder with vtest.avi and Megamind.avi (default: opencv-doc's)")
    ap.add_argument("--iters-large", type=int, default=0,
                    help="GRU iterations for crops of more than --large-pixels pixels (0: --iters)")
    ap.add_argument("--large-pixels", type=int, default=200000)
    ap.add_argument("--max-batch-pixels", type=int, default=0,
                    help="fewer items per step for large crops: at most this many pixels per batch (0: --batch)")
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:0, ...")
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenCV CPU threads")
    ap.add_argument("--workers", type=int, default=1, help="data-generation threads (more when a GPU trains)")
    ap.add_argument("--ckpt-every", type=int, default=50)
    ap.add_argument("--val-every", type=int, default=100, help="synthetic validation every N steps (0: never)")
    ap.add_argument("--moto-every", type=int, default=300, help="Motorcycle validation every N steps (0: never)")
    ap.add_argument("--val-synthetic", type=int, default=16, help="number of held-out synthetic scenes")
    ap.add_argument("--val-size", type=int, nargs=2, default=[256, 320], metavar=("H", "W"))
    ap.add_argument("--val-iters", type=int, default=12, help="iterations for the synthetic validation")
    ap.add_argument("--moto-iters", type=int, default=24, help="iterations for the Motorcycle validation")
    ap.add_argument("--real-every", type=int, default=0,
                    help="real-footage validation (tools/train/real_footage.py's metrics, torch model) every N "
                         "steps (0: never)")
    ap.add_argument("--real-pairs", type=int, default=3, help="held-out vtest.avi pairs in that validation")
    ap.add_argument("--stop-after-seconds", type=float, default=0,
                    help="stop (saving last.pt) once this much wall time has passed in this call; resume later "
                         "(for accelerator time slices)")
    ap.add_argument("--no-val-at-start", action="store_true", help="skip validating the initial weights")
    ap.add_argument("--best-metric", default="val_moto436x1024_epe",
                    help="validation key (lower is better) that selects best.pt")
    ap.add_argument("--stop-at", type=int, default=0,
                    help="stop (saving last.pt) after this step without ending the schedule; resume later")
    ap.add_argument("--keep-every", type=int, default=0,
                    help="also keep model-only snapshots OUT/step_NNNNNN.pt every N steps (0: only at Motorcycle "
                         "validations)")
    return ap


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    # which options were given explicitly (matters on --resume: the others come from the checkpoint)
    explicit_parser = build_parser()
    for action in explicit_parser._actions:
        action.default = argparse.SUPPRESS
        action.required = False
    explicit = set(vars(explicit_parser.parse_args(argv)).keys())

    os.makedirs(args.out, exist_ok=True)
    ckpt = None
    if args.resume is not None:
        path = os.path.join(args.out, "last.pt") if args.resume == "auto" else args.resume
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        saved = ckpt["args"]
        for k, v in saved.items():
            if k in ("out", "resume", "stop_at"):
                continue
            if k in explicit and k not in SCHEDULE_KEYS:
                continue  # e.g. --device, --threads, --val-every may change on resume
            if k in explicit and getattr(args, k) != v:
                print(f"note: --{k.replace('_', '-')} {getattr(args, k)} ignored on resume, the checkpoint says "
                      f"{v}", flush=True)
            setattr(args, k, v)
        print(f"resuming from {path} at step {ckpt['step']}", flush=True)
    if args.crop is None:
        args.crop = [[256, 320]]
    for h, w in args.crop:
        if h % 8 or w % 8:
            ap.error(f"crop {h}x{w}: sizes must be multiples of 8")
        if h < 128 or w < 128:
            # the 4th correlation level (1/64 resolution) would be 1 pixel tall/wide: the lookup's
            # align_corners normalisation divides by (size - 1) = 0 and the flow becomes NaN (as in RAFT)
            ap.error(f"crop {h}x{w}: both sizes must be at least 128")

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    device = torch.device(args.device)
    if ckpt is None:
        torch.manual_seed(args.seed)
        np.random.seed(args.seed % 2**32)
        random.seed(args.seed)

    model = CSFlow()
    if ckpt is not None:
        model.load_state_dict(ckpt["model"], strict=True)
    elif args.init and args.init.lower() != "none":
        if args.init.endswith(".pt"):
            model.load_state_dict(torch.load(args.init, map_location="cpu", weights_only=False)["model"])
        else:
            load_weights(model, args.init)
    model.to(device)
    model.train()
    freeze_batchnorm(model)  # spec 2.5: BN uses its stored statistics (0/1) and never updates them
    assert not any(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))

    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.wdecay, eps=1e-8)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, args.lr, total_steps=args.steps + 100,
                                                    pct_start=0.05, cycle_momentum=False, anneal_strategy="linear")
    step = 0
    elapsed = 0.0
    best = {"metric": args.best_metric, "value": math.inf, "step": None}
    history = []
    if ckpt is not None:
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
        else:  # a slim checkpoint (accelerator.sh's transfer file): AdamW's moments start afresh
            print("note: the checkpoint has no optimizer state; AdamW's moments start from zero", flush=True)
        scheduler.load_state_dict(ckpt["scheduler"])
        step = ckpt["step"]
        elapsed = ckpt.get("elapsed", 0.0)
        best = ckpt.get("best", best)
        history = ckpt.get("history", [])
        rng = ckpt["rng"]
        torch.set_rng_state(rng["torch"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        if device.type == "cuda" and rng.get("cuda") is not None:
            torch.cuda.set_rng_state_all(rng["cuda"])

    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(vars(args), f, indent=1)
    log = open(os.path.join(args.out, "log.jsonl"), "a")

    def write_log(rec):
        log.write(json.dumps(rec) + "\n")
        log.flush()

    def save_last():
        rng = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
               "cuda": torch.cuda.get_rng_state_all() if device.type == "cuda" else None}
        atomic_save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                     "scheduler": scheduler.state_dict(), "step": step, "args": vars(args), "rng": rng,
                     "elapsed": elapsed, "best": best, "history": history}, os.path.join(args.out, "last.pt"))

    def save_model(path, val):
        atomic_save({"model": model.state_dict(), "step": step, "args": vars(args), "val": val, "elapsed": elapsed},
                    os.path.join(args.out, path))

    validator = Validator(args.val_synthetic, tuple(args.val_size), args.max_motion_frac, args.val_iters,
                          args.moto_iters, device)

    real_data = {}

    def real_validation():
        if not real_data:
            pairs = real_footage.video_pairs(real_footage.find_video(), args.real_pairs, 1)
            moto = real_footage.motorcycle()
            real_data.update(pairs=pairs, moto=moto, identical={
                "sample": real_footage.sample_frame(), "video": pairs[0][0], "moto_left": moto[0]})

        def flow_fn(a, b, iters):
            return run_model(model, a.astype(np.float32), b.astype(np.float32), iters or 12, device)[0]

        t0 = time.time()
        with eval_mode(model):
            r = real_footage.evaluate(flow_fn, real_data["pairs"], real_data["identical"], real_data["moto"])
        out = {f"val_same_{k}_px": round(v, 3) for k, v in r["identical_frames_mean_px"].items()}
        out.update({"val_vtest_static_gt1px": round(r["video_mean"]["moving_on_static"], 4),
                    "val_vtest_warp": round(r["video_mean"]["csflow_warp"], 3),
                    "val_vtest_dis_warp": round(r["video_mean"]["dis_warp"], 3),
                    "val_real_moto_epe": round(r["motorcycle_436x1024"]["csflow"]["epe"], 3),
                    "val_real_moto_dis_epe": round(r["motorcycle_436x1024"]["dis"]["epe"], 3),
                    "val_real_s": round(time.time() - t0, 1)})
        return out

    def validate(with_moto, with_real=False):
        rec = {"step": step}
        rec.update(validator.synthetic(model))
        if with_moto:
            rec.update(validator.motorcycle(model))
        if with_real:
            rec.update(real_validation())
        rec["s"] = round(elapsed, 1)
        assert not any(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
        history.append(rec)
        write_log(rec)
        print(json.dumps(rec), flush=True)
        val = best.get("metric")
        if val in rec and rec[val] < best["value"]:
            best.update(value=rec[val], step=step, record=rec)
            save_model("best.pt", rec)
        return rec

    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True
        print(f"signal {signum}: stopping after this step", flush=True)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    if step == 0 and not args.no_val_at_start:
        validate(args.moto_every > 0, args.real_every > 0)
    call_start = time.time()

    batches = Batches(args, step + 1, args.workers)
    bad_steps = 0
    print(f"training steps {step + 1}..{args.steps}, crops {args.crop}, batch {args.batch}, iters {args.iters}, "
          f"lr {args.lr}, device {device}, threads {args.threads}", flush=True)
    while step < args.steps and not stop["flag"] and not (args.stop_at and step >= args.stop_at):
        if args.stop_after_seconds and time.time() - call_start > args.stop_after_seconds:
            print(f"--stop-after-seconds {args.stop_after_seconds}: stopping at step {step}", flush=True)
            break
        t0 = time.time()
        im1, im2, flow, valid, kinds = batches.get(step + 1)
        t_data = time.time() - t0
        im1 = torch.from_numpy(im1).to(device)
        im2 = torch.from_numpy(im2).to(device)
        flow = torch.from_numpy(flow).to(device)
        valid = torch.from_numpy(valid).to(device)

        optimizer.zero_grad(set_to_none=True)
        preds = model(im1, im2, iters=batches.iters_for(step + 1))
        loss, metrics = sequence_loss(preds, flow, valid, args.gamma)
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            bad_steps += 1
            step += 1
            scheduler.step()
            rec = {"step": step, "loss": None, "skipped": "non-finite loss"}
            write_log(rec)
            print(json.dumps(rec), flush=True)
            if bad_steps >= 5:
                print("5 non-finite losses in a row: stopping (last.pt is the last good state)", flush=True)
                break
            continue
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip))
        if not math.isfinite(gnorm):
            bad_steps += 1
            optimizer.zero_grad(set_to_none=True)
            step += 1
            scheduler.step()
            write_log({"step": step, "loss": loss_value, "skipped": "non-finite gradient"})
            if bad_steps >= 5:
                print("5 non-finite gradients in a row: stopping", flush=True)
                break
            continue
        bad_steps = 0
        optimizer.step()
        scheduler.step()
        step += 1
        dt = time.time() - t0
        elapsed += dt
        rec = {"step": step, "loss": round(loss_value, 4), "epe": round(metrics["epe"], 3),
               "epe_v0": round(metrics["epe_v0"], 2), "1px": round(metrics["1px"], 3),
               "gt_mag": round(metrics["gt_mag"], 2), "crop": list(batches.crop_for(step)), "kinds": kinds,
               "lr": float(f"{scheduler.get_last_lr()[0]:.4g}"), "gnorm": round(gnorm, 2),
               "sec": round(dt, 2), "data_sec": round(t_data, 3), "s": round(elapsed, 1)}
        write_log(rec)
        if step % 10 == 0 or step <= 5:
            print(json.dumps(rec), flush=True)

        moto = args.moto_every > 0 and step % args.moto_every == 0
        real = args.real_every > 0 and step % args.real_every == 0
        if (args.val_every > 0 and step % args.val_every == 0) or moto or real:
            rec = validate(moto, real)
            if moto and args.keep_every == 0:
                save_model(f"step_{step:06d}.pt", rec)
        if args.keep_every > 0 and step % args.keep_every == 0:
            save_model(f"step_{step:06d}.pt", history[-1] if history else {})
        if step % args.ckpt_every == 0:
            save_last()

    batches.close()
    if step >= args.steps and (not history or history[-1]["step"] != step):
        validate(args.moto_every > 0, args.real_every > 0)
    save_last()
    if step >= args.steps:
        save_model("final.pt", history[-1] if history else {})
    print(f"stopped at step {step}; best {best['metric']} = {best['value']} at step {best['step']}", flush=True)
    log.close()


if __name__ == "__main__":
    main()
