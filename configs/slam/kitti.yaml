# Denser keyframes for real driving (KITTI): better accuracy, about half the speed of default.yaml.
# The final bundle adjustment also estimates the focal length (one pass: a second one with it, as in
# kitti_sift.yaml, spread ORB's results more, 0.14-0.31 m over seeds 0-3).
# KITTI 07 excerpt (160 frames, ATE Sim(3), seeds 0 / 1 / 2 / 3 / 4): ORB 0.248 / 0.198 / 0.174 / 0.178 / 0.150 m
# (mean 0.190; f 707.1 -> 687-697 px); with the frames between keyframes left rigid (backend.rescale_non_keyframes
# false) 0.255 / 0.201 / 0.174 / 0.180 / 0.150 m (mean 0.192); without the focal refinement either
# 0.236 / 0.305 / 0.286 / 0.255 / 0.386 m (mean 0.294),
# without track_linking either (seeds 0-2) 0.244 / 0.323 / 0.294 m. For SIFT use kitti_sift.yaml (mean 0.090 m).
# python -m slam.run --sequence kitti_07 --data-root ../shared/data --frontend orb --config configs/slam/kitti.yaml
keyframe:
  min_inliers: 60
  min_inlier_ratio: 0.25
  max_distance_ratio: 0.15
tracker:
  extra_edges: 2
# ORB's long-range matches need a stricter ratio and a tighter search than SIFT's (kitti_sift.yaml keeps
# 0.9 / 15 px: at 0.7 / 8 px SIFT got worse, 0.12 / 0.15 -> 0.20 / 0.22 m at seeds 0 / 1)
track_linking:
  enabled: true
  ratio: 0.7
  radius: 8.0
global_ba:
  refine_focal: true
backend:
  rescale_non_keyframes: true
