#!/usr/bin/env bash
# One time slice of the real-footage fine-tuning (tools/train/README.md, "Real footage"), on a GPU when PyTorch
# sees one and on the CPU otherwise. Every call trains for at most SLICE_SECONDS (the check runs between steps,
# then last.pt is written), so it fits a 10-minute accelerator call; the next call resumes where it stopped.
#
#   bash tools/train/accelerator.sh [RUN_DIR]          # default runs/accel; repeat until RUN_DIR/final.pt exists
#
# Environment: SLICE_SECONDS (default 420), STEPS (schedule length of a new run: 3000 on a GPU, 240 on the CPU),
# VIDEO_DIR (folder holding vtest.avi and Megamind.avi; default: opencv-doc's), PYTHON (default python3),
# WORKERS (data threads; default 12 on a GPU), OUT (if set: a slim copy of the run, the optimizer state left out,
# is written there in 15 MB pieces with the log, so a run can move to a fresh machine: carry RUN_DIR with the
# pieces in it and the next call rebuilds slim.pt from them and resumes).
# A GPU machine has PyTorch, OpenCV and scikit-image but not the videos: copy them into an ignored folder of the
# checkout (e.g. runs/videos, 9.4 MB) and carry it, with VIDEO_DIR=runs/videos.
set -euo pipefail
cd "$(dirname "$0")/../.."
run_dir=${1:-runs/accel}
py=${PYTHON:-python3}
slice=${SLICE_SECONDS:-420}
mkdir -p "$run_dir"

if "$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)'; then
    device=(--device cuda --threads 4 --workers "${WORKERS:-12}")
    steps=${STEPS:-3000}
    size=(--batch 4 --max-batch-pixels 1800000)
else
    device=(--device cpu --threads 2 --workers "${WORKERS:-1}")
    steps=${STEPS:-240}
    size=(--batch 2 --max-batch-pixels 400000)
fi
common=("${device[@]}" --stop-after-seconds "$slice")
[ -n "${VIDEO_DIR:-}" ] && common+=(--video-dir "$VIDEO_DIR")

if [ ! -f "$run_dir/last.pt" ] && compgen -G "$run_dir/slim.pt.part-*" >/dev/null; then
    cat "$run_dir"/slim.pt.part-* >"$run_dir/slim.pt"
fi
if [ -f "$run_dir/last.pt" ]; then
    "$py" tools/train/train.py --out "$run_dir" --resume "${common[@]}"
elif [ -f "$run_dir/slim.pt" ]; then
    "$py" tools/train/train.py --out "$run_dir" --resume "$run_dir/slim.pt" "${common[@]}"
else
    # The recipe of the CPU run that made the bundled model (tools/train/reproduce.sh), with more steps.
    "$py" tools/train/train.py --init models/csflow-default.safetensors --out "$run_dir" --steps "$steps" \
        --lr 1e-4 --wdecay 1e-4 \
        --crop 432 1024 --crop 432 1024 --crop 432 1024 --crop 368 1240 --crop 576 768 --crop 288 640 \
        --crop 224 320 "${size[@]}" --iters 6 --iters-large 4 --large-pixels 300000 \
        --video-prob 0.4 --still-prob 0.25 --max-motion-px 128 --max-motion-frac 0.4 \
        --val-synthetic 4 --val-every 0 --moto-every 0 --real-every $((steps / 2)) --real-pairs 2 \
        --keep-every $((steps / 6)) --ckpt-every 20 --no-val-at-start --best-metric val_real_moto_epe "${common[@]}"
fi

if [ -n "${OUT:-}" ]; then
    "$py" tools/train/slim.py "$run_dir/last.pt" "$OUT/slim.pt"
    (cd "$OUT" && split -b 15000000 slim.pt slim.pt.part- && rm slim.pt)
    cp "$run_dir/log.jsonl" "$OUT/"
fi
if [ -f "$run_dir/final.pt" ]; then
    "$py" tools/train/export.py "$run_dir/final.pt" -o "$run_dir/csflow-real.safetensors"
    echo "schedule done: $run_dir/csflow-real.safetensors (bundle it with tools/convert.py, see reproduce.sh)"
fi
