# configs/slam/kitti.yaml for SIFT: new keyframe depths only from matches triangulated at 2 degrees or more
# (topped up to 150 by the best-conditioned weaker ones). SIFT's sub-pixel keypoints keep enough such matches
# on the slow turns; ORB's do not, and it is better off with kitti.yaml.
# Before the final bundle adjustment, keyframes up to 12 apart are matched and their landmark tracks joined.
# The final adjustment also estimates the focal length, and the sequence is then tracked a second time with it.
# The second pass's final adjustment also gets two-view rotation factors between consecutive keyframes, with
# the gauge held 0.4 of the way into the run rather than on the slow start (README, "Monocular scale drift").
# Frames between keyframes keep their place between their keyframe and the next (backend.rescale_non_keyframes).
# KITTI 07 excerpt (160 frames, ATE Sim(3), seeds 0 / 1 / 2 / 3 / 4):
#   this file                                 0.086 / 0.089 / 0.085 / 0.100 / 0.088 m (mean 0.0897; f 707.1 -> 687-693 px;
#                                             RPE 0.011-0.013 m per frame)
#   rotation factors, gauge at the start      0.103 / 0.099 / 0.122 / 0.118 / 0.119 m (better rotations, worse scale)
#   no rotation factors (held_at 0)           0.093 / 0.095 / 0.105 / 0.090 / 0.095 m (mean 0.096; f -> 696-698 px; RPE 0.014 m)
#   ... and frames rigid with their keyframe  0.094 / 0.096 / 0.101 / 0.092 / 0.097 m (mean 0.096; RPE 0.021 m)
# Older rows (no rotation factors, frames rigid):
#   one pass (global_ba.focal_passes=1)       0.099 / 0.104 / 0.113 / 0.104 / 0.122 m (mean 0.108)
#   no focal refinement                       0.122 / 0.151 / 0.166 / 0.152 / 0.156 m (mean 0.149)
#   without track_linking either (seeds 0-2)  0.204 / 0.213 / 0.249 m; kitti.yaml: 0.404 / 0.409 / 0.439 m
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
global_ba:
  refine_focal: true
  focal_passes: 2
  held_at: 0.4
rotation_factors:
  enabled: true
backend:
  rescale_non_keyframes: true
