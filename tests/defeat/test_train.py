"""Training runs end to end on a few real KITTI frames: logs, atomic checkpoints, exact resume, DDP."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch

from defeat.train import main

TINY = ["data.sequences=[kitti_07]", "data.size=[64,192]", "data.max_frames=8", "model.width=16",
        "model.feat_width=8", "model.feat_dims=8", "train.batch_size=2", "train.ckpt_every=2",
        "train.keep_checkpoints=5", "loss.max_positives=400"]


def _args(out, data_root, steps, *extra):
    sets = sum((["--set", s] for s in TINY + list(extra)), [])
    return ["--config", "configs/train/kitti07.yaml", "--out", str(out), "--data-root", str(data_root),
            "--max-steps", str(steps), "--device", "cpu", *sets]


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory, data_root):
    out = tmp_path_factory.mktemp("straight")
    assert main(_args(out, data_root, 4)) == 0
    return out


def test_logs_every_term_and_checkpoints_atomically(straight_run):
    rows = [json.loads(l) for l in (straight_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    for key in ("loss", "photo", "smooth", "feat_warp", "contrastive", "sec_per_step"):
        assert all(key in r and r[key] == r[key] for r in rows), key
    ck = _state(straight_run / "checkpoints" / "last.pt")
    assert ck["step"] == 4 and ck["config"]["model"]["width"] == 16
    assert {"model", "optimizer", "scheduler"} <= set(ck)
    assert not list((straight_run / "checkpoints").glob("*.tmp"))
    assert json.loads((straight_run / "run.json").read_text())["version"]


def test_killed_run_resumes_exactly(straight_run, tmp_path, data_root):
    out = tmp_path / "killed"
    assert main(_args(out, data_root, 3)) == 0
    # Emulate a kill after step 3 was logged but before its checkpoint landed.
    ck = out / "checkpoints"
    shutil.copy(ck / "step_0000002.pt", ck / "last.pt")
    assert main(_args(out, data_root, 4) + ["--resume"]) == 0
    a, b = _state(straight_run / "checkpoints" / "last.pt"), _state(ck / "last.pt")
    assert b["step"] == 4
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)
    steps = [json.loads(l)["step"] for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]  # the orphaned step-3 line was replaced, not duplicated


def test_resume_takes_the_configs_learning_rate_schedule(straight_run, tmp_path, data_root):
    """--set train.lr_decay_steps / lr_decay on --resume: the lr from the resumed step on is the new schedule's."""
    out = tmp_path / "decayed"
    shutil.copytree(straight_run, out)
    assert main(_args(out, data_root, 7, "train.lr_decay_steps=2", "train.lr_decay=0.5") + ["--resume"]) == 0
    ck = _state(out / "checkpoints" / "last.pt")
    lr0 = ck["config"]["train"]["lr"]
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    logged = {r["step"]: r["lr"] for r in rows if r["step"] > 4}
    assert logged == pytest.approx({5: lr0 * 0.25, 6: lr0 * 0.125, 7: lr0 * 0.125}, rel=1e-12)
    assert ck["optimizer"]["param_groups"][0]["lr"] == pytest.approx(lr0 * 0.125, rel=1e-12)


def test_incompatible_checkpoint_names_the_key(straight_run, tmp_path, data_root, capsys):
    out = tmp_path / "incompat"
    shutil.copytree(straight_run, out)
    assert main(_args(out, data_root, 6, "model.width=8") + ["--resume"]) == 2
    assert "model.width: 16 != 8" in capsys.readouterr().err


def test_bad_config_key_and_missing_data(tmp_path, data_root, capsys):
    assert main(_args(tmp_path / "a", data_root, 1, "train.lrr=1")) == 2
    assert "unknown config key 'train.lrr'" in capsys.readouterr().err
    assert main(_args(tmp_path / "b", tmp_path / "nowhere", 1)) == 2
    assert "nowhere" in capsys.readouterr().err


def test_no_feat_ablation_trains(tmp_path, data_root):
    out = tmp_path / "nofeat"
    assert main(_args(out, data_root, 1, "model.use_features=false")) == 0
    row = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    assert row["feat_warp"] == 0 and row["contrastive"] == 0
    assert not any(k.startswith("nets.feat.") for k in _state(out / "checkpoints" / "last.pt")["model"])


