# The shipped self-supervised DeFeat-Net (defeat/assets/defeat.pt): three synthetic towns (seeds 2-4) by day
# and by night; the evaluation town (synthetic_*_holdout, seed 7) and the demo town (seed 0) are never
# trained on, and nothing reads the renderer's depth or poses. Sized for 2 CPU cores (96x320, quarter-width
# encoders). From scratch:
#   python -m defeat.train --config configs/train/defeat.yaml --out runs/defeat
# Continuing the committed run state (see docs/training.md):
#   python -m defeat.train_state unpack --state train_state/defeat.pt --run runs/defeat
#   python -m defeat.train --config configs/train/defeat.yaml --out runs/defeat --resume
seed: 0
data:
  sequences: [synthetic_day_town2, synthetic_night_town2, synthetic_day_town3, synthetic_night_town3,
              synthetic_day_town4, synthetic_night_town4]
  size: [96, 320]
  frame_gap: 1
  # Day frames first: from scratch, depth and pose bootstrap each other, and with night frames mixed in
  # from the start that bootstrap barely moves (docs/experiments.md).
  warmup_sequences: [synthetic_day_town2, synthetic_day_town3, synthetic_day_town4]
  warmup_steps: 2000
  # From step 9200 of the committed run: the losses of the night towns compare frames divided by the light that
  # moves with the camera (each run's per-pixel median brightness). The lit road ahead stays put in the image, and
  # without this the photometric loss matched it with no motion, i.e. at infinite depth (docs/experiments.md,
  # "The light that moves with the camera").
  camera_light: true
model:
  num_layers: 18
  width: 16
  feat_width: 16
  feat_dims: 16
  feat_blocks: [1, 4, 1, 1]
  # A full-resolution branch on the contrast-normalised image: without it the descriptors stayed smooth and
  # largely positional, and a point was not told from its neighbour a few pixels on (docs/experiments.md,
  # "A local branch for FeatNet"). The committed run grew it at step 5000 (defeat.train_state grow).
  feat_local: true
  # FeatNet's fusing 3x3 convolution on its 1/4-resolution input, before the upsampling: that input holds nothing
  # finer than 1/4, and at 1/2 the convolution was over half of FeatNet's arithmetic (docs/experiments.md,
  # "FeatNet's fusion at 1/4").
  feat_fuse_at: quarter
  # From step 10211 of the committed run (defeat.train_state grow): PoseNet's output is the average of its reading
  # of the pair and of the mirrored pair's, mirrored back. Its yaw had become the same for a sideways shift either
  # way (it saw that the image moved, not which way), and the turns got a rotation of the wrong sign; this cancels
  # such a reading and keeps the forward motion (docs/experiments.md, "a PoseNet odd under mirroring").
  pose_symmetry: mirror
loss:
  max_positives: 4000
  # The official code's normalisation of the feature terms (added inside its 4-scale loop, then divided by 4).
  feat_warp_weight: 0.25
  contrastive_weight: 0.25
  # Features must describe appearance before their warp error may steer depth and pose.
  feat_warp_warmup: 1500
  # L_F steers depth and pose; the descriptors are left to the contrastive terms (through L_F they drift
  # towards smooth, positional codes; docs/experiments.md, "first ablation reading"). Not the official code's.
  feat_warp_trains_features: false
  # ... and the pose only, not depth (steps 3667-6400 and from 8800 of the committed run). Through L_F's depth
  # gradient, descriptors that are still largely a code of position pull DispNet away from what the photometric
  # loss finds; with the relit views below the descriptors' positional share rose and the night depth got
  # steadily worse on two towns the run never sees, and stopped getting worse with this off (docs/experiments.md,
  # "Night relit per material"; from 6400 to 8800 it was on, the paper's objective).
  feat_warp_trains_depth: false
  # Eight times the video terms' weight: at equal weight the descriptors drift back towards pixel position as
  # the one-frame positives train them (docs/experiments.md, "known-warp weight").
  known_warp_weight: 2.0
  # Three brakes on the drift back to a code of position once the local branch has grown (docs/experiments.md,
  # "Why the descriptors drift back"): the warped view mirrors the frame at its edges instead of a black
  # margin, which the context path learned to code position against; its blur and noise at 0.4 of the night
  # style's (whose shot noise is several times the rendered night's; the pull of noisy positives shrinks the
  # branch); positives already within 0.1 of their match pull no further.
  known_warp_fill: reflection
  known_warp_degrade: 0.4
  positive_margin: 0.1
  # From step 8000 of the committed run: half the darkened views relight each colour cluster of the frame on
  # its own and turn small dark ones into light sources (lit windows). A global tone curve keeps the brightness
  # order of materials, and night does not; across day and night the descriptors gained more from this than from
  # any other change, within a condition they lost a little (docs/experiments.md, "Night relit per material").
  known_warp_materials: 0.5
  # Per positive, 15 more negatives in another frame of the batch near the anchor's own pixel: the images of a
  # batch are different places, and a descriptor that codes where a pixel lies in the frame (or in a road scene's
  # usual layout) matches there. Without them the positional share rose again from the first steps even with the
  # local branch (docs/experiments.md, "Negatives in another image"). Not the official code's.
  other_image_negatives: 15
  # From step 17485 of the committed run: the photometric loss and the contrastive positives warp with the rotation
  # and direction of the essential matrix of the two frames' SIFT matches (defeat.pose_teacher; images only), at
  # PoseNet's length, and PoseNet is pulled towards them. PoseNet under-turned on every turn and its direction
  # was off; DispNet trained on such poses stayed far from what it reached on right ones (docs/experiments.md,
  # "A teacher for PoseNet").
  pose_teacher: essential
  pose_teacher_weight: 0.5
  compile: true             # fuses Psi's and the contrastive hinge's elementwise chains (eager without a compiler)
train:
  batch_size: 4
  lr: 2.0e-4
  lr_decay_steps: 30000
  lr_decay: 0.1
  max_steps: 40000
  ckpt_every: 200
  log_every: 10
  # From step 15687 of the committed run: the exported model is the moving average of the weights over about
  # the last 1000 steps. At this learning rate the depth of successive checkpoints swings by a few hundredths
  # on the towns the run never sees (docs/experiments.md, "the early learning-rate step").
  ema_decay: 0.999
