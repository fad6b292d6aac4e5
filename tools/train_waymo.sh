#!/bin/bash
# The Waymo-only training EXPERIMENT of the README ("Trained on real data only"; never shipped: the
# Waymo Open Dataset terms forbid redistributing weights trained on it). Needs ../shared/data.
# Of the 25 GPUDrive scenes (sorted by file name), every fifth (from the first) is the test set; of
# the other 20, every fifth (from the second) tunes the run (best.pt is chosen on them); the other
# 16 train it, a window every 5 steps, with the one raw WOMD Scenario. About 6 minutes here.
#   [PYTHON=.venv/bin/python] bash tools/train_waymo.sh [--set overrides for the training, e.g. --set seed=1]
# then: tsdit-sumo evaluate --data work/waymo/val --checkpoint work/waymo-exp/best.pt --k 6 --seed S
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python}"
T=("$PY" -m bridge.cli)
SRC=../shared/data
[ -d "$SRC/waymo_gpudrive" ] || { echo "train_waymo.sh: $SRC/waymo_gpudrive not found" >&2; exit 2; }
mapfile -t S < <(ls "$SRC"/waymo_gpudrive/*.json | sort)
test=(); rest=(); tune=(); fit=()
for i in "${!S[@]}"; do if (( i % 5 == 0 )); then test+=("${S[$i]}"); else rest+=("${S[$i]}"); fi; done
for i in "${!rest[@]}"; do if (( i % 5 == 1 )); then tune+=("${rest[$i]}"); else fit+=("${rest[$i]}"); fi; done
rm -rf work/waymo
"${T[@]}" import gpudrive "${fit[@]}" --stride 5 --out work/waymo/fit5
"${T[@]}" import gpudrive "${tune[@]}" --out work/waymo/tune
"${T[@]}" import gpudrive "${test[@]}" --out work/waymo/val
"${T[@]}" import womd "$SRC"/womd/*.tfrecord --stride 10 --out work/waymo/womd
"$PY" -m model.train configs/train-waymo.yaml "$@"
