# configs/slam/kitti.yaml for SIFT: new keyframe depths only from matches triangulated at 2 degrees or more
# (topped up to 150 by the best-conditioned weaker ones). SIFT's sub-pixel keypoints keep enough such matches
# on the slow turns; ORB's do not, and it is better off with kitti.yaml.
# Before the final bundle adjustment, keyframes up to 12 apart are matched and their landmark tracks joined.
# KITTI 07 excerpt (160 frames, ATE Sim(3), seeds 0 / 1 / 2): SIFT 0.122 / 0.151 / 0.166 m (without track_linking
# 0.204 / 0.213 / 0.249 m; kitti.yaml: 0.404 / 0.409 / 0.439 m).
# python -m slam.run --sequence kitti_07 --data-root ../shared/data --frontend sift --config configs/slam/kitti_sift.yaml
keyframe:
  min_inliers: 60
  min_inlier_ratio: 0.25
  max_distance_ratio: 0.15
tracker:
  extra_edges: 2
  min_triangulation_deg: 2.0
  weak_triangulation_deg: 0.5
  min_depth_points: 150
track_linking:
  enabled: true
