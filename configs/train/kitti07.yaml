# DeFeat-Net on the real KITTI odometry excerpt (sequence 07, 160 frames), sized for 2 CPU cores:
# 96x320 input, ResNet-18 at a quarter of the standard width, a shallow FeatNet.
# python -m defeat.train --config configs/train/kitti07.yaml --out runs/k07 --data-root ../shared/data
# On a GPU, try --set model.width=64 --set model.feat_width=32 --set model.feat_blocks=[3,16,3,3]
#   --set loss.max_positives=15000 --set data.size=[192,640] (the paper's networks; 192x640 is monodepth2's KITTI resolution, the paper states none).
seed: 0
data:
  sequences: [kitti_07]
  size: [96, 320]
  frame_gap: 1
model:
  num_layers: 18
  width: 16
  feat_width: 16
  feat_dims: 32
  feat_blocks: [1, 4, 1, 1]
loss:
  max_positives: 4000
train:
  batch_size: 4
  lr: 2.0e-4
  max_steps: 1000
  ckpt_every: 50
