# Denser keyframes for real driving (KITTI): better accuracy than default.yaml, at a lower speed.
# The final bundle adjustment also estimates the focal length (one pass: a second one with it, as in
# kitti_sift.yaml, spread ORB's results more over the seeds).
# On the KITTI 07 excerpt the focal refinement, track linking and moving the frames between keyframes
# with them (backend.rescale_non_keyframes; only slightly) each lower ORB's mean ATE (docs/experiments.md).
# For SIFT use kitti_sift.yaml.
# python -m slam.run --sequence kitti_07 --data-root ../shared/data --frontend orb --config configs/slam/kitti.yaml
keyframe:
  min_inliers: 60
  min_inlier_ratio: 0.25
  max_distance_ratio: 0.15
tracker:
  extra_edges: 2
# ORB's long-range matches need a stricter ratio and a tighter search than SIFT's (kitti_sift.yaml keeps
# 0.9 / 15 px: at 0.7 / 8 px SIFT got worse)
track_linking:
  enabled: true
  ratio: 0.7
  radius: 8.0
global_ba:
  refine_focal: true
backend:
  rescale_non_keyframes: true