@pytest.fixture(scope="module")
def tiny_town(tmp_path_factory):
    """Day and night folders of one small synthetic town (aligned runs for the cross-domain term)."""
    from defeat.data.synthetic import generate

    root = tmp_path_factory.mktemp("town")
    return [str(generate(root / c, 6, c, seed=3, size=(64, 192))) for c in ("day", "night")]


def test_cross_domain_term_trains_from_an_initial_checkpoint(straight_run, tiny_town, tmp_path, data_root):
    runs = tiny_town
    out = tmp_path / "cross"
    init = straight_run / "checkpoints" / "last.pt"
    extra = ["cross_domain.weight=1.0", f"cross_domain.runs=[[{runs[0]}, {runs[1]}]]", "cross_domain.max_positives=200",
             f"train.init_from={init}", "train.lr=0.0"]
    assert main(_args(out, data_root, 2, *extra)) == 0
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(r["cross_domain"] > 0 and r["cross_domain"] == r["cross_domain"] for r in rows)
    assert json.loads((out / "run.json").read_text())["cross_domain_pairs"] > 0
    a, b = _state(init)["model"], _state(out / "checkpoints" / "last.pt")["model"]
    weights = [k for k in a if "running_" not in k and "num_batches" not in k]  # batch-norm statistics move
    assert len(weights) > 50
    for k in weights:  # lr 0: the run holds exactly the weights it started from
        assert torch.equal(a[k], b[k]), k
    assert main(_args(tmp_path / "bad", data_root, 1, "cross_domain.weight=1.0")) == 2  # no runs given


def test_cross_domain_objective_trains_featnet_alone(straight_run, tiny_town, tmp_path, data_root):
    runs = tiny_town
    out = tmp_path / "featnet"
    init = straight_run / "checkpoints" / "last.pt"
    extra = ["train.objective=cross_domain", "cross_domain.weight=1.0", f"cross_domain.runs=[[{runs[0]}, {runs[1]}]]",
             "cross_domain.max_positives=200", "cross_domain.within_gap=2", f"train.init_from={init}"]
    assert main(_args(out, data_root, 2, *extra)) == 0
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all("photo" not in r and r["cross_domain"] > 0 for r in rows)
    a, b = _state(init)["model"], _state(out / "checkpoints" / "last.pt")["model"]
    frozen = [k for k in a if k.startswith(("nets.disp.", "nets.pose."))]
    assert frozen and all(torch.equal(a[k], b[k]) for k in frozen)  # buffers included: never run
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("nets.feat."))
    assert main(_args(tmp_path / "bad", data_root, 1, "train.objective=cross_domain")) == 2  # no weight


def test_torchrun_two_cpu_processes(tmp_path, data_root):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29571",
           "-m", "defeat.train", *_args(out, data_root, 2)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _state(out / "checkpoints" / "last.pt")["step"] == 2
    assert json.loads((out / "run.json").read_text())["world_size"] == 2


