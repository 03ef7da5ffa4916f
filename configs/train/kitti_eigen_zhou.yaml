# DeFeat-Net on the Eigen-Zhou split of KITTI raw (monodepth2's setting: 39 810 training targets, frames -+1
# of the same camera), for a user with the dataset and a GPU. Paper-width networks at 192x640; the loss
# weighting, warm-ups and known-warp term of configs/train/defeat.yaml.
#   python -m defeat.train --config configs/train/kitti_eigen_zhou.yaml --data-root KITTI_RAW --out runs/eigen_zhou --device cuda
# KITTI_RAW holds DATE/DATE_drive_XXXX_sync/image_02/data/*.png (monodepth2's --data_path) and the split file
# below (or give data.split an absolute path). Frames are decoded per batch, so nothing is cached in memory.
seed: 0
data:
  sequences: []
  split: splits/eigen_zhou/train_files.txt
  size: [192, 640]
  frame_gap: 1
model:
  num_layers: 18
loss:
  feat_warp_weight: 0.25
  contrastive_weight: 0.25
  feat_warp_warmup: 1500
  feat_warp_trains_features: false
  known_warp_weight: 2.0
train:
  batch_size: 12
  lr: 1.0e-4
  lr_decay_steps: 49000       # monodepth2: x0.1 after 15 of 20 epochs (3317 steps each at batch 12)
  lr_decay: 0.1
  max_steps: 66340
  ckpt_every: 1000
  log_every: 50
  amp: true
