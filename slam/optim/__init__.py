"""Bundle adjustment (gtsam): the sliding window at each keyframe (``local_ba.py``), the final adjustment of
a run (``global_ba.py``), the track linking before it (``track_linking.py``) and its two-view rotation
factors (``rotation_factors.py``)."""
