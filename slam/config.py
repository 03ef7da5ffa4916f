"""SLAM run configuration: YAML file + dotted ``key=value`` overrides, every key checked."""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Iterable

import yaml

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "slam" / "default.yaml"


def _merge(base: dict, upd: dict, prefix: str = "") -> dict:
    out = copy.deepcopy(base)
    for k, v in upd.items():
        key = f"{prefix}{k}"
        if k not in out:
            raise ValueError(f"unknown config key {key!r} (known here: {', '.join(sorted(out))})")
        if isinstance(out[k], dict):
            if not isinstance(v, dict):
                raise ValueError(f"config key {key!r} is a section; give {key}.SUBKEY=VALUE")
            out[k] = _merge(out[k], v, key + ".")
        else:
            out[k] = _checked(key, out[k], v)
    return out


def _checked(key: str, default: Any, value: Any) -> Any:
    """``value`` if it has the default's type (ints pass for floats; a null default takes anything).

    Why: YAML reads ``1e9`` as a string and ``yes`` as a bool; such a value would otherwise fail
    deep inside the tracker with a message that does not name the key.
    """
    if default is None or value is None:
        return value
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(default, bool) and isinstance(value, bool)
    elif isinstance(default, (int, float)):
        ok = isinstance(value, (int, float)) and (isinstance(default, float) or isinstance(value, int))
    else:
        ok = isinstance(value, type(default))
    if not ok:
        hint = " (YAML reads 1e9 as text: write 1.0e9)" if isinstance(value, str) and isinstance(default, (int, float)) else ""
        raise ValueError(f"config key {key!r} expects type {type(default).__name__} (default {default!r}), "
                         f"got {value!r} of type {type(value).__name__}{hint}")
    return float(value) if isinstance(default, float) else value


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> dict:
    """Defaults, then the file ``path`` (keys must exist in the defaults), then ``overrides``.

    Args:
        path: a YAML file, or None for configs/slam/default.yaml alone.
        overrides: ``"a.b=value"`` strings; the value is parsed as YAML (``true``, ``3``, ``[1, 2]``).

    Raises:
        ValueError naming the key that does not exist or the override that is malformed.
    """
    if not DEFAULT_CONFIG.is_file():
        raise FileNotFoundError(f"default SLAM config {DEFAULT_CONFIG} is missing from the installation")
    cfg = yaml.safe_load(DEFAULT_CONFIG.read_text())
    if path is not None and Path(path).resolve() != DEFAULT_CONFIG:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"config file {p} not found")
        cfg = _merge(cfg, yaml.safe_load(p.read_text()) or {})
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        nested: Any = yaml.safe_load(value)
        for part in reversed(key.strip().split(".")):
            nested = {part: nested}
        cfg = _merge(cfg, nested)
    return cfg
