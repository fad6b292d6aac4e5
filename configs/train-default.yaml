# The default checkpoint (bridge/checkpoints/tsdit-s.pt): tsdit-s on the eight generated training
# networks, validated on the four bundled networks (never trained on). tools/train_default.sh
# records the data and runs this config with the data and output folders set by --set.
data: [work/shards/train]   # tools/train_default.sh passes the per-network folders
val: [work/shards/val]      # the bundled networks (networks/*/*.sumocfg)
val_shards: []
preset: tsdit-s
model: {latent_noise_std: 0.5, route_ahead: true}   # a coarse latent (the prior can match it); each car reads its route ahead
batch_size: 8
lr: 5.0e-4
weight_decay: 0.01
warmup_steps: 200
total_steps: 3600          # ~35 min at ~1.8 steps/s on 2 CPU cores
min_lr_ratio: 0.05
grad_clip: 1.0
ema_decay: 0.995
seed: 0
log_every: 20
eval_every: 600
ckpt_every: 200
val_windows: 48
val_samples: 6
out: work/train-default
num_workers: 1             # the loader on one core, the model on the other
threads: 1                 # 2 torch threads on 2 shared cores spin-wait badly under load (measured 10x slower)
max_agents: 128
cache_shards: 2
device: cpu
