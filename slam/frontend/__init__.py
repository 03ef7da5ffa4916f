"""Front ends: what a frame gives the tracker (keypoints, descriptors, depth, PoseNet priors).

``build.py`` (the DeFeat-Net front end and ``build_source``, the factory of all of them), ``classical.py``
(ORB / SIFT), ``xfeat_source.py`` (XFeat, the learned peer), ``keypoints.py`` (where dense descriptors are
sampled), ``matching.py`` (mutual nearest neighbours with the ratio test, guided), ``prefetch.py`` (network
inference one chunk ahead of tracking).
"""
