# DeFeat-Net on the project's two Oxford RobotCar runs, day (2015-08-27-10-06-57) and night (2014-12-16-18-44-24),
# for a user with the dataset and a GPU: the registry's robotcar_{day,night}_train (Bumblebee XB3 left camera,
# demosaiced and undistorted, every 2nd frame). Paper-width networks at 352x480 (the official code's size, and
# the camera's 4:3); the loss weighting, warm-ups and known-warp term of configs/train/defeat.yaml, with the
# day run first while depth and pose bootstrap.
#   python -m defeat.train --config configs/train/robotcar_day_night.yaml --data-root D --out runs/robotcar --device cuda
# D holds robotcar/<run>/{stereo.timestamps, stereo/left/} and the SDK's models/ and extrinsics/
# (python -m defeat.data check robotcar_day_train says what is missing). Depth tables afterwards:
#   python -m defeat.depth_eval --protocol robotcar_night --checkpoint runs/robotcar/checkpoints/last.pt --data-root D
seed: 0
data:
  sequences: [robotcar_day_train, robotcar_night_train]
  size: [352, 480]
  frame_gap: 1
  warmup_sequences: [robotcar_day_train]
  warmup_steps: 2000
model:
  num_layers: 18
loss:
  feat_warp_weight: 0.25
  contrastive_weight: 0.25
  feat_warp_warmup: 1500
  feat_warp_trains_features: false
  known_warp_weight: 2.0
train:
  batch_size: 8
  lr: 1.0e-4
  lr_decay_steps: 30000
  lr_decay: 0.1
  max_steps: 40000
  ckpt_every: 1000
  log_every: 50
  amp: true
