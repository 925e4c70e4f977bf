#!/usr/bin/env bash
# Reproduces the real-footage candidate of issue 13 (NOT bundled: Motorcycle got worse, see tools/train/README.md,
# "Real footage") from the bundled model, as it was made on the 2-core CPU, then scores it with real_footage.py.
#   bash tools/train/reproduce_real.sh            # needs opencv-doc's vtest.avi and Megamind.avi, cargo build --release
# Phase A is the first 83 steps of a 240-step schedule (the run was stopped there; the data are a pure function
# of the step, so --stop-at replays it). Phase B is a fresh 140-step schedule from A with more procedural and
# stereo-like scenes.
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${PYTHON:-python3}
sizes=(--crop 432 1024 --crop 432 1024 --crop 432 1024 --crop 368 1240 --crop 576 768 --crop 288 640)
common=(--wdecay 1e-4 --batch 2 --max-batch-pixels 400000 --iters 6 --iters-large 4 --large-pixels 300000
        --max-motion-px 128 --max-motion-frac 0.4 --val-synthetic 4 --val-every 0 --moto-every 0 --real-pairs 2
        --no-val-at-start --best-metric val_real_moto_epe --threads 2)
"$py" tools/train/train.py --init models/csflow-default.safetensors --out runs/real1 --steps 240 --stop-at 83 \
    --lr 1e-4 "${sizes[@]}" --crop 224 320 --video-prob 0.4 --still-prob 0.25 --real-every 120 --keep-every 40 \
    --ckpt-every 20 "${common[@]}"
"$py" tools/train/train.py --init runs/real1/last.pt --out runs/real2 --steps 140 --seed 1235 --lr 8e-5 \
    "${sizes[@]}" --crop 288 640 --crop 224 320 --video-prob 0.3 --still-prob 0.2 --horizontal-prob 0.35 \
    --real-every 70 --keep-every 35 --ckpt-every 10 "${common[@]}"
"$py" tools/train/export.py runs/real2/final.pt -o runs/real2/csflow-real.safetensors
"$py" tools/convert.py runs/real2/csflow-real.safetensors --dtype f16 -o runs/real2/csflow-real-f16.safetensors \
    --note "real-footage candidate: bundled model + 83 + 140 steps (tools/train/reproduce_real.sh)"
"$py" tools/train/real_footage.py --model runs/real2/csflow-real-f16.safetensors --out runs/real2/pictures
