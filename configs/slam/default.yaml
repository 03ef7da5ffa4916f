# DeFeat-SLAM run configuration (python -m slam.run --config ... --set key=value).
# Plain data; every key is checked: an unknown key in a file or in --set stops the run.
seed: 0                      # RANSAC seeds and cv2.setRNGSeed

frontend:
  kind: defeat               # defeat | orb | sift (--frontend overrides)
  chunk: 8                   # frames per batched network call
  prefetch: 1                # chunks decoded and run through the networks ahead of tracking (0: serial)
  posenet_prior: on_failure  # on_failure: PoseNet only when the constant-velocity prior fails | always
  device: auto               # auto | cpu | cuda
  size: null                 # working (h, w); null: the network input size, or for classical
  max_width: 1280            #   front ends without a network the image size capped at this width
  net_size: [192, 640]       # (h, w) DispNet/FeatNet run at (multiples of 32; PoseNet keeps its trained size);
                             #   null: the size they were trained at. The shipped models are 96x320; at 192x640 their
                             #   finer maps track far better on the synthetic loop, day and night, at several times
                             #   the cost (docs/experiments.md). Place recognition then runs FeatNet at the
                             #   trained size (FrameFeatures.place_desc): only there do day and night descriptors agree.
  learned_depth: false       # classical front ends: use the checkpoint's depth (only sensible when it was trained on this domain)
  keypoints:                 # defeat front end: where descriptors are sampled from the dense map
    method: corners          # corners (Shi-Tomasi on a CLAHE image) | saliency (descriptor map) | grid
    n: 1000
    nms_radius: 3
    border: 8
    quality: 0.001
    clahe: true              # contrast-normalise first (night)
    min_keypoints: 150       # fewer corners -> fill in with a grid
    grid_step: 12
    cells: [4, 8]
  classical:
    n_features: 2000
    clahe: false             # plain OpenCV baselines: no contrast normalisation
    cells: [4, 8]
    fast_threshold: 12

tracker:
  ratio: 0.9                 # Lowe ratio
  mutual: true
  guided: true               # restrict candidates around the prior-predicted position
  radius: 40.0               # px at working resolution
  pnp_max_error: 2.0         # px
  essential_max_error: 1.0   # px
  min_inliers: 25
  min_keypoints: 30
  prefer_essential_ratio: 1.5
  max_depth: 80.0
  lost_after: 3              # failed frames before a new segment starts
  extra_edges: 1             # covisibility edges from each new keyframe to earlier ones
  init_min_parallax_px: 15.0 # monocular initialisation
  init_min_points: 60
  init_max_frames: 30
  min_triangulation_deg: 0.5  # monocular: new keyframe depths from matches with this parallax ...
  weak_triangulation_deg: 0.5  # ... or, where that leaves fewer than min_depth_points, down to this
  min_depth_points: 150
  rescale_triangulation: false  # monocular: pin new triangulations to the reference's scale
  densify_min_deg: 2.0       # monocular: tracked frames triangulate the keyframe's depth-less matches at this parallax
  ransac_max_trials: 20000   # essential-matrix RANSAC samples at most (pycolmap's default, 100000, is too slow per frame)
  max_rotation_change_deg: 10.0  # a pose whose rotation is this far from the prior's (motion model / PoseNet) is rejected

keyframe:
  max_parallax_px: 80.0
  min_inlier_ratio: 0.1
  min_inliers: 35
  max_distance_ratio: 0.25
  max_frames: 20

local_ba:                    # sliding-window bundle adjustment at each new keyframe (gtsam)
  enabled: true
  window: 8                  # keyframes adjusted together, the newest included ...
  fixed: 4                   # ... the oldest this many held: they fix the gauge and the monocular scale
  iterations: 10
  sigma_px: 1.0
  huber_px: 2.0
  max_error_px: 4.0          # observations off by more afterwards leave their track
  max_depth: 80.0

track_linking:               # before global_ba: match keyframes min_gap..max_gap apart, join their tracks (slam.track_linking)
  enabled: false             # on in kitti_sift.yaml and kitti.yaml (ORB, stricter): both help on KITTI 07 (docs/experiments.md)
  min_gap: 2
  max_gap: 12
  radius: 15.0               # px around the position the poses and depth predict
  ratio: 0.9
  max_epipolar_px: 1.5       # Sampson distance
  max_reproj_px: 4.0
  min_overlap: 30            # keypoints with depth predicted in view, else the pair is skipped

