# Tiny training run for tests and smoke checks (seconds on 2 CPU cores).
# Record data first, e.g.:
#   tsdit-sumo record networks/grid/grid.sumocfg --out runs/record-tiny --steps 300
data: [runs/record-tiny]
val: []
val_shards: []
preset: tsdit-tiny
model: {}
batch_size: 2
lr: 1.0e-3
weight_decay: 0.01
warmup_steps: 5
total_steps: 20
grad_clip: 1.0
ema_decay: 0.9
seed: 0
log_every: 5
eval_every: 10
ckpt_every: 10
val_windows: 4
val_samples: 6
out: runs/train-tiny
num_workers: 0
threads: 1
max_agents: 32
cache_shards: 2
device: cpu
