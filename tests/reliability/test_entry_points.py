"""The nine CLIs as a user runs them (``python -m ...``): bad input gives one message, no traceback;
``DEFEAT_DEBUG=1`` brings the traceback back for whoever debugs."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from reliability_helpers import REPO

CASES = {
    "defeat.train": (["--config", "{tmp}/none.yaml", "--out", "{tmp}/run"], 2, "not found"),
    "defeat.export": (["--run", "{tmp}/none", "--out", "{tmp}/x.pt"], 2, "not found"),
    "defeat.predict": (["--checkpoint", "{tmp}/none.pt", "--images", "{tmp}", "--out", "{tmp}/o"], 2, "no images"),
    "defeat.depth_eval": (["--protocol", "kitti_eigen", "--checkpoint", "{tmp}/none.pt"], 2, "not found"),
    "defeat.data": (["check", "--sequence", "{tmp}/nowhere"], 1, "missing or broken"),
    "defeat.data.synthetic": (["--out", "{tmp}/file", "--frames", "2"], 2, "is a file"),
    "slam.run": (["--set", "tracker.ratio=-5"], 2, "tracker.ratio"),
    "eval.trajectory": (["--gt", "{tmp}/none.txt", "--est", "{tmp}/none.txt"], 2, "not found"),
    "eval.depth": (["--pred", "{tmp}/none", "--gt", "{tmp}/none"], 2, "not found"),
}


def _run(module: str, args: list[str], tmp: Path, **env: str) -> subprocess.CompletedProcess:
    (tmp / "file").write_text("x")
    argv = [a.format(tmp=tmp) for a in args]
    return subprocess.run([sys.executable, "-m", module, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "DEFEAT_DEBUG": "", **env})


@pytest.mark.parametrize("module", sorted(CASES))
def test_bad_input_gives_a_message_not_a_traceback(module, tmp_path):
    args, rc, words = CASES[module]
    proc = _run(module, args, tmp_path)
    assert proc.returncode == rc, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr + proc.stdout
    assert words in (proc.stderr + proc.stdout).lower()


def test_defeat_debug_shows_the_traceback(tmp_path):
    proc = _run("eval.depth", CASES["eval.depth"][0], tmp_path, DEFEAT_DEBUG="1")
    assert proc.returncode != 0 and "Traceback" in proc.stderr
