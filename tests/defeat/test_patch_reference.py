"""defeat.patch_reference: patches against a loop, the streamed share against the batch one, and the
reference's scores on a rendered pair (a descriptor of appearance beats the same pixel)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from defeat import diagnose as dg
from defeat.data.synthetic import generate, read_synthetic
from defeat.patch_reference import patch_descriptors, streamed_positional_share


def test_patch_descriptors_against_a_loop():
    x = torch.rand(1, 3, 6, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    got = patch_descriptors(x, radius=1)[0].numpy()
    g = np.pad(x[0].mean(0).numpy(), 1, mode="edge")
    for v in range(6):
        for u in range(7):
            p = g[v:v + 3, u:u + 3].reshape(-1)
            p = p - p.mean()
            assert np.allclose(got[:, v, u], p / np.linalg.norm(p), atol=1e-12)
    assert not patch_descriptors(torch.full((1, 3, 5, 5), 0.4), radius=1).any()   # flat: the zero vector


def test_streamed_share_equals_the_batch_share():
    rng = np.random.default_rng(0)
    for desc in (rng.normal(size=(5, 4, 6, 9)), rng.normal(size=(3, 2, 6, 9)) + 3 * rng.normal(size=(1, 2, 6, 9))):
        got = streamed_positional_share(torch.from_numpy(f) for f in desc)
        assert got == pytest.approx(dg.positional_share(desc), rel=1e-10)
    with pytest.raises(ValueError, match="N >= 2"):
        streamed_positional_share([torch.zeros(2, 3, 3)])


def test_patch_reference_on_a_rendered_pair(tmp_path):
    world = read_synthetic(generate(tmp_path / "day", 4, "day", seed=0, size=(64, 192)))
    ts, idx, pos = dg.frame_pairs(len(world), 2)
    images, depths = dg.load_frames(world, idx, (64, 192))
    K = torch.from_numpy(world.K)
    r = dg._patch_scores(images, ts, pos, dg.pair_matches(depths, K, world, ts, pos))
    feats = patch_descriptors(images)
    want = dg.match_scores(feats, depths, K, world, ts, pos)   # the same scores computed on all maps at once
    assert r["positional_share"] == pytest.approx(want["positional_share"], rel=1e-6)
    assert r["true_match_rate"] == pytest.approx(want["true_match_rate"], abs=1e-12)
    assert r["true_match_rate"] > 0.5   # appearance, not position
