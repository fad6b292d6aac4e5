#!/usr/bin/env bash
# Reproduce the default checkpoint bridge/checkpoints/tsdit-s.pt from nothing:
#   1. generate the eight training networks        (tools/make_networks.py --training, ~8 s)
#   2. record them natively with SUMO's drivers     (2 seeds x Krauss/IDM/EIDM, 600 s each, a window
#      every 2 s), two networks at a time, one shard folder per network
#   3. record the four bundled networks (networks/*/*.sumocfg) as the held-out validation set
#   4. train configs/train-default.yaml (tsdit-s, reading each car's route ahead since the eighteenth
#      stop)
#   5. train its best.pt 2,000 steps more (configs/train-default-2.yaml), then copy that run's best.pt
#      to bridge/checkpoints/tsdit-s.pt
#
# Usage: tools/train_default.sh [WORK]        (WORK defaults to work/; everything is written under it)
#        TRAIN_SET="total_steps=200" tools/train_default.sh   extra --set overrides (space separated)
#        NPROC=2 tools/train_default.sh       train with torchrun on NPROC processes (gloo on CPU)
#        RECORD_STEPS=300 SEEDS=0 CAR_FOLLOWING=Krauss TRAIN_SET="total_steps=5" COPY_TO=/tmp/x.pt \
#            tools/train_default.sh /tmp/smoke    a smoke test of the whole pipeline (about a minute)
#
# Measured on this machine (2 CPU cores), 2026-12-13, for the checkpoint bundled until the seventeenth stop:
#   networks 8 s; recording the 48 training variants on 2 processes and the validation set: 11 min
#   (14,160 windows, 2.0 M agent-windows; 232 validation windows); training configs/train-default.yaml,
#   3,600 steps of batch 8 at ~2 steps/s (1 torch thread + 1 loader worker): 29 min. Total: ~40 min.
# 2026-12-18, eighteenth stop, the bundled checkpoint with routes: recordings 6 min 20 s (from the
#   networks of step 1), stage 1 24 min 37 s, stage 2 13 min 48 s.
# 2026-12-18, after the highway ramps were redrawn (t_highway4's data changed): 37 min 58 s in all,
#   8 min of it networks and recordings. That checkpoint is not the bundled file (README, "The recipe
#   run again after the ramp fix").
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK="${1:-$ROOT/work}"
WORK="$(mkdir -p "$WORK" && cd "$WORK" && pwd)"
PY="${PYTHON:-python}"
RECORD_STEPS="${RECORD_STEPS:-6000}"            # steps (0.1 s) per training variant: 600 s of demand
VAL_STEPS="${VAL_STEPS:-$(( RECORD_STEPS / 2 ))}"
SEEDS="${SEEDS:-0 1}"
CAR_FOLLOWING="${CAR_FOLLOWING:-Krauss IDM EIDM}"
COPY_TO="${COPY_TO:-bridge/checkpoints/tsdit-s.pt}"
cd "$ROOT"

echo "== 1. training networks -> $WORK/nets" >&2
"$PY" tools/make_networks.py --training "$WORK/nets"

echo "== 2. recording the training networks -> $WORK/train/<network>" >&2
mkdir -p "$WORK/train"
find "$WORK/nets" -name '*.sumocfg' | sort > "$WORK/train/scenarios.txt"
# two recordings at a time (libsumo: one simulation per process); each its own shard folder
xargs -P 2 -I{} sh -c '"$0" -m bridge.record "$1" --out "$2/train/$(basename "$1" .sumocfg)" \
    --seeds $3 --car-following $4 --steps "$5" --every 20 --no-progress' \
    "$PY" {} "$WORK" "$SEEDS" "$CAR_FOLLOWING" "$RECORD_STEPS" < "$WORK/train/scenarios.txt"

echo "== 3. recording the held-out validation networks -> $WORK/val" >&2
"$PY" -m bridge.record networks/*/*.sumocfg --out "$WORK/val" --seeds 100 --car-following Krauss \
    --steps "$VAL_STEPS" --every 50 --no-progress

echo "== 4. training -> $WORK/train-default" >&2
DATA="[$(find "$WORK/train" -name manifest.json -printf '%h\n' | sort | paste -sd, -)]"
SETS=(--set "data=$DATA" --set "val=[$WORK/val]" --set "out=$WORK/train-default")
for kv in ${TRAIN_SET:-}; do SETS+=(--set "$kv"); done
if [[ "${NPROC:-1}" -gt 1 ]]; then
    "$PY" -m torch.distributed.run --standalone --nproc_per_node "$NPROC" -m model.train \
        configs/train-default.yaml "${SETS[@]}"
else
    "$PY" -m model.train configs/train-default.yaml "${SETS[@]}"
fi

echo "== 5. second stage -> $WORK/train-default-2" >&2
SETS2=(--set "data=$DATA" --set "val=[$WORK/val]" --set "out=$WORK/train-default-2"
       --set "init_from=$WORK/train-default/best.pt")
for kv in ${TRAIN_SET_2:-${TRAIN_SET:-}}; do SETS2+=(--set "$kv"); done
"$PY" -m model.train configs/train-default-2.yaml "${SETS2[@]}"

mkdir -p "$(dirname "$COPY_TO")"
cp "$WORK/train-default-2/best.pt" "$COPY_TO"
echo "== done: $COPY_TO (metrics: $WORK/train-default/metrics.jsonl, $WORK/train-default-2/metrics.jsonl)" >&2
