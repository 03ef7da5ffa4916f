"""The inference API and `python -m defeat.predict` on real KITTI frames."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from defeat.checkpoint import CheckpointError, load_checkpoint, make_checkpoint, save_atomic
from defeat.config import validate
from defeat.model import DeFeatModel
from defeat.predict import DEPTH_PNG_SCALE, DeFeatPredictor, main

CFG = validate({"data": {"size": [64, 192]},
                "model": {"width": 16, "feat_width": 8, "feat_dims": 8}})


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = DeFeatModel(CFG)
    path = tmp_path_factory.mktemp("ck") / "model.pt"
    save_atomic(make_checkpoint(CFG, 7, model.state_dict()), path)
    return path


def test_outputs_shapes_and_ranges(checkpoint):
    pred = DeFeatPredictor.from_checkpoint(checkpoint, device="cpu")
    assert pred.input_size == (64, 192) and pred.has_features and pred.feat_dims == 8
    imgs = torch.rand(3, 3, 100, 300)  # any input size: resized to the network's
    depth, feats = pred.depth_and_features(imgs)
    assert depth.shape == (3, 1, 64, 192) and feats.shape == (3, 8, 64, 192)
    assert depth.min() >= 0.1 - 1e-6 and depth.max() <= 100 + 1e-3
    assert torch.allclose(feats.norm(dim=1), torch.ones(3, 64, 192), atol=1e-5)
    T = pred.relative_pose(imgs[:2], imgs[1:])
    assert T.shape == (2, 4, 4) and T.dtype == np.float64
    assert np.allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-5)
    assert np.allclose(T[:, 3], [0, 0, 0, 1])


def test_depth_and_descriptors_at_points_agree_with_the_dense_outputs(checkpoint):
    """``depth`` is depth_and_features' depth; ``descriptors_at`` is its map sampled at the points (in the
    frame of the images given, here twice the network's size)."""
    pred = DeFeatPredictor.from_checkpoint(checkpoint, device="cpu")
    imgs = torch.rand(2, 3, 128, 384, generator=torch.Generator().manual_seed(3))
    depth, feats = pred.depth_and_features(imgs)
    assert torch.equal(pred.depth(imgs), depth)
    pts = [np.random.default_rng(i).random((50, 2)).astype(np.float32) * [384, 128] for i in range(2)]
    got = pred.descriptors_at(imgs, pts)
    for g, f, p in zip(got, feats, pts):
        assert g.dtype == np.float32 and g.shape == (50, 8)
        grid = torch.from_numpy(np.stack([(2 * p[:, 0] + 1) / 384 - 1, (2 * p[:, 1] + 1) / 128 - 1], -1))
        ref = torch.nn.functional.grid_sample(f[None], grid.view(1, 1, -1, 2).float(), align_corners=False,
                                              padding_mode="border")[0, :, 0].T
        np.testing.assert_allclose(g, torch.nn.functional.normalize(ref, dim=1).numpy(), atol=1e-5)


def test_predictor_matches_model_directly(checkpoint):
    pred = DeFeatPredictor.from_checkpoint(checkpoint, device="cpu")
    x = torch.rand(1, 3, 64, 192)
    with torch.no_grad():
        disp = pred.model.nets["disp"](x)[0]
    a, b = 1 / 0.1 - 1 / 100, 1 / 100  # eq. 1
    depth, _ = pred.depth_and_features(x)
    assert torch.allclose(depth, 1 / (a * disp + b), rtol=1e-5)


def test_channels_last_inference_equals_the_float64_nchw_networks(checkpoint):
    pred = DeFeatPredictor.from_checkpoint(checkpoint, device="cpu")
    ref = DeFeatModel(CFG).double().eval()          # the same weights, default layout, float64
    ref.load_state_dict(load_checkpoint(checkpoint, map_location="cpu")["model"])
    x = torch.rand(2, 3, 64, 192)
    depth, feats = pred.depth_and_features(x)
    assert depth.is_contiguous() and feats.is_contiguous()
    with torch.no_grad():
        disp = ref.nets["disp"](x.double())[0]
        want = ref.nets["feat"](x.double())
    a, b = 1 / 0.1 - 1 / 100, 1 / 100
    assert torch.allclose(depth.double(), 1 / (a * disp + b), rtol=1e-4)
    assert torch.allclose(feats.double(), want, atol=1e-4)


