"""The DeFeat front end through the inference API (random-init networks: the plumbing, not accuracy)."""
import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from defeat.checkpoint import make_checkpoint
from defeat.config import DEFAULTS
from defeat.data.kitti_odometry import read_kitti_odometry
from defeat.predict import DeFeatPredictor
from slam.config import load_config
from slam.frontend.build import DeFeatSource, build_source
from slam.pipeline import run_sequence
from slam.run import main

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def _cfg(feat_dims=8):
    cfg = copy.deepcopy(DEFAULTS)
    cfg["data"]["size"] = [64, 192]
    cfg["model"].update(width=16, feat_width=8, feat_dims=feat_dims)
    return cfg


@pytest.fixture(scope="module")
def predictor():
    return DeFeatPredictor.from_config(_cfg(), seed=0)


def test_extract_samples_unit_descriptors_and_depth(predictor):
    rng = np.random.default_rng(0)
    imgs = [rng.random((64, 192, 3)).astype(np.float32) for _ in range(3)]
    src = DeFeatSource(predictor, {"method": "corners", "n": 200, "min_keypoints": 50})
    feats = src.extract(imgs)
    assert len(feats) == 3
    for f in feats:
        assert f.descriptors.shape == (len(f), predictor.feat_dims) and len(f) >= 50
        assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-4)
        assert f.depth.shape == (64, 192) and np.isfinite(f.kp_depth).all() and f.dense is None
    # FeatNet's head at the keypoints only gives what the dense map gives there
    dense_path = DeFeatSource(predictor, {"method": "corners", "n": 200, "min_keypoints": 50},
                              point_descriptors=False).extract(imgs)
    for f, g in zip(feats, dense_path):
        assert g.dense.shape[0] == 8
        np.testing.assert_array_equal(f.keypoints, g.keypoints)
        np.testing.assert_allclose(f.descriptors, g.descriptors, atol=1e-5)
        np.testing.assert_allclose(f.depth, g.depth, rtol=1e-6)
    P = src.prior((imgs[0] * 255).astype(np.uint8), imgs)
    assert P.shape == (3, 4, 4) and np.allclose(P[:, 3], [0, 0, 0, 1])
    # saliency detector works on the same dense map
    src2 = DeFeatSource(predictor, {"method": "saliency", "n": 100})
    assert len(src2.extract(imgs[:1])[0]) > 10


def test_pipeline_runs_on_kitti_with_defeat(predictor):
    seq = read_kitti_odometry(DATA / "kitti_odometry", "07")
    cfg = load_config(None, ["frontend.chunk=4", "frontend.keypoints.n=300"])
    src = build_source("defeat", cfg["frontend"], predictor)
    res = run_sequence(seq, cfg, src, predictor, max_frames=5, progress=False)
    assert res.poses.shape == (5, 4, 4) and np.isfinite(res.poses).all()
    assert res.working_size == (64, 192) and len(res.keyframes) >= 1
    assert all(kf.feats.depth is not None for kf in res.keyframes)


