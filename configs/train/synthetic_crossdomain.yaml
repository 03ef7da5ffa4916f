# Cross-domain features (defeat.losses.cross_domain; the paper's proposed future work, section 5): fine-tune
# demo.pt's FeatNet on eq. 7-8 between aligned day and night frames of a second town (synthetic_*_town1), whose
# ground-truth depth and poses supply the correspondences; frames 3 apart within each run are paired as well.
# DispNet and PoseNet stay as trained (train.objective: cross_domain). The evaluation town's ground truth is
# never used. The shipped defeat/assets/demo_xdomain.pt was made with (3000 steps):
#   python -m defeat.train --config configs/train/synthetic_crossdomain.yaml --out runs/crossdomain
#   python -m defeat.export --run runs/crossdomain --out defeat/assets/demo_xdomain.pt
# --set train.objective=full adds the self-supervised losses on data.sequences (all three networks; much slower steps).
seed: 0
data:
  sequences: [synthetic_day, synthetic_night]   # used by train.objective=full only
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
  objective: cross_domain
  batch_size: 4
  lr: 3.0e-4
  max_steps: 3000
  ckpt_every: 250
cross_domain:
  weight: 1.0
  runs: [[synthetic_day_town1, synthetic_night_town1]]
  within_gap: 3
  batch_size: 4
  max_positives: 3000
  margin: 1.0               # wider than the self-supervised term's 0.5: day/night negatives must be pushed further