def test_input_size_override(checkpoint):
    """Depth and descriptors at a chosen size equal the networks run on that input; PoseNet keeps
    the trained size, so its prior does not change."""
    pred = DeFeatPredictor.from_checkpoint(checkpoint, device="cpu")
    imgs = torch.rand(2, 3, 128, 384)
    T_before = pred.relative_pose(imgs[:1], imgs[1:])
    pred.set_input_size((128, 384))
    assert pred.input_size == (128, 384) and pred.trained_size == (64, 192)
    depth, feats = pred.depth_and_features(imgs)
    assert depth.shape == (2, 1, 128, 384) and feats.shape == (2, 8, 128, 384)
    with torch.no_grad():
        ref = pred.model.nets["feat"](imgs)
    assert torch.allclose(feats, ref, atol=1e-6)
    assert np.allclose(pred.relative_pose(imgs[:1], imgs[1:]), T_before, atol=1e-6)
    pred.set_input_size(None)
    assert pred.depth_and_features(imgs)[0].shape == (2, 1, 64, 192)
    for bad in [(100, 384), (128, 0)]:
        with pytest.raises(ValueError, match="multiples of 32"):
            pred.set_input_size(bad)


class Evil:
    """Any class: unpickling it would mean running arbitrary code paths."""


def test_checkpoint_refuses_pickled_objects(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "defeat-slam-checkpoint/1", "payload": Evil()}, path)
    with pytest.raises(CheckpointError, match="not a loadable checkpoint"):
        load_checkpoint(path)
    (tmp_path / "trunc.pt").write_bytes(path.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="trunc.pt"):
        load_checkpoint(tmp_path / "trunc.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_cli_writes_three_outputs(checkpoint, tmp_path, data_root):
    src = data_root / "kitti_odometry" / "sequences" / "07" / "image_0"
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for name in ("000000.png", "000001.png", "000002.png"):
        (imgs / name).symlink_to(src / name)
    out = tmp_path / "out"
    assert main(["--checkpoint", str(checkpoint), "--images", str(imgs), "--out", str(out), "--device", "cpu"]) == 0
    for sub in ("depth_color", "depth16", "features"):
        assert sorted(p.name for p in (out / sub).iterdir()) == ["000000.png", "000001.png", "000002.png"]
    d16 = cv2.imread(str(out / "depth16" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert d16.dtype == np.uint16 and d16.shape == (64, 192)
    pred = DeFeatPredictor.from_checkpoint(checkpoint, device="cpu")
    img = cv2.resize(cv2.imread(str(src / "000001.png")), (192, 64), interpolation=cv2.INTER_AREA)
    depth, _ = pred.depth_and_features(torch.from_numpy(img[None].astype(np.float32) / 255).permute(0, 3, 1, 2))
    assert np.abs(d16 / DEPTH_PNG_SCALE - depth[0, 0].numpy()).max() <= 0.5 / DEPTH_PNG_SCALE + 1e-4
    colour = cv2.imread(str(out / "features" / "000000.png"))
    assert colour.shape == (64, 192, 3) and colour.std() > 0
    meta = json.loads((out / "predict.json").read_text())
    assert meta["depth16_scale"] == DEPTH_PNG_SCALE and meta["images"] == 3


def test_cli_missing_images_folder(checkpoint, tmp_path, capsys):
    assert main(["--checkpoint", str(checkpoint), "--images", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "image folder not found" in capsys.readouterr().err


def test_export_drops_optimizer_and_loads_safely(tmp_path):
    from defeat.export import main as export_main
    torch.manual_seed(0)
    model = DeFeatModel(CFG)
    opt = torch.optim.Adam(model.parameters())
    model(torch.rand(1, 3, 3, 64, 192), torch.eye(3)[None] * 50)["loss"].backward()
    opt.step()
    run = tmp_path / "run"
    save_atomic(make_checkpoint(CFG, 3, model.state_dict(), opt.state_dict()), run / "checkpoints" / "last.pt")
    assert export_main(["--run", str(run), "--out", str(tmp_path / "small.pt")]) == 0
    small = torch.load(tmp_path / "small.pt", weights_only=True)
    assert small["optimizer"] is None and small["step"] == 3
    pred = DeFeatPredictor.from_checkpoint(tmp_path / "small.pt", device="cpu")
    for k, v in model.state_dict().items():
        assert torch.equal(pred.model.state_dict()[k], v)
    assert export_main(["--run", str(tmp_path / "none"), "--out", str(tmp_path / "x.pt")]) == 2
