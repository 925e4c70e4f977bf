#!/usr/bin/env bash
# Reproduces the bundled demo model from the shared CPU warm start, as it was made: three phases on one
# CPU core, then export to models/csflow-default.safetensors (f16). Usage:
#   bash tools/train/reproduce.sh [WARM_START] [PHASE3_STEPS]
# WARM_START defaults to ../shared/pretrain/csflow-synthetic-pretrain.safetensors; PHASE3_STEPS (the step
# budget of the last, lower-rate phase) to 300. Phase 1 is the first 100 steps of a 900-step schedule (the
# run was interrupted there; the data are a pure function of the step, so this replays it exactly).
set -euo pipefail
cd "$(dirname "$0")/../.."
warm=${1:-../shared/pretrain/csflow-synthetic-pretrain.safetensors}
phase3=${2:-300}
common=(--crop 224 320 --crop 176 416 --batch 2 --iters 8 --wdecay 1e-4 --max-motion-frac 0.4 --threads 1)
python tools/train/train.py --init "$warm" --out runs/ft --steps 900 --stop-at 100 --lr 2e-4 "${common[@]}" \
    --val-every 100 --moto-every 300 --ckpt-every 50
python tools/train/train.py --init runs/ft/last.pt --out runs/ft2 --steps 420 --lr 2e-4 "${common[@]}" \
    --val-every 100 --moto-every 210 --ckpt-every 30
python tools/train/train.py --init runs/ft2/final.pt --out runs/ft3 --steps "$phase3" --lr 1e-4 --seed 1236 \
    "${common[@]}" --val-every 100 --moto-every 150 --ckpt-every 30
python tools/train/export.py runs/ft3/final.pt -o runs/ft3/csflow-ft.safetensors \
    --model-out models/csflow-default.safetensors
