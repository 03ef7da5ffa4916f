"""common.config: the one strict loader of typed configs, on a small schema of every supported type."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

import pytest

from common.config import ConfigError, build, defaults, load, merge, parse_override


@dataclass(frozen=True)
class Inner:
    rate: float = 0.5
    size: tuple[int, int] = (4, 8)
    mode: Literal["a", "b"] = "a"


@dataclass(frozen=True)
class Schema:
    seed: int = 0
    name: str = "x"
    on: bool = True
    cap: Optional[int] = None
    names: list[str] = field(default_factory=lambda: ["p"])
    pairs: list[tuple[str, str]] = field(default_factory=list)
    inner: Inner = field(default_factory=Inner)


def test_defaults_are_plain_data():
    assert defaults(Schema) == {"seed": 0, "name": "x", "on": True, "cap": None, "names": ["p"], "pairs": [],
                                "inner": {"rate": 0.5, "size": [4, 8], "mode": "a"}}


@pytest.mark.parametrize("update,match", [
    ({"sede": 1}, r"unknown config key 'sede' \(known here: cap, inner, name"),
    ({"inner": {"rat": 1}}, r"unknown config key 'inner\.rat'"),
    ({"inner": 3}, r"'inner' is a section"),
    ({"seed": 1.5}, r"'seed' must be an integer"),
    ({"seed": True}, r"'seed' must be an integer"),
    ({"on": 1}, r"'on' must be true/false"),
    ({"name": 3}, r"'name' must be text"),
    ({"cap": "many"}, r"'cap' must be null or an integer"),
    ({"names": "p"}, r"'names' must be a list of text"),
    ({"names": ["p", 2]}, r"'names\[1\]' must be text"),
    ({"pairs": [["a"]]}, r"'pairs\[0\]' must be a list of 2"),
    ({"inner": {"size": [1, 2, 3]}}, r"'inner\.size' must be a list of 2"),
    ({"inner": {"mode": "c"}}, r"'inner\.mode' must be one of 'a', 'b'"),
    ({"inner": {"rate": "fast"}}, r"'inner\.rate' must be a number"),
    ({"inner": {"rate": float("nan")}}, r"NaN"),
    ({"inner": {"rate": None}}, r"may not be null"),
])
def test_wrong_keys_and_types_are_named(update, match):
    with pytest.raises(ConfigError, match=match):
        merge(Schema, defaults(Schema), update)


def test_values_are_normalised():
    cfg = merge(Schema, defaults(Schema), {"inner": {"rate": 2, "size": (1, 2)}, "cap": 3})
    assert cfg["inner"]["rate"] == 2.0 and isinstance(cfg["inner"]["rate"], float)
    assert cfg["inner"]["size"] == [1, 2] and cfg["cap"] == 3
    # YAML 1.1 reads 3e-4 as text: a number key takes the number meant
    assert merge(Schema, defaults(Schema), {"inner": {"rate": "3e-4"}})["inner"]["rate"] == pytest.approx(3e-4)
    # a merge leaves its inputs as they were
    base = defaults(Schema)
    merge(Schema, base, {"names": ["q"]})
    assert base["names"] == ["p"]


def test_file_then_overrides(tmp_path):
    path = tmp_path / "preset.yaml"
    path.write_text("seed: 3\ninner:\n  mode: b\n")
    cfg = load(Schema, path, ["inner.rate=0.25", "names=[u, v]", "cap=null"])
    assert cfg["seed"] == 3 and cfg["inner"] == {"rate": 0.25, "size": [4, 8], "mode": "b"}
    assert cfg["names"] == ["u", "v"] and cfg["cap"] is None
    with pytest.raises(ConfigError, match=rf"{path}.*unknown config key 'sed'"):
        path.write_text("sed: 3\n")
        load(Schema, path)
    with pytest.raises(ConfigError, match=r"--set 'inner\.rate=\[1'.*not valid YAML"):
        load(Schema, None, ["inner.rate=[1"])


@pytest.mark.parametrize("text,match", [("- a\n- b\n", "must hold a mapping"), ("a: [1\n", "not valid YAML")])
def test_bad_files_are_named(tmp_path, text, match):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load(Schema, path)
    with pytest.raises(ConfigError, match="not found"):
        load(Schema, tmp_path / "missing.yaml")


def test_override_syntax():
    assert parse_override("inner.rate=0.1") == {"inner": {"rate": 0.1}}
    assert parse_override("name=a=b") == {"name": "a=b"}
    for bad in ("seed", "=3", "inner..rate=1"):
        with pytest.raises(ConfigError, match="key=value"):
            parse_override(bad)


def test_build_gives_the_dataclasses():
    cfg = load(Schema, None, ["inner.size=[2, 3]", "pairs=[[a, b]]"])
    obj = build(Schema, cfg)
    assert obj == Schema(pairs=[["a", "b"]], inner=Inner(size=(2, 3)))
    assert build(Schema, defaults(Schema)) == Schema()
