# A training EXPERIMENT on the Waymo-derived GPUDrive scenes in ../shared/data (never shipped: the
# Waymo Open Dataset terms forbid redistributing the data or weights trained on it). The README's
# "Trained on real data only" gives the figures. Of the 25 scenes (sorted by file name), every fifth
# is the test set; of the other 20, every fifth (from the second) tunes the run (best.pt is chosen on
# them), the remaining 16 train it, cut into a window every 5 steps:
#   tsdit-sumo import gpudrive <16 training scenes> --stride 5 --out work/waymo/fit5
#   tsdit-sumo import gpudrive <4 tuning scenes> --out work/waymo/tune
#   tsdit-sumo import gpudrive <5 test scenes> --out work/waymo/val
#   tsdit-sumo import womd ../shared/data/womd/*.tfrecord --stride 10 --out work/waymo/womd
#   tsdit-sumo train configs/train-waymo.yaml
#   tsdit-sumo evaluate --data work/waymo/val --checkpoint work/waymo-exp/best.pt --k 6 --seed S --out DIR
data: [work/waymo/fit5, work/waymo/womd]
val: [work/waymo/tune]
val_shards: []
preset: tsdit-s
model: {}
batch_size: 4
lr: 5.0e-4
weight_decay: 0.05
warmup_steps: 100
total_steps: 3000
min_lr_ratio: 0.05
grad_clip: 1.0
ema_decay: 0.99
seed: 0
log_every: 20
eval_every: 250
ckpt_every: 250
val_windows: 0
val_samples: 6
out: work/waymo-exp
num_workers: 0
threads: 1
max_agents: 128
cache_shards: 25
device: cpu
rotate: false  # measured on the tuning scenes: with it the model stayed at constant velocity for 3,000 steps
