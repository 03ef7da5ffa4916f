# Named sequences for `open_sequence(name)` / `--sequence NAME`.
#
# data_root: where dataset folders live. Overridden by --data-root, then by the
# DEFEAT_DATA_ROOT environment variable; a relative path is taken from the current directory.
# Every `path` below is relative to the data root. Expected layout:
#   kitti_odometry/sequences/SS/{image_0|image_2,calib.txt,times.txt}, kitti_odometry/poses/SS.txt
#   kitti_raw/DATE/{calib_*.txt, DATE_drive_XXXX_sync/{image_02,velodyne_points,oxts}}
#   robotcar/RUN/{stereo/left, stereo.timestamps, gps/ins.csv, vo/vo.csv, lms_front}, robotcar/{models,extrinsics}
#   robotcar_seasons/{images/CONDITION/CAMERA, intrinsics, 3D-models}
# Synthetic sequences are rendered once into the cache (DEFEAT_CACHE, default ~/.cache/defeat-slam).
data_root: data

# Names matching `kitti_raw_DATE_drive_XXXX` or `kitti_raw:DATE/DRIVE` open a KITTI raw drive with these settings.
kitti_raw_defaults: {type: kitti_raw, path: kitti_raw, camera: 2}

sequences:
  synthetic_day:   {type: synthetic, condition: day,   seed: 0, frames: 300, size: [192, 640]}
  synthetic_night: {type: synthetic, condition: night, seed: 0, frames: 300, size: [192, 640]}
  # A second town (another seed: other streets, buildings, route): training data for the
  # cross-domain feature loss, so that the evaluation town's ground truth is never trained on.
  synthetic_day_town1:   {type: synthetic, condition: day,   seed: 1, frames: 300, size: [192, 640]}
  synthetic_night_town1: {type: synthetic, condition: night, seed: 1, frames: 300, size: [192, 640]}
  # Training towns of the self-supervised model (configs/train/defeat.yaml) ...
  synthetic_day_town2:   {type: synthetic, condition: day,   seed: 2, frames: 300, size: [192, 640]}
  synthetic_night_town2: {type: synthetic, condition: night, seed: 2, frames: 300, size: [192, 640]}
  synthetic_day_town3:   {type: synthetic, condition: day,   seed: 3, frames: 300, size: [192, 640]}
  synthetic_night_town3: {type: synthetic, condition: night, seed: 3, frames: 300, size: [192, 640]}
  synthetic_day_town4:   {type: synthetic, condition: day,   seed: 4, frames: 300, size: [192, 640]}
  synthetic_night_town4: {type: synthetic, condition: night, seed: 4, frames: 300, size: [192, 640]}
  synthetic_day_town5:   {type: synthetic, condition: day,   seed: 5, frames: 300, size: [192, 640]}
  synthetic_night_town5: {type: synthetic, condition: night, seed: 5, frames: 300, size: [192, 640]}
  # ... and the held-out town its depth and features are scored on (never trained or tuned on).
  synthetic_day_holdout:   {type: synthetic, condition: day,   seed: 7, frames: 300, size: [192, 640]}
  synthetic_night_holdout: {type: synthetic, condition: night, seed: 7, frames: 300, size: [192, 640]}

  # KITTI odometry 00-10 (ground-truth poses). cameras: the first camera folder present is used
  # (2 = left colour, 0 = left grey). The shared excerpt of 07 holds image_0 frames 0-159 only.
  kitti_00: {type: kitti_odometry, path: kitti_odometry, sequence: "00", cameras: [2, 0]}
  kitti_01: {type: kitti_odometry, path: kitti_odometry, sequence: "01", cameras: [2, 0]}
  kitti_02: {type: kitti_odometry, path: kitti_odometry, sequence: "02", cameras: [2, 0]}
  kitti_03: {type: kitti_odometry, path: kitti_odometry, sequence: "03", cameras: [2, 0]}
  kitti_04: {type: kitti_odometry, path: kitti_odometry, sequence: "04", cameras: [2, 0]}
  kitti_05: {type: kitti_odometry, path: kitti_odometry, sequence: "05", cameras: [2, 0]}
  kitti_06: {type: kitti_odometry, path: kitti_odometry, sequence: "06", cameras: [2, 0]}
  kitti_07: {type: kitti_odometry, path: kitti_odometry, sequence: "07", cameras: [2, 0]}
  kitti_08: {type: kitti_odometry, path: kitti_odometry, sequence: "08", cameras: [2, 0]}
  kitti_09: {type: kitti_odometry, path: kitti_odometry, sequence: "09", cameras: [2, 0]}
  kitti_10: {type: kitti_odometry, path: kitti_odometry, sequence: "10", cameras: [2, 0]}

  # Oxford RobotCar (the DeFeat-Net paper's runs): Bumblebee XB3 left camera, every 5th frame.
  robotcar_day:   {type: robotcar, path: robotcar/2015-08-27-10-06-57, camera: stereo/left, step: 5, condition: day}
  robotcar_night: {type: robotcar, path: robotcar/2014-12-16-18-44-24, camera: stereo/left, step: 5, condition: night}
  # The same runs for training (configs/train/robotcar_day_night.yaml): every 2nd frame (8 Hz, about KITTI's
  # 10 Hz spacing between the frames of a training triplet).
  robotcar_day_train:   {type: robotcar, path: robotcar/2015-08-27-10-06-57, camera: stereo/left, step: 2, condition: day}
  robotcar_night_train: {type: robotcar, path: robotcar/2014-12-16-18-44-24, camera: stereo/left, step: 2, condition: night}

  # RobotCar Seasons (reference + query conditions), rear camera.
  robotcar_seasons_overcast_reference: {type: robotcar_seasons, path: robotcar_seasons, condition: overcast-reference, camera: rear}
  robotcar_seasons_dawn:            {type: robotcar_seasons, path: robotcar_seasons, condition: dawn, camera: rear}
  robotcar_seasons_dusk:            {type: robotcar_seasons, path: robotcar_seasons, condition: dusk, camera: rear}
  robotcar_seasons_night:           {type: robotcar_seasons, path: robotcar_seasons, condition: night, camera: rear}
  robotcar_seasons_night_rain:      {type: robotcar_seasons, path: robotcar_seasons, condition: night-rain, camera: rear}
  robotcar_seasons_overcast_summer: {type: robotcar_seasons, path: robotcar_seasons, condition: overcast-summer, camera: rear}
  robotcar_seasons_overcast_winter: {type: robotcar_seasons, path: robotcar_seasons, condition: overcast-winter, camera: rear}
  robotcar_seasons_rain:            {type: robotcar_seasons, path: robotcar_seasons, condition: rain, camera: rear}
  robotcar_seasons_snow:            {type: robotcar_seasons, path: robotcar_seasons, condition: snow, camera: rear}
  robotcar_seasons_sun:             {type: robotcar_seasons, path: robotcar_seasons, condition: sun, camera: rear}
