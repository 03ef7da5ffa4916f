import numpy as np
import torch

from defeat.data.sequence import Sequence, scale_intrinsics
from defeat.data.triplets import TripletSet, batch_indices, camera_light, color_jitter, step_generator


def _seq(tmp_path, n=7, hw=(64, 96)):
    frames = [np.full((*hw, 3), i / 10, np.float32) for i in range(n)]
    paths = [tmp_path / f"{i}.png" for i in range(n)]
    K = np.array([[50.0, 0, 47.5], [0, 50.0, 31.5], [0, 0, 1]])
    return Sequence("toy", tmp_path, paths, K, hw, np.arange(n) * 0.1,
                    image_loader=lambda p: frames[paths.index(p)])


def test_triplets_order_and_intrinsics(tmp_path):
    seq = _seq(tmp_path)
    ts = TripletSet([seq], (32, 48), frame_gap=1)
    assert len(ts) == 5
    b = ts.batch([0, 4])
    assert b["images"].shape == (2, 3, 3, 32, 48)
    # Sample 0 is target frame 1: its neighbours are frames 0 and 2.
    assert torch.allclose(b["images"][0, :, 0, 0, 0], torch.tensor([0.0, 0.1, 0.2]))
    K = scale_intrinsics(seq.K, (64, 96), (32, 48))
    assert np.allclose(b["K"][0].numpy(), K)
    # Pixel-edge convention: the centre of the image stays the centre.
    assert np.isclose(K[0, 2], 23.5) and np.isclose(K[1, 2], 15.5)


def test_flip_moves_principal_point(tmp_path):
    ts = TripletSet([_seq(tmp_path)], (32, 48))
    b = ts.batch([0], flip=torch.tensor([True]))
    assert torch.isclose(b["K"][0, 0, 2], torch.tensor(47 - 23.5))


def test_camera_light_is_the_runs_median_light_over_its_median_floored_at_one():
    """Against a per-pixel loop in float64 (lower median over the frames, then the image's median, floor 1)."""
    g = torch.Generator().manual_seed(0)
    N, h, w = 5, 6, 9
    frames = torch.rand(N, 3, h, w, generator=g)
    frames[:, :, 4:] += 0.5                        # the lit road ahead: brighter low in every frame
    got = camera_light(frames, sigma=0).numpy()
    grey = frames.double().mean(dim=1).numpy()
    med = np.empty((h, w))
    for y in range(h):
        for x in range(w):
            med[y, x] = sorted(grey[:, y, x])[(N - 1) // 2]
    want = np.maximum(med / np.median(med), 1.0)
    assert got.shape == (1, h, w)
    np.testing.assert_allclose(got[0], want, rtol=1e-5)
    assert got[0, 4:].min() >= 1.0 and got[0, 4:].mean() > got[0, :4].mean()
    # blurred: still >= 1, no texture of one frame copied in, and the same for a frame order reversed
    blurred = camera_light(frames)
    assert blurred.min() >= 1.0 and torch.allclose(blurred, camera_light(frames.flip(0)))


def test_light_only_for_night_runs_and_flipped_with_the_frames(tmp_path):
    day, night = _seq(tmp_path), _seq(tmp_path)
    frames = [np.full((64, 96, 3), 0.1, np.float32) for _ in range(7)]
    for f in frames:
        f[40:, 60:] = 0.8                          # a light low and to the right, in every frame
    night.image_loader = lambda p: frames[night.image_paths.index(p)]
    night.condition = "night"
    ts = TripletSet([day, night], (32, 48), light=True)
    assert "light" not in TripletSet([day], (32, 48)).batch([0])
    b = ts.batch([0, 5, 5], flip=torch.tensor([False, False, True]))
    assert b["light"].shape == (3, 1, 32, 48)
    assert torch.equal(b["light"][0], torch.ones(1, 32, 48))          # a day run: no light of its own
    lit = b["light"][1, 0]
    assert lit[28, 44] > 1.5 and lit[4, 4] == 1.0
    assert torch.equal(b["light"][2], b["light"][1].flip(-1))         # mirrored with its frames


def test_batch_indices_are_epochs_of_permutations():
    n, B = 10, 4
    drawn = sum((batch_indices(n, B, s, seed=3) for s in range(5)), [])  # 20 = two epochs
    assert sorted(drawn[:10]) == list(range(10)) and sorted(drawn[10:]) == list(range(10))
    assert batch_indices(n, B, 2, 3) == batch_indices(n, B, 2, 3)
    assert batch_indices(n, B, 0, 3) != batch_indices(n, B, 0, 4)


def test_jitter_is_seeded_and_shared_across_frames():
    x = torch.rand(2, 3, 3, 8, 8)
    a = color_jitter(x, 0.3, step_generator(0, 5, 2))
    b = color_jitter(x, 0.3, step_generator(0, 5, 2))
    assert torch.equal(a, b) and a.min() >= 0 and a.max() <= 1
    # A constant image stays constant in each frame (one brightness for the triplet).
    const = torch.full((1, 3, 3, 4, 4), 0.5)
    out = color_jitter(const, 0.3, step_generator(0, 1, 2))
    assert torch.allclose(out[0, 0], out[0, 1]) and torch.allclose(out[0, 1], out[0, 2])
