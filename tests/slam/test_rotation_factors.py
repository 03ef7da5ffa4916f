"""Two-view rotation factors: the rotation on a synthetic two-view scene, the factors' form, and that
the final adjustment keeps them where shared tracks would drop a pose-graph edge."""
import cv2
import numpy as np
import pytest

from slam.config import load_config
from slam.optim.global_ba import GlobalBAConfig, adjust_all
from slam.optim.local_ba import LocalBAConfig
from slam.optim.rotation_factors import FREE_TRANSLATION_SIGMA, RotationFactorConfig, rotation_factors, two_view_rotation
from slam.pipeline import pass_config
from slam.types import FrameFeatures, Keyframe

from test_global_ba import _chain, _drifted_keyframes  # same folder: pytest puts it on sys.path
from test_local_ba import applied, K as K_SMALL, _pose_err, _rot

K = np.array([[700.0, 0, 610], [0, 700.0, 185], [0, 0, 1]])
HW = (370, 1220)


def _view(T, X, desc, noise_px, rng):
    """Keyframe features of the points ``X`` seen from ``T_world_cam``: projected with cv2 (not the
    project's code), shuffled, the descriptor of a point the same in every view."""
    R = T[:3, :3].T
    p, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], -R @ T[:3, 3], K, None)
    p = p.reshape(-1, 2) + rng.normal(0, noise_px, (len(X), 2))
    z = (X - T[:3, 3]) @ T[:3, :3][:, 2]
    idx = rng.permutation(np.flatnonzero((z > 0) & (p[:, 0] > 0) & (p[:, 0] < HW[1]) & (p[:, 1] > 0) & (p[:, 1] < HW[0])))
    return FrameFeatures(p[idx].astype(np.float32), desc[idx])


def _two_views(yaw_deg=4.0, n=400, noise_px=0.0, seed=0):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-15, 15, n), rng.uniform(-3, 3, n), rng.uniform(5, 60, n)]
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    Ta, Tb = np.eye(4), np.eye(4)
    Tb[:3, :3] = _rot([0.1, 1, 0.05], yaw_deg)
    Tb[:3, 3] = [0.15, -0.02, 1.0]
    kfs = [Keyframe(kf_id=i, frame_index=i, session="s", T_world_cam=T.copy(), feats=_view(T, X, desc, noise_px, rng),
                    image=np.zeros(HW + (3,), np.uint8), K=K.copy()) for i, T in enumerate((Ta, Tb))]
    return kfs, Ta, Tb


@pytest.mark.parametrize("noise_px,tol_deg", [(0.0, 1e-3), (0.3, 0.05)])
def test_two_view_rotation_on_a_synthetic_scene(noise_px, tol_deg):
    cv2.setRNGSeed(0)
    (a, b), Ta, Tb = _two_views(noise_px=noise_px)
    R, inliers = two_view_rotation(a, b, K, RotationFactorConfig())
    assert inliers > 200  # of the ~280 points both views see
    truth = np.linalg.inv(Ta) @ Tb
    dR = truth[:3, :3].T @ R
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < tol_deg


def test_rotation_factors_measure_only_the_rotation():
    cv2.setRNGSeed(0)
    kfs, Ta, Tb = _two_views()
    kfs[1].T_world_cam = Tb.copy()
    kfs[1].T_world_cam[:3, 3] *= 1.7  # the current translation is kept, whatever its scale
    cfg = RotationFactorConfig(sigma_deg=0.05)
    (f,) = rotation_factors(kfs, K, cfg)
    kind, i, j, T, noise = f
    assert (kind, i, j) == ("rotation", 0, 1)
    np.testing.assert_allclose(T[:3, 3], 1.7 * Tb[:3, 3], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], Tb[:3, :3], atol=1e-4)
    np.testing.assert_allclose(noise.sigmas(), np.r_[np.full(3, np.radians(0.05)), np.full(3, FREE_TRANSLATION_SIGMA)])
    # too few matches: no factor
    assert rotation_factors(kfs, K, RotationFactorConfig(min_inliers=10_000)) == []
    # a keyframe of another descriptor kind: no factor
    kfs[1].feats = FrameFeatures(kfs[1].feats.keypoints, np.zeros((len(kfs[1].feats), 32), np.uint8), kind="binary")
    assert rotation_factors(kfs, K, cfg) == []


def test_adjust_all_keeps_rotation_factors_between_keyframes_that_share_tracks():
    """A rotation factor 1 degree off the truth, ten times tighter than the tracks can resist: the pair's
    relative rotation follows it (an odometry edge between the same keyframes would be dropped)."""
    poses, X = _chain(n=8)
    kfs = _drifted_keyframes(poses, X, drift=1.0, noise_px=0.0)
    T = np.linalg.inv(poses[4]) @ poses[5]
    T[:3, :3] = T[:3, :3] @ _rot([0, 1, 0], 1.0)
    tight = RotationFactorConfig(sigma_deg=1e-4)
    import gtsam
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, np.radians(tight.sigma_deg)), np.full(3, FREE_TRANSLATION_SIGMA)])
    stats = applied(adjust_all(kfs, K_SMALL, [("rotation", 4, 5, T, noise)], {}, GlobalBAConfig(iterations=30), LocalBAConfig()), kfs)
    assert stats["edges"] == 1
    got = np.linalg.inv(kfs[4].T_world_cam) @ kfs[5].T_world_cam
    assert _pose_err(got, T)[0] < 0.01
    assert _pose_err(np.linalg.inv(poses[4]) @ poses[5], T)[0] == pytest.approx(1.0, abs=1e-6)


def test_pass_config_turns_the_factors_on_from_their_pass():
    cfg = load_config(None, ["rotation_factors.enabled=true", "rotation_factors.from_pass=2"])
    assert pass_config(cfg, 1)["rotation_factors"]["enabled"] is False
    assert pass_config(cfg, 2) is cfg and pass_config(cfg, 3) is cfg
    assert cfg["rotation_factors"]["enabled"] is True  # the caller's config is left alone
    off = load_config(None)
    assert pass_config(off, 1) is off and off["rotation_factors"]["enabled"] is False