def test_packed_state_travels_and_resumes(straight_run, tmp_path, data_root):
    """pack -> unpack into a fresh folder -> --resume continues the run, within bfloat16 of the moments."""
    from defeat.train_state import main as state_main

    mid = tmp_path / "mid"
    assert main(_args(mid, data_root, 2, "loss.known_warp_weight=0.25")) == 0
    packed = tmp_path / "state.pt"
    assert state_main(["pack", "--run", str(mid), "--out", str(packed)]) == 0
    ck = _state(packed)
    moments = [s["exp_avg"] for s in ck["optimizer"]["state"].values()]
    assert moments and all(m.dtype == torch.bfloat16 for m in moments)
    assert ck["model"].keys() == _state(mid / "checkpoints" / "last.pt")["model"].keys()
    assert "metrics.jsonl" in ck["extra"]["packed_files"]

    moved = tmp_path / "moved"
    assert state_main(["unpack", "--state", str(packed), "--run", str(moved)]) == 0
    assert (moved / "metrics.jsonl").read_text() == (mid / "metrics.jsonl").read_text()
    restored = _state(moved / "checkpoints" / "last.pt")
    for k, v in _state(mid / "checkpoints" / "last.pt")["model"].items():
        assert torch.equal(v, restored["model"][k]), k   # weights travel exactly
    sa, sb = _state(mid / "checkpoints" / "last.pt")["optimizer"]["state"], restored["optimizer"]["state"]
    for k in sa:
        for name in ("exp_avg", "exp_avg_sq"):
            x, y = sa[k][name], sb[k][name]
            assert y.dtype == torch.float32
            assert torch.allclose(x, y, rtol=2 ** -8, atol=0), (k, name)   # bfloat16 rounding, nothing more
        assert torch.equal(sa[k]["step"], sb[k]["step"])
    assert main(_args(moved, data_root, 4, "loss.known_warp_weight=0.25") + ["--resume"]) == 0
    assert main(_args(mid, data_root, 4, "loss.known_warp_weight=0.25") + ["--resume"]) == 0
    assert _state(moved / "checkpoints" / "last.pt")["step"] == 4
    ra = [json.loads(l) for l in (mid / "metrics.jsonl").read_text().splitlines()]
    rb = [json.loads(l) for l in (moved / "metrics.jsonl").read_text().splitlines()]
    assert ra[2]["loss"] == rb[2]["loss"]          # step 3 runs on the exact weights of step 2
    assert ra[3]["loss"] == pytest.approx(rb[3]["loss"], rel=5e-2)   # near, not equal: Adam amplifies rounding
    # Unpacking never rolls back a run folder that is further along.
    assert state_main(["unpack", "--state", str(packed), "--run", str(mid)]) == 0
    assert _state(mid / "checkpoints" / "last.pt")["step"] == 4
    rows = [json.loads(l) for l in (moved / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4] and all("known_warp" in r for r in rows)


def test_warm_up_draws_only_from_its_sequences(tiny_town, tmp_path):
    from defeat.config import ConfigError, validate
    from defeat.train import Trainer, build_data

    model = {"width": 8, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1], "use_features": False}
    cfg = validate({"data": {"sequences": tiny_town, "size": [64, 192], "warmup_sequences": [tiny_town[0]],
                             "warmup_steps": 3}, "model": model, "train": {"batch_size": 2}})
    data = build_data(cfg, None)
    trainer = Trainer(cfg, tmp_path, torch.device("cpu"), data)
    seq_of = [s for s, _ in data.index]
    assert all(seq_of[i] == 0 for step in range(3) for i in trainer.batch_ids(step))
    later = {seq_of[i] for step in range(3, 12) for i in trainer.batch_ids(step)}
    assert later == {0, 1}
    with pytest.raises(ConfigError, match="warmup_sequences"):
        validate({"data": {"sequences": tiny_town[:1], "warmup_sequences": ["elsewhere"], "warmup_steps": 3}})
    with pytest.raises(ConfigError, match="warmup_steps"):
        validate({"data": {"sequences": tiny_town, "warmup_steps": 3}})