def test_checkpoint_of_another_config_is_rejected(tmp_path, capsys):
    model_b = DeFeatPredictor.from_config(_cfg(feat_dims=16), seed=0).model
    path = tmp_path / "mismatch.pt"
    torch.save(make_checkpoint(_cfg(feat_dims=8), 0, model_b.state_dict()), path)
    rc = main(["--sequence", "kitti_07", "--data-root", str(DATA), "--frontend", "defeat", "--checkpoint", str(path),
               "--quiet", "--max-frames", "2"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "mismatch.pt" in err and "Traceback" not in err


def test_config_values_are_type_checked():
    """A mistyped override names its key instead of failing deep inside the tracker."""
    # YAML 1.1 reads 1e9 as text; a number key takes it as the number meant (as defeat's configs do)
    assert load_config(None, ["tracker.radius=1e9"])["tracker"]["radius"] == 1e9
    with pytest.raises(ValueError, match=r"tracker.radius.*must be a number.*'wide'"):
        load_config(None, ["tracker.radius=wide"])
    with pytest.raises(ValueError, match=r"keyframe.max_frames.*must be an integer"):
        load_config(None, ["keyframe.max_frames=2.5"])
    with pytest.raises(ValueError, match=r"local_ba.enabled.*true/false"):
        load_config(None, ["local_ba.enabled=1"])
    with pytest.raises(ValueError, match=r"frontend.kind.*one of 'defeat'"):
        load_config(None, ["frontend.kind=surf"])
    cfg = load_config(None, ["tracker.radius=30", "mapping.trunc=0.3", "global_ba.enabled=false"])
    assert cfg["tracker"]["radius"] == 30.0 and isinstance(cfg["tracker"]["radius"], float)
    assert cfg["mapping"]["trunc"] == 0.3 and cfg["global_ba"]["enabled"] is False
    from slam.geometry_est import RANSAC_MAX_TRIALS
    assert load_config()["tracker"]["ransac_max_trials"] == RANSAC_MAX_TRIALS


def test_extract_at_twice_the_network_size(predictor):
    """Keypoints on a 2x image take depth and descriptors from the network's maps in the image's frame:
    the same values as sampling maps upsampled to the image (bilinear, pixel centres)."""
    import torch.nn.functional as F

    from slam.frontend.keypoints import sample_descriptors

    rng = np.random.default_rng(1)
    img = rng.random((128, 384, 3)).astype(np.float32)
    src = DeFeatSource(predictor, {"method": "corners", "n": 200, "min_keypoints": 50}, point_descriptors=False)
    f = src.extract([img])[0]
    assert f.depth.shape == (128, 384) and f.dense.shape[1:] == (64, 192)
    at_points = DeFeatSource(predictor, {"method": "corners", "n": 200, "min_keypoints": 50}).extract([img])[0]
    np.testing.assert_allclose(at_points.descriptors, f.descriptors, atol=1e-5)
    kp = f.keypoints
    assert (kp[:, 0] >= 0).all() and (kp[:, 0] <= 383).all() and (kp[:, 1] <= 127).all()
    # float64 bilinear on the coarse map at x = (u + 0.5) * w / W - 0.5, clamped at the border
    d = f.dense.astype(np.float64)
    x = np.clip((kp[:, 0] + 0.5) * 192 / 384 - 0.5, 0, 191)
    y = np.clip((kp[:, 1] + 0.5) * 64 / 128 - 0.5, 0, 63)
    x0, y0 = np.minimum(np.floor(x).astype(int), 190), np.minimum(np.floor(y).astype(int), 62)
    ax, ay = x - x0, y - y0
    ref = (d[:, y0, x0] * (1 - ax) * (1 - ay) + d[:, y0, x0 + 1] * ax * (1 - ay)
           + d[:, y0 + 1, x0] * (1 - ax) * ay + d[:, y0 + 1, x0 + 1] * ax * ay).T
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(f.descriptors, ref, atol=1e-5)
    # at integer pixels that equals sampling the map upsampled to the image
    up = F.interpolate(torch.from_numpy(f.dense)[None], size=(128, 384), mode="bilinear", align_corners=False)[0]
    ki = np.round(kp)
    np.testing.assert_allclose(sample_descriptors(f.dense, ki, size=(128, 384)), sample_descriptors(up.numpy(), ki),
                               atol=1e-5)
    depth_net, _ = predictor.depth_and_features(torch.from_numpy(img).permute(2, 0, 1)[None])
    up_d = F.interpolate(depth_net, size=(128, 384), mode="bilinear", align_corners=False)[0, 0].numpy()
    np.testing.assert_allclose(f.depth, up_d, rtol=1e-5)
    sal = DeFeatSource(predictor, {"method": "saliency", "n": 100}).extract([img])[0]
    assert sal.keypoints[:, 0].max() > 192  # saliency peaks mapped to image pixels


def test_net_size_runs_the_networks_at_that_size(tmp_path):
    """``frontend.net_size``: the checkpoint's DispNet/FeatNet run at the chosen size, which becomes the
    working size; the dense maps then have the image's resolution."""
    from slam.frontend.build import load_predictor
    from slam.pipeline import working_size

    torch.manual_seed(0)
    path = tmp_path / "small.pt"
    torch.save(make_checkpoint(_cfg(), 0, DeFeatPredictor.from_config(_cfg(), seed=0).model.state_dict()), path)
    cfg = load_config(None, ["frontend.net_size=[128, 384]"])
    pred = load_predictor(path, "cpu", cfg["frontend"]["net_size"])
    seq = read_kitti_odometry(DATA / "kitti_odometry", "07")
    assert working_size(seq, cfg, pred) == (128, 384) and pred.trained_size == (64, 192)
    img = np.random.default_rng(0).random((128, 384, 3), np.float32)
    f = DeFeatSource(pred, {"method": "corners", "n": 100}, point_descriptors=False).extract([img])[0]
    assert f.dense.shape == (8, 128, 384) and f.depth.shape == (128, 384)
    assert load_predictor(path, "cpu").input_size == (64, 192)
    # frontend.depth_size "trained": DispNet at the trained size, its depth upsampled to the working size
    cfg = load_config(None, ["frontend.net_size=[128, 384]", "frontend.depth_size=trained"])
    pred_t = load_predictor(path, "cpu", cfg["frontend"]["net_size"], cfg["frontend"]["depth_size"])
    assert pred_t.input_size == (128, 384) and pred_t.depth_size == (64, 192)
    g = DeFeatSource(pred_t, {"method": "corners", "n": 100}).extract([img])[0]
    x = torch.from_numpy(img).permute(2, 0, 1)[None]
    small = load_predictor(path, "cpu").depth(x)
    assert small.shape == (1, 1, 64, 192)
    up = torch.nn.functional.interpolate(small, size=(128, 384), mode="bilinear", align_corners=False)[0, 0]
    np.testing.assert_allclose(g.depth, up.numpy(), rtol=1e-5)
    at_net = DeFeatSource(pred, {"method": "corners", "n": 100}).extract([img])[0]
    np.testing.assert_allclose(g.descriptors, at_net.descriptors, atol=1e-5)  # FeatNet still at the working size
    with pytest.raises(ValueError, match="depth_size"):
        load_config(None, ["frontend.depth_size=half"])


def test_place_descriptors_at_the_trained_size(tmp_path):
    """Tracking above the trained size: new keyframes get place descriptors and a global descriptor from
    FeatNet run at the trained size (equal to a predictor left at that size); at the trained size the
    tracking descriptors serve, and the global descriptor pools the dense map (computed for the keyframe when
    the tracking features were taken at the keypoints only)."""
    from slam.backend.place import dense_global_descriptor
    from slam.frontend.keypoints import sample_descriptors
    from slam.types import Keyframe

    base = DeFeatPredictor.from_config(_cfg(), seed=0)
    big = DeFeatPredictor(base.cfg, copy.deepcopy(base.model), base.device)
    big.set_input_size((128, 384))
    img = (np.random.default_rng(2).random((128, 384, 3)) * 255).astype(np.uint8)
    src = DeFeatSource(big, {"method": "corners", "n": 150})
    f = src.extract([img.astype(np.float32) / 255])[0]
    kf = Keyframe(0, 0, "", np.eye(4), f, img, np.eye(3))
    src.describe_places([kf])
    x = torch.from_numpy(img.astype(np.float32) / 255).permute(2, 0, 1)[None]
    coarse = base.depth_and_features(x)[1][0].numpy()  # (8, 64, 192), the trained size
    np.testing.assert_allclose(kf.feats.place_desc, sample_descriptors(coarse, f.keypoints, size=(128, 384)), atol=1e-5)
    np.testing.assert_allclose(kf.feats.global_desc, dense_global_descriptor(coarse), atol=1e-5)
    assert not np.allclose(kf.feats.place_desc, f.descriptors, atol=1e-2)  # the fine map differs
    from slam.backend.place import keyframe_descriptor

    globals_ = []
    for at_points in (False, True):
        small = DeFeatSource(base, {"method": "corners", "n": 150}, point_descriptors=at_points)
        g = small.extract([img[::2, ::2].astype(np.float32) / 255])[0]
        kf2 = Keyframe(1, 1, "", np.eye(4), g, img[::2, ::2].copy(), np.eye(3))
        small.describe_places([kf2])
        assert kf2.feats.place_desc is None and (kf2.feats.global_desc is not None) == at_points
        np.testing.assert_array_equal(kf2.feats.place_descriptors, g.descriptors)
        globals_.append(keyframe_descriptor(kf2))
    np.testing.assert_allclose(globals_[1], globals_[0], atol=1e-5)
