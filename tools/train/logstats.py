"""Summarise a train.py log: window means of loss / training EPE / step time, and the validation records.

    python tools/train/logstats.py runs/ft/log.jsonl [--window 25]
"""

import argparse
import json
import math


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log")
    ap.add_argument("--window", type=int, default=25)
    a = ap.parse_args()
    steps, vals, skipped = [], [], 0
    with open(a.log) as f:
        for line in f:
            r = json.loads(line)
            if any(k.startswith("val_") for k in r):
                vals.append(r)
            elif r.get("loss") is None or "skipped" in r:
                skipped += 1
            else:
                steps.append(r)
    print(f"{len(steps)} steps logged, {skipped} skipped (non-finite)")
    print(f"{'steps':>11} {'loss':>8} {'epe':>7} {'gt_mag':>7} {'lr':>9} {'epe/gt':>7} {'gnorm':>7} {'sec':>6}")
    for i in range(0, len(steps), a.window):
        w = steps[i:i + a.window]
        mean = lambda k: sum(r[k] for r in w) / len(w)  # noqa: E731
        bad = sum(1 for r in w if not math.isfinite(r["loss"]))
        print(f"{w[0]['step']:>5}-{w[-1]['step']:<5} {mean('loss'):8.2f} {mean('epe'):7.2f} {mean('gt_mag'):7.1f} "
              f"{w[-1]['lr']:9.3g} {mean('epe') / max(mean('gt_mag'), 1e-6):7.3f} {mean('gnorm'):7.1f} {mean('sec'):6.2f}" + (f"  non-finite {bad}" if bad else ""))
    keys = ["val_syn_epe", "val_syn_dis_epe", "val_moto436x1024_epe", "val_moto436x1024_fl",
            "val_moto436x1024_dis_epe", "val_moto741x500_epe", "val_moto741x500_fl", "val_moto741x500_dis_epe"]
    print("\nvalidation (EPE px, Fl %; dis = OpenCV DIS medium)")
    print(f"{'step':>5} " + " ".join(f"{k[4:]:>20}" for k in keys))
    for r in vals:
        print(f"{r['step']:>5} " + " ".join(f"{r[k]:>20}" if k in r else f"{'':>20}" for k in keys))


if __name__ == "__main__":
    main()
