"""defeat.diagnose: its scores agree with eval's reference, the warp curves find the true motion,
and the CLI writes the record (tiny random checkpoint, tiny rendered world)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from defeat import diagnose as dg
from defeat.checkpoint import make_checkpoint, save_atomic
from defeat.config import validate
from defeat.data.sequence import scale_intrinsics
from defeat.data.synthetic import generate, read_synthetic
from defeat.model import DeFeatModel
from eval.feature_diagnostics import positional_share as eval_share
from eval.feature_diagnostics import true_match_counts as eval_counts
from eval.features import correspondences_from_depth

SIZE = (64, 192)
CFG = validate({"data": {"size": list(SIZE)},
                "model": {"width": 16, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1]}})


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return read_synthetic(generate(tmp_path_factory.mktemp("world") / "day", 5, "day", seed=0, size=SIZE))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    return save_atomic(make_checkpoint(CFG, 0, DeFeatModel(CFG).state_dict()), path)


def _pair(world, t: int = 1):
    depth = [torch.from_numpy(world.depth(i)) for i in (t, t + 1)]
    T = np.linalg.inv(world.poses[t + 1]) @ world.poses[t]
    return depth, torch.from_numpy(world.K), torch.from_numpy(T)


def test_positional_share_agrees_with_eval():
    rng = np.random.default_rng(0)
    for desc in (rng.normal(size=(5, 4, 6, 9)), rng.normal(size=(3, 2, 6, 9)) + 3 * rng.normal(size=(1, 2, 6, 9))):
        assert dg.positional_share(desc) == pytest.approx(eval_share(desc), rel=1e-10)


def test_true_match_counts_agree_with_eval():
    rng = np.random.default_rng(1)
    f_a, f_b = rng.normal(size=(2, 6, 20, 30)).astype(np.float32)
    src = rng.uniform([0, 0], [29, 19], size=(300, 2))
    dst = np.clip(src + rng.normal(scale=8.0, size=(300, 2)), [0, 0], [29, 19])
    got = dg.true_match_counts(*(torch.from_numpy(x) for x in (f_a, f_b, src, dst)))
    assert got == eval_counts(f_a, f_b, src, dst) and got[1] > 100


def test_gt_matches_agree_with_eval(world):
    (d_a, d_b), K, T = _pair(world)
    src, dst = dg.gt_matches(d_a, d_b, K, T)
    ref_src, ref_dst = correspondences_from_depth(d_a.numpy(), K.numpy(), T.numpy(), d_b.numpy())
    assert len(src) > 0.5 * SIZE[0] * SIZE[1]  # most pixels match, so the occlusion check keeps a real choice
    np.testing.assert_array_equal(src.numpy(), ref_src)  # both float64, row-major pixel order
    np.testing.assert_allclose(dst.numpy(), ref_dst, atol=1e-9)
    # the occlusion check bites: without frame t+1's depth more points survive
    assert len(correspondences_from_depth(d_a.numpy(), K.numpy(), T.numpy())[0]) > len(src)


def test_warp_curves_find_the_true_motion(world):
    (d_a, _), K, T = _pair(world)
    imgs = [torch.from_numpy(world.image(i)).permute(2, 0, 1).contiguous() for i in (1, 2)]
    scales = dg.WARP_SCALES
    photo, n = dg.warp_errors(imgs[0], imgs[1], d_a, K, T, scales, 0.85)
    assert n > 0.3 * SIZE[0] * SIZE[1]
    assert scales[int(photo.argmin())] == 1.0  # RGB: the ground-truth motion explains the images best
    # A positional code (the same map in both frames) is explained best by no translation at all.
    v, u = torch.meshgrid(torch.arange(SIZE[0]) / 20.0, torch.arange(SIZE[1]) / 20.0, indexing="ij")
    code = torch.stack([u.sin(), u.cos(), v.sin(), v.cos()]).float()
    feat, _ = dg.warp_errors(code, code, d_a, K, T, scales, 0.85)
    assert scales[int(feat.argmin())] == 0.0


def test_cli_writes_the_record(world, checkpoint, tmp_path, capsys):
    out = tmp_path / "diag.json"
    assert dg.main(["--checkpoint", str(checkpoint), "--sequence", str(world.root), "--frames", "2",
                    "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["frames"] == [0, 3] and r["pairs"] == 2 and r["size"] == list(SIZE)
    assert 0.0 <= r["positional_share"] <= 1.0 and 0.0 <= r["true_match_rate"] <= 1.0
    assert 0.0 < r["descriptor_spread"] <= 1.0
    assert r["true_match_points"] > 0 and r["warp_pixels"] > 0
    assert len(r["feat_warp_curve"]) == len(r["photo_warp_curve"]) == len(r["warp_scales"]) == 8
    assert r["feat_warp_argmin_scale"] == r["warp_scales"][int(np.argmin(r["feat_warp_curve"]))]
    assert r["photo_warp_argmin_scale"] == 1.0
    assert r["config"]["model"]["feat_dims"] == 8 and r["version"] and len(r["checkpoint_sha256"]) == 64
    assert -1.0 <= r["depth_spearman"] <= 1.0 and r["depth_abs_rel"] >= 0 and -1.0 <= r["pose_translation_cos"] <= 1.0
    printed = capsys.readouterr().out
    assert "positional share" in printed and "spread" in printed
    # --size rescales the frames and K with them
    assert dg.main(["--checkpoint", str(checkpoint), "--sequence", str(world.root), "--frames", "2",
                    "--size", "32x96", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["size"] == [32, 96] and np.allclose(r["K"], scale_intrinsics(world.K, SIZE, (32, 96)))


def test_cli_errors_name_the_path(world, checkpoint, data_root, tmp_path, capsys):
    missing, out = tmp_path / "none.pt", str(tmp_path / "x.json")
    assert dg.main(["--checkpoint", str(missing), "--sequence", str(world.root), "--out", out]) == 2
    assert str(missing) in capsys.readouterr().err
    nowhere = tmp_path / "no_such_sequence"
    assert dg.main(["--checkpoint", str(checkpoint), "--sequence", str(nowhere), "--out", out]) == 2
    assert str(nowhere) in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
    kitti = data_root / "kitti_odometry" / "sequences" / "07"  # poses, but no depth
    assert dg.main(["--checkpoint", str(checkpoint), "--sequence", str(kitti), "--out", out]) == 2
    assert "no ground-truth depth" in capsys.readouterr().err


def test_rank_correlation_agrees_with_scipy():
    from scipy.stats import spearmanr

    from defeat.diagnose import depth_scores, rank_correlation

    g = np.random.default_rng(0)
    a = g.normal(size=500)
    b = a + g.normal(scale=0.7, size=500)
    assert rank_correlation(a, b) == pytest.approx(spearmanr(a, b).correlation, abs=1e-12)
    gt = g.uniform(2, 90, size=(12, 20))
    rho, rel = depth_scores(0.01 * gt, gt)  # the true depth at another scale: perfect after median scaling
    assert rho == pytest.approx(1.0) and rel == pytest.approx(0.0, abs=1e-12)
    rho, _ = depth_scores(1.0 / gt, gt)
    assert rho == pytest.approx(-1.0)
    # a flat prediction carries no order, whatever order its pixels are read in (rows: near to far)
    rows = np.repeat(np.linspace(80, 3, 12)[:, None], 20, axis=1)
    assert depth_scores(np.full_like(rows, 0.1), rows)[0] == 0.0
    ties = np.array([1.0, 2.0, 2.0, 3.0, 3.0, 3.0])
    assert rank_correlation(ties, ties[::-1]) == pytest.approx(spearmanr(ties, ties[::-1]).correlation, abs=1e-12)


def test_depth_scores_clip_like_the_bench():
    """abs_rel clips the median-scaled prediction to the evaluated range, as eval.depth does (float64 by hand)."""
    from defeat.diagnose import depth_scores

    gt = np.array([[5.0, 10.0, 20.0], [40.0, 60.0, 0.0]])   # 0: no depth (sky), left out
    pred = np.array([[0.5, 1.0, 2.0], [4.0, 600.0, np.inf]])  # one far outlier, one non-finite sky pixel
    p = pred.ravel()[:5] * np.median(gt.ravel()[:5]) / np.median(pred.ravel()[:5])
    want = np.mean(np.abs(np.minimum(p, 80.0) - gt.ravel()[:5]) / gt.ravel()[:5])
    assert depth_scores(pred, gt)[1] == pytest.approx(want, rel=1e-12)


def test_depth_by_range_against_a_pixel_loop():
    """Band sums against a loop over pixels in float64 (its own median scaling and clipping), and the bands
    together give the frame's abs_rel."""
    from defeat.diagnose import DEPTH_BANDS, _by_range, depth_range_sums, depth_scores

    g = np.random.default_rng(3)
    gt = g.uniform(0.5, 95.0, size=(9, 13))
    gt[0, :4] = 0.0                                           # no depth: left out
    pred = gt * g.lognormal(0.0, 0.4, size=gt.shape) * 0.02
    pred[1, 1] = np.nan                                       # non-finite: left out
    n, rel = depth_range_sums(pred, gt)
    keep = [(float(a), float(b)) for a, b in zip(gt.ravel(), pred.ravel()) if 1e-3 < a < 80.0 and np.isfinite(b)]
    scale = np.median([a for a, _ in keep]) / np.median([b for _, b in keep])
    want_n, want_rel = np.zeros(len(DEPTH_BANDS) - 1), np.zeros(len(DEPTH_BANDS) - 1)
    for a, b in keep:
        q = min(max(b * scale, 1e-3), 80.0)
        i = max(j for j in range(len(DEPTH_BANDS) - 1) if DEPTH_BANDS[j] <= a)
        want_n[i] += 1
        want_rel[i] += abs(q - a) / a
    np.testing.assert_array_equal(n, want_n)
    np.testing.assert_allclose(rel, want_rel, rtol=1e-12)
    assert rel.sum() / n.sum() == pytest.approx(depth_scores(pred, gt)[1], rel=1e-12)
    out = _by_range([pred, pred], [gt, gt])
    assert out["share"] == pytest.approx((want_n / want_n.sum()).tolist())
    assert out["abs_rel"] == pytest.approx((want_rel / want_n).tolist())


def test_no_feat_checkpoint_scores_depth_and_pose(world, checkpoint, tmp_path, capsys):
    """The ablation has no FeatNet: depth and pose only, the same figures as the full model's networks give."""
    cfg = validate({**CFG, "model": {**CFG["model"], "use_features": False}})
    full = torch.load(checkpoint, weights_only=True)
    nofeat = save_atomic(make_checkpoint(cfg, 0, {k: v for k, v in full["model"].items() if not k.startswith("nets.feat.")}),
                         tmp_path / "nofeat.pt")
    outs = {}
    for name, ck in (("full", checkpoint), ("nofeat", nofeat)):
        outs[name] = tmp_path / f"{name}.json"
        assert dg.main(["--checkpoint", str(ck), "--sequence", str(world.root), "--frames", "2",
                        "--out", str(outs[name])]) == 0
    a, b = (json.loads(outs[k].read_text()) for k in ("full", "nofeat"))
    assert b["features"] is False and "positional_share" not in b and "no FeatNet" in capsys.readouterr().out
    for k in ("depth_spearman", "depth_abs_rel", "pose_translation_cos"):
        assert b[k] == pytest.approx(a[k], rel=1e-6), k   # the same DispNet and PoseNet weights
