"""The package layering of docs/architecture.md: common <- eval <- defeat <- slam.

common (CLI helpers, the config loader) imports none of the others; eval (metrics) imports only common,
so it scores anyone's output; defeat knows nothing of slam."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {"common": {"defeat", "slam", "eval"}, "eval": {"defeat", "slam"}, "defeat": {"slam"}, "slam": set()}


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_respect_layers(package):
    files = sorted((REPO / package).rglob("*.py"))
    assert files
    offenders = {str(f.relative_to(REPO)): sorted(_imported_roots(f) & FORBIDDEN[package]) for f in files}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_package_never_imports_evo():
    """evo is GPL-3: tests may use it as an oracle, the MIT package may not import it."""
    for package in FORBIDDEN:
        for f in (REPO / package).rglob("*.py"):
            assert "evo" not in _imported_roots(f), f


def test_common_needs_only_the_standard_library_and_yaml():
    import sys

    allowed = set(sys.stdlib_module_names) | {"yaml", "common"}
    for f in (REPO / "common").rglob("*.py"):
        assert _imported_roots(f) <= allowed, (f, _imported_roots(f) - allowed)


def test_slam_functions_and_files_stay_small():
    """No function in slam/ longer than 60 lines, no file longer than 400 (a reader holds each in their head)."""
    long_funcs, long_files = [], []
    for f in sorted((REPO / "slam").rglob("*.py")):
        text = f.read_text()
        if text.count("\n") > 400:
            long_files.append(f"{f.relative_to(REPO)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 60:
                long_funcs.append(f"{f.relative_to(REPO)}:{node.lineno} {node.name}")
    assert long_funcs == [] and long_files == []
