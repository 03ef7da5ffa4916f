"""Shared pieces of the bad-input tests: call a CLI in-process, snapshot a user's folder, tiny checkpoints
(the fixtures are registered in conftest.py; a module of its own so tests can import it by a unique name).

Each test names the command, checks the exit code and the message, that no traceback was printed,
and, where the tool writes, that nothing of the user's was lost.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
DATA = (REPO / ".." / "shared" / "data").resolve()
# A place nothing can be written to, even by root (permission bits do not bind root; sysfs refuses).
UNWRITABLE = Path("/sys/defeat_reliability_test/out")
TINY_MODEL = {"data": {"size": [64, 192]},
              "model": {"width": 16, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1]}}


@dataclass
class Result:
    rc: int
    out: str
    err: str


def call(main: Callable[[list[str]], int], argv: list[str], capsys: pytest.CaptureFixture) -> Result:
    """``main(argv)`` in-process; argparse's refusals (SystemExit) give their exit code too."""
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    got = capsys.readouterr()
    assert "Traceback" not in got.err and "Traceback" not in got.out, got.err[-2000:]
    return Result(int(rc), got.out, got.err)


def refused(res: Result, *words: str, rc: int = 2) -> None:
    """A clean refusal: exit ``rc`` and a message naming every one of ``words`` (case-insensitive)."""
    assert res.rc == rc, (res.rc, res.err[-1500:])
    text = (res.err + res.out).lower()
    for w in words:
        assert w.lower() in text, (w, res.err[-1500:])


def snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` and a digest of its bytes (to prove nothing was lost or changed)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def user_folder(tmp_path: Path) -> Path:
    """A folder holding a user's file that no tool may remove or overwrite."""
    d = tmp_path / "users_folder"
    d.mkdir()
    (d / "notes.txt").write_text("my notes: keep me\n")
    return d


def tiny_state(seed: int = 0) -> tuple[dict, dict]:
    """(config, state dict) of tiny random networks."""
    from defeat.config import validate
    from defeat.model import DeFeatModel

    cfg = validate(TINY_MODEL)
    torch.manual_seed(seed)
    return cfg, DeFeatModel(cfg).state_dict()


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An inference checkpoint of tiny random networks."""
    from defeat.checkpoint import make_checkpoint, save_atomic

    cfg, state = tiny_state()
    return save_atomic(make_checkpoint(cfg, 0, state), tmp_path_factory.mktemp("ck") / "tiny.pt")


@pytest.fixture(scope="session")
def nan_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A well-formed checkpoint whose weights are NaN (a diverged training)."""
    from defeat.checkpoint import make_checkpoint, save_atomic

    cfg, state = tiny_state()
    state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in state.items()}
    return save_atomic(make_checkpoint(cfg, 5, state), tmp_path_factory.mktemp("ck") / "nan.pt")


@pytest.fixture(scope="session")
def truncated_checkpoint(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ck") / "truncated.pt"
    path.write_bytes(tiny_checkpoint.read_bytes()[:4000])
    return path
