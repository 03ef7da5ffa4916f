# Denser keyframes for real driving (KITTI): better accuracy, about half the speed of default.yaml.
# KITTI 07 excerpt (160 frames, ATE Sim(3)): ORB 0.24 m, SIFT 0.40 m with this file (seed 0).
# python -m slam.run --sequence kitti_07 --data-root ../shared/data --frontend sift --config configs/slam/kitti.yaml
keyframe:
  min_inliers: 60
  min_inlier_ratio: 0.25
  max_distance_ratio: 0.15
tracker:
  extra_edges: 2
