"""The back end: the keyframe pose graph (``pose_graph.py``, iSAM2 and batch), a run's graph with its loop and
cross-session closures (``run_graph.py``), place recognition and verification (``place.py``), the session merge
by Sim(3) (``merge.py``) and the end of a run (``final_solve.py``)."""
