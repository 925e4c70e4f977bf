#!/usr/bin/env bash
# Reproduces the bundled demo model from the shared CPU warm start, as it was made: two phases on one
# CPU core, then export to models/csflow-default.safetensors (f16). Usage:
#   bash tools/train/reproduce.sh [WARM_START] [STEPS]
# WARM_START defaults to ../shared/pretrain/csflow-synthetic-pretrain.safetensors; STEPS (the step budget
# of the second phase, whose one-cycle schedule anneals to zero) to 420. Phase 1 is the first 100 steps of
# a 900-step schedule (the run was interrupted there; the data are a pure function of the step, so this
# replays it exactly).
set -euo pipefail
cd "$(dirname "$0")/../.."
warm=${1:-../shared/pretrain/csflow-synthetic-pretrain.safetensors}
steps=${2:-420}
common=(--crop 224 320 --crop 176 416 --batch 2 --iters 8 --wdecay 1e-4 --max-motion-frac 0.4 --threads 1)
python tools/train/train.py --init "$warm" --out runs/ft --steps 900 --stop-at 100 --lr 2e-4 "${common[@]}" \
    --val-every 100 --moto-every 300 --ckpt-every 50
python tools/train/train.py --init runs/ft/last.pt --out runs/ft2 --steps "$steps" --lr 2e-4 "${common[@]}" \
    --val-every 100 --moto-every 210 --ckpt-every 30
python tools/train/export.py runs/ft2/final.pt -o runs/ft2/csflow-ft.safetensors
python tools/convert.py runs/ft2/csflow-ft.safetensors -o models/csflow-default.safetensors --dtype f16 \
    --note "demo weights: shared CPU warm start + 100 + $steps fine-tuning steps on procedural scenes (tools/train/reproduce.sh)"
