"""The shipped checkpoints: weights-only loadable, and demo_xdomain.pt differs from demo.pt in FeatNet only."""
from __future__ import annotations

from pathlib import Path

import torch

from slam.frontend.build import default_checkpoint

ASSETS = Path(__file__).resolve().parents[2] / "defeat" / "assets"


def _load(name):
    return torch.load(ASSETS / name, map_location="cpu", weights_only=True)


def test_cross_domain_model_is_the_demo_model_with_a_fine_tuned_featnet():
    base, xd = _load("demo.pt"), _load("demo_xdomain.pt")
    assert xd["config"]["model"] == base["config"]["model"]
    assert xd["config"]["train"]["objective"] == "cross_domain" and xd["config"]["cross_domain"]["weight"] > 0
    assert set(xd["model"]) == set(base["model"])
    for k, v in base["model"].items():
        if not k.startswith("nets.feat."):
            assert torch.equal(v, xd["model"][k]), k
    assert any(not torch.equal(v, xd["model"][k]) for k, v in base["model"].items() if k.startswith("nets.feat."))


def test_the_default_checkpoint_is_the_cross_domain_model():
    assert default_checkpoint() == ASSETS / "demo_xdomain.pt"
