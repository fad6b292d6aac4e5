# An EXPERIMENT (README, "Each car's route ahead"): the bundled checkpoint fine-tuned with
# `route_ahead` on recordings that carry each vehicle's route (steps 1-3 of tools/train_default.sh,
# which record `agent_route` since the eighteenth stop). The route encoder starts at zero, so the run
# starts from the bundled model's own behaviour.
data: [work/shards/train]   # the per-network folders, by --set
val: [work/shards/val]
val_shards: []
preset: tsdit-s
model: {route_ahead: true}
init_from: bridge/checkpoints/tsdit-s.pt
batch_size: 8
lr: 3.0e-4
weight_decay: 0.01
warmup_steps: 100
total_steps: 2000          # ~13 min at ~2.6 steps/s on 2 CPU cores
min_lr_ratio: 0.05
grad_clip: 1.0
ema_decay: 0.995
seed: 2
log_every: 20
eval_every: 500
ckpt_every: 500
val_windows: 48
val_samples: 6
out: work/route/ft
num_workers: 1
threads: 1
max_agents: 128
cache_shards: 2
device: cpu
