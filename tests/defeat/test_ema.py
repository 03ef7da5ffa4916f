"""The weight average against its closed form in float64, and its refusals."""
from __future__ import annotations

import pytest
import torch

from defeat.checkpoint import CheckpointError
from defeat.ema import WeightAverage


def _net() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))


def test_average_equals_its_closed_form():
    """avg_n = d^n w_0 + sum_i (1 - d) d^(n - i) w_i, summed in float64, for weights and BatchNorm statistics;
    the integer counter follows the live network."""
    net, d = _net(), 0.9
    avg = WeightAverage(net, d)
    history = [{k: v.double().clone() for k, v in net.state_dict().items()}]
    for _ in range(7):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        net.train()(torch.randn(2, 3, 8, 8))        # moves the running statistics and counts a batch
        avg.update(net)
        history.append({k: v.double().clone() for k, v in net.state_dict().items()})
    n = len(history) - 1
    got = avg.state_dict()
    for k, v in net.state_dict().items():
        if not v.is_floating_point():
            assert torch.equal(got[k], v), k
            continue
        want = d ** n * history[0][k] + sum((1 - d) * d ** (n - i) * history[i][k] for i in range(1, n + 1))
        assert got[k].dtype == torch.float32
        torch.testing.assert_close(got[k].double(), want, rtol=1e-5, atol=1e-6)


def test_saved_average_is_a_copy_and_loads_back():
    net = _net()
    avg = WeightAverage(net, 0.5)
    saved = avg.state_dict()
    with torch.no_grad():
        next(net.parameters()).add_(1.0)
    avg.update(net)
    assert not torch.equal(saved["0.weight"], avg.state["0.weight"])   # saving did not alias the live average
    other = WeightAverage(_net(), 0.5)
    other.load(avg.state_dict(), "ck.pt")
    assert all(torch.equal(other.state[k], v) for k, v in avg.state.items())


def test_refuses_a_foreign_average_and_a_bad_decay():
    avg = WeightAverage(_net(), 0.9)
    with pytest.raises(CheckpointError, match="does not fit"):
        avg.load({"0.weight": torch.zeros(4, 3, 3, 3)}, "ck.pt")
    state = avg.state_dict()
    state["0.weight"] = torch.zeros(2, 3, 3, 3)
    with pytest.raises(CheckpointError, match="shape"):
        avg.load(state, "ck.pt")
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="decay"):
            WeightAverage(_net(), bad)
