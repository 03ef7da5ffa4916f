# configs/slam/kitti.yaml for SIFT: new keyframe depths only from matches triangulated at 2 degrees or more
# (topped up to 150 by the best-conditioned weaker ones). SIFT's sub-pixel keypoints keep enough such matches
# on the slow turns; ORB's do not, and it is better off with kitti.yaml.
# Before the final bundle adjustment, keyframes up to 12 apart are matched and their landmark tracks joined.
# The final adjustment also estimates the focal length, and the sequence is then tracked a second time with it.
# The second pass's final adjustment also gets two-view rotation factors between consecutive keyframes, with
# the gauge held 0.4 of the way into the run rather than on the slow start (docs/known_limits.md,
# "Monocular scale drift"). Frames between keyframes keep their place between their keyframe and the next
# (backend.rescale_non_keyframes). On the KITTI 07 excerpt each of these steps lowers the ATE, the last one
# the RPE; the rotation factors only with the gauge held later (at the start they give better rotations but
# a worse scale). The figures are in docs/experiments.md.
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
