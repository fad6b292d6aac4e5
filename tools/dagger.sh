#!/usr/bin/env bash
# One round of DAgger on the training networks: the checkpoint drives every vehicle in closed loop
# (safety layer on), SUMO's driver labels the states it drives itself into, and the checkpoint is
# fine-tuned on those windows beside the native recording (which anchors the open-loop behaviour).
#   1. record the eight training networks in closed loop   (tsdit-sumo record --closed-loop: at every
#      window step, every 2 s, a share of the learned vehicles goes to SUMO's driver for the window's
#      8 s future, which labels only them)
#   2. fine-tune from the checkpoint on the closed-loop windows of every round so far ($WORK/dagger-*/,
#      DAgger's aggregation; counted DAGGER_REPEAT times per epoch) and the native ones
#      (configs/train-default.yaml with init_from)
#
# Usage: tools/dagger.sh CHECKPOINT [WORK]   (WORK defaults to work/; needs $WORK/nets and $WORK/train from
#        tools/train_default.sh; writes $WORK/dagger-<tag>/ and $WORK/ft-<tag>/, tag from TAG, default r1)
#        SEEDS="0 1" STEPS=3000 SHARE=0.1 DAGGER_REPEAT=10 TRAIN_SET="total_steps=1000" tools/dagger.sh ...
#
# DAGGER_REPEAT was 50 until the nineteenth stop. From the route checkpoint, one round's windows
# counted 50 times were 80 % of the fine-tune's data and pushed the open-loop ADE at 8 s from 0.455x
# to 0.544x constant velocity, with 12 % of standing agents' samples moving off within 1 s (log 8 %);
# counted 10 times (44 %) it stayed at 0.459x with 3.2 % (README, "DAgger from the route checkpoint").
#
# Measured on this machine (2 CPU cores), 2026-12-14, from the bundled checkpoint: recording 16
# variants (8 networks x 2 seeds, 300 s each) two at a time: 19 min (2,226 windows, 27,292 labelled
# vehicles); fine-tuning 1,000 steps: 10 min.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CKPT="$(realpath "${1:?usage: tools/dagger.sh CHECKPOINT [WORK]}")"
WORK="${2:-$ROOT/work}"
WORK="$(cd "$WORK" && pwd)"
PY="${PYTHON:-python}"
TAG="${TAG:-r1}"
SEEDS="${SEEDS:-0 1}"
STEPS="${STEPS:-3000}"
SHARE="${SHARE:-0.1}"
DAGGER_REPEAT="${DAGGER_REPEAT:-10}"
cd "$ROOT"
[[ -f "$WORK/train/scenarios.txt" ]] || { echo "$WORK/train/scenarios.txt: run tools/train_default.sh first" >&2; exit 2; }

echo "== 1. closed-loop recording with $CKPT -> $WORK/dagger-$TAG/<network>" >&2
mkdir -p "$WORK/dagger-$TAG"
xargs -P 2 -I{} sh -c '"$0" -m bridge.record "$1" --out "$2/dagger-$3/$(basename "$1" .sumocfg)" \
    --seeds $4 --steps "$5" --every 20 --closed-loop --checkpoint "$6" --expert-share "$7" --threads 1 \
    --no-progress' "$PY" {} "$WORK" "$TAG" "$SEEDS" "$STEPS" "$CKPT" "$SHARE" < "$WORK/train/scenarios.txt"

echo "== 2. fine-tuning -> $WORK/ft-$TAG" >&2
DATA="[$(find "$WORK" -mindepth 2 -maxdepth 2 -type d -name 't_*' \( -path "$WORK/dagger-*" -o -path "$WORK/train/*" \) \
    | sort | paste -sd, -)]"
SETS=(--set "data=$DATA" --set "data_repeat={\"$WORK/dagger-*\": $DAGGER_REPEAT}" --set "val=[$WORK/val]"
      --set "out=$WORK/ft-$TAG" --set "init_from=$CKPT" --set lr=2e-4 --set warmup_steps=50
      --set total_steps=1000 --set eval_every=500 --set ckpt_every=250)
for kv in ${TRAIN_SET:-}; do SETS+=(--set "$kv"); done
"$PY" -m model.train configs/train-default.yaml "${SETS[@]}"
echo "== done: $WORK/ft-$TAG/last.pt (metrics: $WORK/ft-$TAG/metrics.jsonl)" >&2
