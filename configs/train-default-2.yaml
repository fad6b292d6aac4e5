# The default checkpoint's second stage (tools/train_default.sh, step 5): the first stage's best.pt
# (configs/train-default.yaml) trained 2,000 steps more on the same recordings, with a fresh warm-up
# and cosine decay at a lower peak rate and another data order. The script sets init_from, data, val
# and out.
data: [work/shards/train]   # tools/train_default.sh passes the per-network folders
val: [work/shards/val]
val_shards: []
preset: tsdit-s
model: {}                  # the first stage's config (route_ahead, latent_noise_std) comes with init_from
init_from: work/train-default/best.pt
batch_size: 8
lr: 3.0e-4
weight_decay: 0.01
warmup_steps: 100
total_steps: 2000          # ~14 min at ~2.4 steps/s on 2 CPU cores
min_lr_ratio: 0.05
grad_clip: 1.0
ema_decay: 0.995
seed: 2
log_every: 20
eval_every: 500
ckpt_every: 200
val_windows: 48
val_samples: 6
out: work/train-default-2
num_workers: 1
threads: 1
max_agents: 128
cache_shards: 2
device: cpu