global_ba:                   # at the end: all live keyframes and tracks, with the pose graph's closures (gtsam)
  enabled: true
  iterations: 15
  held: 2                    # live keyframes held at their pose-graph poses (gauge and monocular scale) ...
  held_at: 0.0               # ... from this far into the run (fraction of the keyframes; 0: the first; kitti_sift.yaml 0.4)
  min_shared: 20             # keyframe pairs with this many common tracks drop their pose-graph edge
  max_keyframes: 400         # longer runs keep the pose-graph result
  after_merge: false         # --reference: keep the merged pose-graph result (the adjustment undid the merge's bend
                             #   and made synthetic night worse; slam.pipeline, docs/experiments.md)
  refine_focal: false        # also estimate the focal length (self-calibration; on in kitti.yaml and kitti_sift.yaml)
  focal_passes: 1            # with refine_focal: track the sequence again with the refined focal length, this many runs in all

rotation_factors:            # final adjustment: relative rotations of consecutive keyframes from the essential matrix
  enabled: false             #   of all their matches (slam.rotation_factors); on in kitti_sift.yaml, with global_ba.held_at 0.4
  from_pass: 2               # with global_ba.focal_passes: the first pass that gets them (they need the refined focal length)
  sigma_deg: 0.02
  ratio: 0.8
  ransac_px: 0.5
  min_inliers: 30

backend:
  robust: cauchy
  robust_param: 1.0
  prior_sigmas: [0.05, 0.05, 0.05, 0.5, 0.5, 0.5]      # PoseNet / motion-model links (rad, m)
  reference_prior_sigmas: [0.5, 0.5, 0.5, 5.0, 5.0, 5.0]  # soft anchor of the first keyframe with --reference
  rescale_non_keyframes: false  # frames keep their place between their keyframe and the next when the final solve
                             #   changes that distance (on in kitti_sift.yaml: lower RPE on KITTI 07 with SIFT)
  loop_sigma_scale: 2.0      # closures: sigmas of a tracking edge with the same inliers, times this
  session_merge: true        # --reference: solve the run alone, then bring it over by a Sim(3) fitted to its closures (slam.merge)
  merge_min_spread: 0.1      # ... the scale is fitted only if the closures spread over this fraction of the run (RMS)
  merge_robust_param: 3.0    # ... closures' kernel width there (a right 6-dof closure is ~2.4 sigma off)
  merge_live_sigma_scale: 4.0  # ... the live run's edges loosened this much (night: their errors against the truth far exceed their sigmas)

place:
  enabled: true
  exclude_recent: 15         # keyframes this close in id are neighbours, not a loop
  top_k: 5                   # candidates verified per query
  min_score: 0.5
  min_inliers: 25            # PnP inliers of a closure ...
  min_inlier_ratio: 0.3      # ... and inliers over matches (random matches reach a few %)
  ratio: 1.0                 # mutual nearest neighbours only: day/night descriptors rarely pass Lowe's test
  guided: 4                  # --reference: also verify the reference keyframes up to this many past the last match ...
  guided_window: 10          # ... while that match is at most this many live keyframes old (0 / 0: retrieval only)
  guided_min_inliers: 60     # those need this many inliers and this ratio: set just above what night/day
  guided_min_inlier_ratio: 0.18  #   pairs of different places reached (docs/experiments.md)
  max_error_px: 6.0          # PnP inlier threshold at working size: 3 px of the 96x320 map the place descriptors come from

mapping:
  voxel: 0.1
  trunc: null                # null: 4 voxels
  max_depth: 30.0

validity:                    # when a run's result is not a trajectory (slam.run metrics.json "valid")
  min_tracked_fraction: 0.25 # fewer frames tracked by geometry than this (the rest predicted by PoseNet or the
                             #   motion model, or lost): "valid": false and exit status 3, outputs still written.
                             #   Garbage input (all-black frames) tracks none; a weak model on a hard run may
                             #   track well under half and still be a result worth scoring
