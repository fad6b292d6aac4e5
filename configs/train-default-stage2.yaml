# An EXPERIMENT (not shipped, eighth stop): the bundled checkpoint of then (before routes) trained
# 4,000 steps more on the data of tools/train_default.sh (steps 1-3), with a fresh warm-up and
# cosine decay at a lower peak rate and another data order (seed 1); the README's "Trained longer"
# gives what it did. 25 min on 2 cores:
#   python -m model.train configs/train-default-stage2.yaml --set "data=[<the per-network folders>]" \
#       --set "val=[work/val]" --set init_from=bridge/checkpoints/tsdit-s.pt
data: [work/shards/train]   # tools/train_default.sh passes the per-network folders
val: [work/shards/val]      # the bundled networks (networks/*/*.sumocfg)
val_shards: []
preset: tsdit-s
model: {latent_noise_std: 0.5}   # as stage 1 (the checkpoint's own config wins with init_from)
init_from: bridge/checkpoints/tsdit-s.pt
batch_size: 8
lr: 3.0e-4
weight_decay: 0.01
warmup_steps: 100
total_steps: 4000          # ~25 min at ~2.6 steps/s on 2 CPU cores
min_lr_ratio: 0.05
grad_clip: 1.0
ema_decay: 0.995
seed: 1
log_every: 20
eval_every: 1000
ckpt_every: 200
val_windows: 48
val_samples: 6
out: work/train-default-2
num_workers: 1
threads: 1
max_agents: 128
cache_shards: 2
device: cpu
