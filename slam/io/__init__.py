"""What a run leaves on disk besides trajectories: saved sessions for relocalisation (``session.py``) and the
fused Open3D map (``mapping.py``), and the rerun recording of a run (``recording.py``; ``python -m slam.view``)."""
