"""The teacher's pose in the objective: its rotation and direction at PoseNet's length, and PoseNet's pull."""
from __future__ import annotations

import math

import pytest
import torch

from defeat.geometry import pose_vec_to_mat
from defeat.losses.objective import LossConfig, defeat_objective, teacher_pose
from test_defeat_objective import _poses, _random_batch


def _rigid(B: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return pose_vec_to_mat(0.1 * torch.randn(B, 3, generator=g, dtype=dtype), torch.randn(B, 3, generator=g, dtype=dtype))


def test_teacher_pose_keeps_the_teachers_rotation_and_direction_and_posenets_length():
    teach, own = _rigid(3, 0), _rigid(3, 1)
    teach[2] = float("nan")
    T, ok = teacher_pose(teach, own)
    assert ok.tolist() == [True, True, False]
    for b in range(2):
        assert torch.allclose(T[b, :3, :3], teach[b, :3, :3], atol=1e-12)
        t, tt, to = T[b, :3, 3], teach[b, :3, 3], own[b, :3, 3]
        assert t.norm().item() == pytest.approx(to.norm().item(), rel=1e-12)
        assert (t @ tt / (t.norm() * tt.norm())).item() == pytest.approx(1.0, abs=1e-12)
        assert torch.equal(T[b, 3], own.new_tensor([0.0, 0.0, 0.0, 1.0]))
    assert torch.equal(T[2], own[2])  # no teacher: PoseNet's own pose


def test_teacher_pose_gradient_reaches_posenets_translation_only():
    teach = _rigid(2, 2)
    teach[1] = float("nan")

    def f(aa, tr):
        return teacher_pose(teach, pose_vec_to_mat(aa, tr))[0]

    g = torch.Generator().manual_seed(3)
    aa = (0.1 * torch.randn(2, 3, generator=g, dtype=torch.float64)).requires_grad_()
    tr = torch.randn(2, 3, generator=g, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(f, (aa, tr))
    out = f(aa, tr)
    out[0].sum().backward()
    assert aa.grad[0].abs().max() == 0  # with a teacher the rotation is the teacher's
    # the length's gradient: d|t|/dt = t / |t|, through the sum of the direction's entries
    d = teach[0, :3, 3] / teach[0, :3, 3].norm()
    assert torch.allclose(tr.grad[0], d.sum() * tr.detach()[0] / tr.detach()[0].norm(), atol=1e-10)


def test_objective_without_a_teacher_pose_is_the_plain_objective():
    images, disps, aa, tr, K, feats = _random_batch()
    cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0)
    plain = defeat_objective(images, disps, _poses(aa, tr), K, feats, cfg, torch.Generator().manual_seed(0))
    none = {k: torch.full((2, 4, 4), math.nan) for k in (-1, 1)}
    taught = defeat_objective(images, disps, _poses(aa, tr), K, feats, cfg, torch.Generator().manual_seed(0),
                              teacher=none)
    for k in plain:
        assert torch.equal(plain[k], taught[k]), k
    assert taught["pose_teacher"] == 0 and taught["teacher_frac"] == 0


def test_objective_warps_with_the_teacher_and_pulls_posenet_towards_it():
    images, disps, aa, tr, K, feats = _random_batch()
    poses = _poses(aa, tr)
    same = {k: torch.cat([p[:, :3].detach(), p[:, 3:].detach()], 1).clone() for k, p in poses.items()}
    for k in same:  # the same rotation and direction, another length: the teacher agrees with PoseNet
        same[k][:, :3, 3] *= 3.0
    cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0, pose_teacher="essential", pose_teacher_weight=1.0)
    plain = defeat_objective(images, disps, poses, K, feats, cfg, torch.Generator().manual_seed(0))
    agree = defeat_objective(images, disps, poses, K, feats, cfg, torch.Generator().manual_seed(0), teacher=same)
    assert agree["photo"].item() == pytest.approx(plain["photo"].item(), rel=1e-5)
    assert agree["pose_teacher"].item() < 1e-6 and agree["teacher_frac"] == 1
    other = {k: pose_vec_to_mat(torch.tensor([[0.0, 0.05, 0.0]] * 2), torch.tensor([[0.3, 0.0, 1.0]] * 2))
             for k in (-1, 1)}
    moved = defeat_objective(images, disps, poses, K, feats, cfg, torch.Generator().manual_seed(0), teacher=other)
    assert moved["pose_teacher"] > 0.05 and moved["photo"] != plain["photo"]
    assert moved["loss"].item() == pytest.approx(
        (plain["loss"] - plain["photo"] - plain["feat_warp"] * cfg.feat_warp_weight - cfg.contrastive_weight
         * plain["contrastive"] + moved["photo"] + moved["feat_warp"] * cfg.feat_warp_weight
         + cfg.contrastive_weight * moved["contrastive"] + moved["pose_teacher"]).item(), rel=1e-5)
    moved["pose_teacher"].backward()
    assert aa.grad.abs().sum() > 0 and all(d.grad is None for d in disps)  # the pull trains the pose alone


def test_the_pull_leaves_posenets_translation_length_alone():
    images, disps, aa, tr, K, feats = _random_batch()
    cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0, pose_teacher="essential", pose_teacher_weight=1.0)
    other = {k: pose_vec_to_mat(torch.tensor([[0.0, 0.05, 0.0]] * 2), torch.tensor([[0.3, 0.0, 1.0]] * 2))
             for k in (-1, 1)}
    out = defeat_objective(images, disps, _poses(aa, tr), K, feats, cfg, torch.Generator().manual_seed(0), teacher=other)
    out["pose_teacher"].backward()
    # the gradient on each translation is orthogonal to it: the length is not pulled (towards no motion)
    along = (tr.grad * tr.detach()).sum(dim=1) / tr.detach().norm(dim=1)
    assert along.abs().max() < 1e-5 * tr.grad.norm() and tr.grad.norm() > 0
