# A training EXPERIMENT on the Waymo-derived GPUDrive scenes in ../shared/data (never shipped: the
# Waymo Open Dataset terms forbid redistributing the data or weights trained on it).
#   tsdit-sumo import gpudrive <20 scenes> --out work/waymo/train
#   tsdit-sumo import gpudrive <5 held-out scenes> --out work/waymo/val
#   tsdit-sumo train configs/train-waymo.yaml
# The held-out scenes are every fifth file of the sorted list (see the README).
data: [work/waymo/train]
val: [work/waymo/val]
val_shards: []
preset: tsdit-s
model: {}
batch_size: 4
lr: 5.0e-4
weight_decay: 0.05
warmup_steps: 100
total_steps: 1200
min_lr_ratio: 0.05
grad_clip: 1.0
ema_decay: 0.99
seed: 0
log_every: 20
eval_every: 200
ckpt_every: 200
val_windows: 0
val_samples: 6
out: work/waymo-exp
num_workers: 0
threads: 1
max_agents: 128
cache_shards: 25
device: cpu
