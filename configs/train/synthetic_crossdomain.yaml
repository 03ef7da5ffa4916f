# Fine-tune the demo model with the cross-domain feature loss (defeat.losses.cross_domain): the paper's
# self-supervised objective on the evaluation town's day and night runs, plus eq. 7-8 between aligned
# day and night frames of a second town (synthetic_*_town1), whose ground-truth depth and poses supply
# the correspondences. The evaluation town's ground truth is never used.
#   python -m defeat.train --config configs/train/synthetic_crossdomain.yaml --out runs/crossdomain
seed: 0
data:
  sequences: [synthetic_day, synthetic_night]
  size: [96, 320]
  frame_gap: 1
model:                      # must match the checkpoint in train.init_from
  num_layers: 18
  width: 16
  feat_width: 16
  feat_dims: 16
  feat_blocks: [1, 4, 1, 1]
loss:
  max_positives: 4000
train:
  init_from: defeat/assets/demo.pt
  batch_size: 4
  lr: 1.0e-4
  max_steps: 2000
  ckpt_every: 100
cross_domain:
  weight: 1.0
  runs: [[synthetic_day_town1, synthetic_night_town1]]
  batch_size: 4
  max_positives: 3000
  margin: 1.0               # wider than the self-supervised term's 0.5: day/night negatives must be pushed further