def test_sigterm_saves_the_step_it_reached(tmp_path, data_root):
    """A stopped run (SIGTERM) finishes its step, checkpoints it and exits 0: no step is lost."""
    import signal
    import time

    out = tmp_path / "stopped"
    cmd = [sys.executable, "-m", "defeat.train", *_args(out, data_root, 500, "train.ckpt_every=1000")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    log = out / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and (not log.is_file() or len(log.read_text().splitlines()) < 2):
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 75, err[-2000:]  # stopped before max_steps: "resume me", not "done"
    steps = len(log.read_text().splitlines())
    assert 2 <= steps < 500 and "stopped by signal" in err
    assert _state(out / "checkpoints" / "last.pt")["step"] == steps


def test_packed_state_without_moments_restarts_adam(straight_run, tmp_path, data_root):
    """pack --moments none: the weights and schedule travel exactly in a smaller file; the resumed run's Adam
    starts its moments (and their bias correction) afresh."""
    from defeat.train_state import main as state_main

    small, full = tmp_path / "small.pt", tmp_path / "full.pt"
    assert state_main(["pack", "--run", str(straight_run), "--out", str(small), "--moments", "none"]) == 0
    assert state_main(["pack", "--run", str(straight_run), "--out", str(full)]) == 0
    assert small.stat().st_size < 0.7 * full.stat().st_size
    moved = tmp_path / "moved"
    assert state_main(["unpack", "--state", str(small), "--run", str(moved)]) == 0
    src, back = _state(straight_run / "checkpoints" / "last.pt"), _state(moved / "checkpoints" / "last.pt")
    assert back["optimizer"]["state"] == {} and back["step"] == src["step"] and back["scheduler"] == src["scheduler"]
    for k, v in src["model"].items():
        assert torch.equal(v, back["model"][k]), k
    steps = src["step"] + 1
    assert main(_args(moved, data_root, steps) + ["--resume"]) == 0
    after = _state(moved / "checkpoints" / "last.pt")
    assert after["step"] == steps
    assert {float(s["step"]) for s in after["optimizer"]["state"].values()} == {1.0}  # one step of a fresh Adam


def test_packed_state_with_float16_weights_resumes_in_float32(straight_run, tmp_path, data_root):
    """pack --weights float16: a smaller file; unpack gives float32 weights within float16 rounding of the run's
    (integer buffers exact), and the run resumes from them."""
    from defeat.train_state import main as state_main

    half, small = tmp_path / "half.pt", tmp_path / "small.pt"
    assert state_main(["pack", "--run", str(straight_run), "--out", str(half), "--moments", "none",
                       "--weights", "float16"]) == 0
    assert state_main(["pack", "--run", str(straight_run), "--out", str(small), "--moments", "none"]) == 0
    assert half.stat().st_size < 0.65 * small.stat().st_size
    moved = tmp_path / "moved16"
    assert state_main(["unpack", "--state", str(half), "--run", str(moved)]) == 0
    src, back = _state(straight_run / "checkpoints" / "last.pt"), _state(moved / "checkpoints" / "last.pt")
    assert "packed_weights" not in back["extra"]
    for k, v in src["model"].items():
        assert back["model"][k].dtype == v.dtype, k
        if v.is_floating_point():
            assert torch.equal(back["model"][k], v.half().float()), k
        else:
            assert torch.equal(back["model"][k], v), k
    assert main(_args(moved, data_root, src["step"] + 1) + ["--resume"]) == 0


def test_no_feat_ablation_branches_off_the_full_run(straight_run, tmp_path, data_root, capsys):
    """ablate: the full model's checkpoint without FeatNet resumes as the no-feat run; DispNet, PoseNet and
    their Adam moments carry over exactly; refused once the feature-warp loss has trained them."""
    from defeat.model import DeFeatModel
    from defeat.train_state import main as state_main

    full = tmp_path / "full"
    assert main(_args(full, data_root, 2, "loss.feat_warp_warmup=10")) == 0
    branch = tmp_path / "nofeat"
    src = full / "checkpoints" / "last.pt"
    assert state_main(["ablate", "--checkpoint", str(src), "--run", str(branch)]) == 0
    a, b = _state(src), _state(branch / "checkpoints" / "last.pt")
    assert b["config"]["model"]["use_features"] is False and b["step"] == 2
    assert not any(k.startswith("nets.feat.") for k in b["model"]) and any(k.startswith("nets.feat.") for k in a["model"])
    for k, v in b["model"].items():
        assert torch.equal(v, a["model"][k]), k
    names_a = [n for n, p in DeFeatModel(a["config"]).named_parameters()]
    names_b = [n for n, p in DeFeatModel(b["config"]).named_parameters()]
    for j, name in enumerate(names_b):  # each kept parameter has its own moments, under its new index
        i = names_a.index(name)
        assert torch.equal(b["optimizer"]["state"][j]["exp_avg_sq"], a["optimizer"]["state"][i]["exp_avg_sq"]), name
    assert main(_args(branch, data_root, 4, "loss.feat_warp_warmup=10", "model.use_features=false") + ["--resume"]) == 0
    rows = [json.loads(x) for x in (branch / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4] and rows[-1]["contrastive"] == 0.0
    # past the warm-up (kitti07.yaml: none) the branch would not be a clean ablation
    assert state_main(["ablate", "--checkpoint", str(straight_run / "checkpoints" / "last.pt"),
                       "--run", str(tmp_path / "late")]) == 2
    assert "feat_warp_warmup" in capsys.readouterr().err


def test_grow_adds_the_local_branch_and_keeps_everything_trained(straight_run, tmp_path, data_root):
    """grow: the grown run starts with every trained weight, moment and the step as they were, the new
    FeatNet branch at its initialisation, and resumes; a key that changes a shape is refused."""
    from defeat.model import DeFeatModel
    from defeat.train_state import main as state_main

    src = straight_run / "checkpoints" / "last.pt"
    branch = tmp_path / "grown"
    assert state_main(["grow", "--checkpoint", str(src), "--run", str(branch), "--set", "model.feat_local=true"]) == 0
    a, b = _state(src), _state(branch / "checkpoints" / "last.pt")
    assert b["config"]["model"]["feat_local"] is True and b["step"] == a["step"]
    added = [k for k in b["model"] if k not in a["model"]]
    assert added and all(k.startswith("nets.feat.local.") for k in added)
    grown_w = b["model"]["nets.feat.local.conv.weight"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    names_a = [n for n, _ in DeFeatModel(a["config"]).named_parameters()]
    names_b = [n for n, _ in DeFeatModel(b["config"]).named_parameters()]
    for j, name in enumerate(names_b):
        if name in names_a:
            assert torch.equal(b["optimizer"]["state"][j]["exp_avg"], a["optimizer"]["state"][names_a.index(name)]["exp_avg"])
        else:
            assert j not in b["optimizer"]["state"]
    assert main(_args(branch, data_root, 6, "model.feat_local=true") + ["--resume"]) == 0
    after = _state(branch / "checkpoints" / "last.pt")
    assert after["step"] == 6 and not torch.equal(after["model"]["nets.feat.local.conv.weight"], grown_w)
    assert state_main(["grow", "--checkpoint", str(src), "--run", str(tmp_path / "narrower"),
                       "--set", "model.feat_dims=4"]) == 2
    assert state_main(["grow", "--checkpoint", str(src), "--run", str(tmp_path / "deeper"),
                       "--set", "model.feat_width=16"]) == 2


def test_grow_to_a_new_pose_factor_keeps_what_posenet_predicts(straight_run, tmp_path, data_root):
    """grow --set model.pose_rot_scale: PoseNet's rotation and translation are the same (float64 reference:
    the old network's output), its rotation rows and their Adam moments rescaled by 1/r, r and r^2, every other
    weight unchanged, and the run resumes."""
    from defeat.model import DeFeatModel
    from defeat.train_state import main as state_main

    src = straight_run / "checkpoints" / "last.pt"
    branch = tmp_path / "rot"
    assert state_main(["grow", "--checkpoint", str(src), "--run", str(branch), "--set", "model.pose_rot_scale=0.1"]) == 0
    a, b = _state(src), _state(branch / "checkpoints" / "last.pt")
    r = 0.1 / a["config"]["model"]["pose_rot_scale"]
    names = [n for n, _ in DeFeatModel(a["config"]).named_parameters()]
    for part in ("weight", "bias"):
        k = "nets.pose.decoder.3." + part
        old, new = a["model"][k].double(), b["model"][k].double()
        assert torch.allclose(new[:3] * r, old[:3], rtol=1e-6) and torch.equal(new[3:], old[3:])
        j = names.index(k)
        for m, power in (("exp_avg", 1), ("exp_avg_sq", 2)):
            mo, mn = a["optimizer"]["state"][j][m].double(), b["optimizer"]["state"][j][m].double()
            assert torch.allclose(mn[:3], mo[:3] * r ** power, rtol=1e-6, atol=0) and torch.equal(mn[3:], mo[3:])
    for k, v in a["model"].items():
        if not k.startswith("nets.pose.decoder.3."):
            assert torch.equal(v, b["model"][k]), k
    nets = []
    for ck in (a, b):
        net = DeFeatModel(ck["config"]).double().eval()
        net.load_state_dict(ck["model"])
        nets.append(net.nets["pose"])
    x, y = torch.rand(2, 1, 3, 64, 64, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    with torch.no_grad():
        (ra, ta), (rb, tb) = nets[0](x, y), nets[1](x, y)
    assert torch.allclose(ra, rb, rtol=1e-6, atol=1e-12) and torch.allclose(ta, tb, rtol=1e-6, atol=1e-12)
    assert ra.abs().max() > 0
    assert main(_args(branch, data_root, 6, "model.pose_rot_scale=0.1") + ["--resume"]) == 0
    assert _state(branch / "checkpoints" / "last.pt")["step"] == 6


def test_grow_new_pose_rebuilds_posenet_and_keeps_the_rest(straight_run, tmp_path, data_root):
    """grow --new-pose --set model.pose_correlation=2: PoseNet at its initialisation (the run's seed) without Adam
    state, DispNet and FeatNet and their moments as trained; without --new-pose the new shapes are refused."""
    from defeat.model import DeFeatModel
    from defeat.train_state import main as state_main

    src = straight_run / "checkpoints" / "last.pt"
    key = "model.pose_correlation=2"
    assert state_main(["grow", "--checkpoint", str(src), "--run", str(tmp_path / "refused"), "--set", key]) == 2
    branch = tmp_path / "corr"
    assert state_main(["grow", "--checkpoint", str(src), "--run", str(branch), "--set", key, "--new-pose"]) == 0
    a, b = _state(src), _state(branch / "checkpoints" / "last.pt")
    assert b["config"]["model"]["pose_correlation"] == 2 and b["step"] == a["step"]
    torch.manual_seed(int(a["config"]["seed"]))
    fresh = DeFeatModel(b["config"]).state_dict()
    names_a = [n for n, _ in DeFeatModel(a["config"]).named_parameters()]
    for j, (name, _) in enumerate(DeFeatModel(b["config"]).named_parameters()):
        if name.startswith("nets.pose."):
            assert torch.equal(b["model"][name], fresh[name]) and j not in b["optimizer"]["state"], name
        else:
            assert torch.equal(b["model"][name], a["model"][name]), name
            i = names_a.index(name)
            assert torch.equal(b["optimizer"]["state"][j]["exp_avg"], a["optimizer"]["state"][i]["exp_avg"]), name
    assert any(k.startswith("nets.pose.encoder.fuse.") for k in b["model"])
    assert main(_args(branch, data_root, 6, key) + ["--resume"]) == 0
    assert _state(branch / "checkpoints" / "last.pt")["step"] == 6


def test_grow_widens_the_descriptor_keeping_its_trained_rows(straight_run, tmp_path, data_root):
    """grow --set model.feat_dims: the two last projections keep their trained rows (and moments, the new rows'
    moments zero), every other weight is unchanged, the unnormalised descriptor's old channels are exactly the
    trained ones, and the wider run resumes."""
    from defeat.model import DeFeatModel
    from defeat.train_state import main as state_main

    src = straight_run / "checkpoints" / "last.pt"
    branch = tmp_path / "wider"
    assert state_main(["grow", "--checkpoint", str(src), "--run", str(branch), "--set", "model.feat_local=true",
                       "--set", "model.feat_dims=12"]) == 0
    a, b = _state(src), _state(branch / "checkpoints" / "last.pt")
    assert b["config"]["model"]["feat_dims"] == 12
    w_old, w_new = a["model"]["nets.feat.feature_conv.weight"], b["model"]["nets.feat.feature_conv.weight"]
    assert w_new.shape[0] == 12 and torch.equal(w_new[:8], w_old) and w_new[8:].abs().sum() > 0
    for k, v in a["model"].items():
        if k != "nets.feat.feature_conv.weight":
            assert torch.equal(v, b["model"][k]), k
    names_a = [n for n, _ in DeFeatModel(a["config"]).named_parameters()]
    names_b = [n for n, _ in DeFeatModel(b["config"]).named_parameters()]
    j, i = names_b.index("nets.feat.feature_conv.weight"), names_a.index("nets.feat.feature_conv.weight")
    for m in ("exp_avg", "exp_avg_sq"):
        moment = b["optimizer"]["state"][j][m]
        assert torch.equal(moment[:8], a["optimizer"]["state"][i][m]) and not moment[8:].any()
    old_net, new_net = DeFeatModel(a["config"]), DeFeatModel(b["config"])
    old_net.load_state_dict(a["model"]); new_net.load_state_dict(b["model"])
    feat_old, feat_new = old_net.nets["feat"].eval(), new_net.nets["feat"].eval()
    x = torch.rand(1, 3, 32, 48, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        raw = {}
        for name, net in (("old", feat_old), ("new", feat_new)):
            net.feature_conv.register_forward_hook(lambda mod, inp, out, name=name: raw.__setitem__(name, out))
            net(x)
    assert torch.allclose(raw["new"][:, :8], raw["old"], atol=1e-6)
    assert main(_args(branch, data_root, 6, "model.feat_local=true", "model.feat_dims=12") + ["--resume"]) == 0


def test_restarted_moments_ramp_the_learning_rate_and_resume_exactly(tmp_path, data_root):
    """A state packed without Adam's moments resumes with the learning rate ramped over train.restart_warmup
    steps from where the moments restarted; a run killed inside the ramp resumes on it exactly."""
    from defeat.train_state import main as state_main

    mid = tmp_path / "mid"
    assert main(_args(mid, data_root, 2)) == 0
    packed = tmp_path / "state.pt"
    assert state_main(["pack", "--run", str(mid), "--out", str(packed), "--moments", "none"]) == 0
    runs = {}
    for name in ("straight", "killed"):
        runs[name] = tmp_path / name
        assert state_main(["unpack", "--state", str(packed), "--run", str(runs[name])]) == 0
    ramp = "train.restart_warmup=4"
    assert main(_args(runs["straight"], data_root, 6, ramp) + ["--resume"]) == 0
    rows = [json.loads(l) for l in (runs["straight"] / "metrics.jsonl").read_text().splitlines()]
    assert [r.get("lr_scale", 1.0) for r in rows] == [1.0, 1.0, 0.25, 0.5, 0.75, 1.0]
    assert all(r["lr"] == rows[0]["lr"] for r in rows)   # the schedule itself is untouched
    ck = runs["killed"] / "checkpoints"
    assert main(_args(runs["killed"], data_root, 4, ramp) + ["--resume"]) == 0
    assert _state(ck / "last.pt")["extra"]["moments_since"] == 2
    assert main(_args(runs["killed"], data_root, 6, ramp) + ["--resume"]) == 0
    a, b = _state(runs["straight"] / "checkpoints" / "last.pt"), _state(ck / "last.pt")
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    # without the ramp the same resume takes full steps: the weights differ
    plain = tmp_path / "plain"
    assert state_main(["unpack", "--state", str(packed), "--run", str(plain)]) == 0
    assert main(_args(plain, data_root, 4) + ["--resume"]) == 0
    c = _state(plain / "checkpoints" / "last.pt")
    s3 = _state(runs["straight"] / "checkpoints" / "step_0000004.pt")
    assert any(not torch.equal(c["model"][k], s3["model"][k]) for k in c["model"] if c["model"][k].is_floating_point())


def test_full_run_shares_depth_and_pose_with_the_no_feat_run_until_feature_warp_starts(tmp_path, data_root):
    """Common random numbers for the ablation: before loss.feat_warp_warmup nothing of FeatNet reaches DispNet or
    PoseNet, and its terms draw nothing the photometric terms use, so both runs hold the same depth and pose."""
    kw = ["loss.feat_warp_warmup=10", "loss.known_warp_weight=2.0", "loss.other_image_negatives=3"]
    full, nofeat = tmp_path / "full", tmp_path / "nofeat"
    assert main(_args(full, data_root, 3, *kw)) == 0
    assert main(_args(nofeat, data_root, 3, *kw, "model.use_features=false")) == 0
    a, b = (_state(r / "checkpoints" / "last.pt")["model"] for r in (full, nofeat))
    shared = [k for k in b if k.startswith(("nets.disp.", "nets.pose."))]
    assert shared and all(torch.equal(a[k], b[k]) for k in shared)
    assert any(k.startswith("nets.feat.") for k in a)


def test_pose_alignment_trains_and_logs_its_terms(tmp_path, data_root):
    out = tmp_path / "align"
    assert main(_args(out, data_root, 2, "loss.pose_align=true", "loss.pose_align_weight=0.1",
                      "loss.pose_align_levels=[4,2]", "loss.pose_align_iters=2")) == 0
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(r["pose_align"] >= 0 and 0 < r["align_cost_ratio"] <= 1 for r in rows)


def test_weight_average_resumes_exactly_and_is_what_export_writes(straight_run, tmp_path, data_root):
    """train.ema_decay: a killed run resumes its average bit for bit; export writes the average by default and
    the live weights on request; a run that had none starts one at the step it resumes from."""
    from defeat.export import main as export_main

    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main(_args(whole, data_root, 4, "train.ema_decay=0.5")) == 0
    assert main(_args(killed, data_root, 3, "train.ema_decay=0.5")) == 0
    ck = killed / "checkpoints"
    shutil.copy(ck / "step_0000002.pt", ck / "last.pt")
    assert main(_args(killed, data_root, 4, "train.ema_decay=0.5") + ["--resume"]) == 0
    a, b = _state(whole / "checkpoints" / "last.pt"), _state(ck / "last.pt")
    assert a["extra"]["ema_since"] == b["extra"]["ema_since"] == 0
    assert all(torch.equal(a["ema"][k], b["ema"][k]) for k in a["ema"])
    assert any(not torch.equal(a["ema"][k], a["model"][k]) for k in a["model"] if a["model"][k].is_floating_point())

    avg, live = tmp_path / "avg.pt", tmp_path / "live.pt"
    assert export_main(["--run", str(whole), "--out", str(avg)]) == 0
    assert export_main(["--run", str(whole), "--out", str(live), "--weights", "live"]) == 0
    ea, el = _state(avg), _state(live)
    assert ea["extra"]["weights"] == "average" and el["extra"]["weights"] == "live"
    assert all(torch.equal(ea["model"][k], a["ema"][k]) for k in a["ema"])
    assert all(torch.equal(el["model"][k], a["model"][k]) for k in a["model"])
    assert export_main(["--run", str(straight_run), "--out", str(tmp_path / "x.pt"), "--weights", "average"]) != 0

    later = tmp_path / "later"
    shutil.copytree(straight_run, later)      # 4 steps without an average
    assert main(_args(later, data_root, 5, "train.ema_decay=0.5") + ["--resume"]) == 0
    c = _state(later / "checkpoints" / "last.pt")
    assert c["extra"]["ema_since"] == 4 and c["ema"].keys() == c["model"].keys()


def test_packed_state_carries_the_weight_average(tmp_path, data_root):
    from defeat.train_state import main as state_main

    run, packed, moved = tmp_path / "run", tmp_path / "state.pt", tmp_path / "moved"
    assert main(_args(run, data_root, 2, "train.ema_decay=0.9")) == 0
    assert state_main(["pack", "--run", str(run), "--out", str(packed), "--weights", "float16"]) == 0
    assert all(v.dtype != torch.float32 for v in _state(packed)["ema"].values())
    assert state_main(["unpack", "--state", str(packed), "--run", str(moved)]) == 0
    src, back = _state(run / "checkpoints" / "last.pt")["ema"], _state(moved / "checkpoints" / "last.pt")["ema"]
    for k, v in src.items():
        assert torch.equal(back[k], v.half().float() if v.is_floating_point() else v), k
    assert main(_args(moved, data_root, 3, "train.ema_decay=0.9") + ["--resume"]) == 0
    small = tmp_path / "small.pt"
    assert state_main(["pack", "--run", str(run), "--out", str(small), "--weights", "float16", "--average", "none"]) == 0
    assert _state(small)["ema"] is None and small.stat().st_size < 0.8 * packed.stat().st_size


def test_pose_teacher_trains_and_is_cached(tmp_path, data_root, monkeypatch):
    monkeypatch.setenv("DEFEAT_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "teacher"
    assert main(_args(out, data_root, 2, "loss.pose_teacher=essential", "loss.pose_teacher_weight=0.5")) == 0
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(r["pose_teacher"] >= 0 and 0 < r["teacher_frac"] <= 1 for r in rows)  # real KITTI pairs match
    assert len(list((tmp_path / "cache" / "pose_teacher").glob("*.pt"))) == 1
    assert main(_args(tmp_path / "bad", data_root, 1, "loss.pose_teacher_weight=0.5")) == 2  # no teacher to pull to
