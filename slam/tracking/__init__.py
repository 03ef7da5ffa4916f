"""Frame-to-keyframe tracking, one module per responsibility:

- :mod:`.estimate` (``PoseEstimator``): match a frame to a keyframe; PnP against the essential matrix; the rotation gate;
- :mod:`.depth`: keypoint depths of monocular keyframes (triangulation conditioned on parallax, densification);
- :mod:`.initialise`: monocular initialisation, the first baseline;
- :mod:`.store` (``KeyframeStore``): the one owner of the session's keyframes and landmark ids;
- :mod:`.tracker` (``Tracker``): the per-frame state machine: priors, loss and new segments, the keyframe
  policy, local bundle adjustment, the edges for the back end.
"""
from .tracker import Tracker

__all__ = ["Tracker"]
