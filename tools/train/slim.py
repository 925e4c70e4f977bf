"""Writes a train.py checkpoint without the optimizer state (a third of the size), for moving a run between
machines in small files: python tools/train/slim.py runs/x/last.pt runs/x/slim.pt. train.py --resume takes it
(AdamW's moments restart from zero; the schedule, step, RNG states and validation history carry on)."""

import sys

import torch


def main():
    src, dst = sys.argv[1:3]
    ck = torch.load(src, map_location="cpu", weights_only=False)
    ck.pop("optimizer", None)
    ck["rng"]["cuda"] = None  # a CPU machine cannot restore CUDA RNG states
    torch.save(ck, dst)


if __name__ == "__main__":
    main()
