# The committed demo checkpoints (defeat/assets/demo.pt and demo_nofeat.pt): synthetic day and night,
# sized for 2 CPU cores and small files (8.2 MB + 6.9 MB). They were made with:
#   OMP_NUM_THREADS=1 python -m defeat.train --config configs/train/demo.yaml --out runs/demo_train
#   python -m defeat.export --run runs/demo_train --out defeat/assets/demo.pt
#   OMP_NUM_THREADS=1 python -m defeat.train --config configs/train/demo.yaml --out runs/demo_nofeat \
#       --set model.use_features=false          # the paper's "DeFeat (no feat)" ablation, same data and steps
#   python -m defeat.export --run runs/demo_nofeat --checkpoint step_0000600.pt --out defeat/assets/demo_nofeat.pt
# The same thread count replays the run bit for bit (checked on the first 20 steps).
seed: 0
data:
  sequences: [synthetic_day, synthetic_night]
  size: [96, 320]
  frame_gap: 1
model:
  num_layers: 18
  width: 16
  feat_width: 16
  feat_dims: 16
  feat_blocks: [1, 4, 1, 1]
loss:
  max_positives: 4000
train:
  batch_size: 4
  lr: 3.0e-4
  lr_decay_steps: 600
  lr_decay: 0.3
  max_steps: 600
  ckpt_every: 100
