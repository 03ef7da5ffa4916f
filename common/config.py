"""Typed configs: dataclasses hold every key, its type and its only default; YAML files and ``--set``
override them. The one loader of ``defeat`` and ``slam``.

A schema is a dataclass whose fields are values or further dataclasses (sections). :func:`load`
starts from the schema's defaults, merges a YAML file, then ``key.sub=value`` overrides, and returns
plain nested data (dicts, lists, numbers, text): what checkpoints, ``metrics.json`` and result files
record, and what the packages read. Every key must exist in the schema (a typo stops the run with
the dotted key named) and every value must have the field's type:

- ``float`` takes ints and numbers written as text (YAML 1.1 reads ``3e-4`` as a string), never NaN;
- ``int`` refuses floats and booleans; ``bool`` only ``true`` / ``false`` (YAML's ``yes`` is a bool too);
- ``Literal[...]`` one of its options; ``X | None`` null or an X;
- ``list[X]`` / ``tuple[X, ...]`` a list of X, ``tuple[X, Y]`` a list of exactly that length.

Range checks and checks across keys belong to the package that knows their meaning
(``slam.config.BOUNDS``, ``defeat.config.validate``).
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import math
import types
import typing
from pathlib import Path
from typing import Any, Iterable, Literal, Union

import yaml


class ConfigError(ValueError):
    """A config file or override names an unknown key or holds a value of the wrong type."""


def is_section(t: Any) -> bool:
    return isinstance(t, type) and dataclasses.is_dataclass(t)


@functools.lru_cache(maxsize=None)
def field_types(schema: type) -> dict[str, Any]:
    """Field name -> resolved type annotation of the dataclass ``schema``."""
    hints = typing.get_type_hints(schema)
    return {f.name: hints[f.name] for f in dataclasses.fields(schema)}


def plain(value: Any) -> Any:
    """Dataclass instances, tuples and dicts as plain YAML data (dicts and lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def defaults(schema: type) -> dict:
    """The schema's defaults as plain nested data."""
    return plain(schema())


def describe(t: Any) -> str:
    """A type annotation in words, for error messages."""
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin in (Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        return ("null or " if len(rest) < len(args) else "") + " or ".join(describe(a) for a in rest)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (list, tuple):
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} ({', '.join(describe(a) for a in args)})"
        return f"a list of {describe(args[0]) if args else 'values'}"
    return {bool: "true/false", int: "an integer", float: "a number", str: "text"}.get(t, getattr(t, "__name__", str(t)))


def coerce(t: Any, value: Any, key: str) -> Any:
    """``value`` checked against the annotation ``t`` (floats made float, tuples made lists)."""
    origin, args = typing.get_origin(t), typing.get_args(t)
    if t is Any:
        return copy.deepcopy(value)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in (a for a in args if a is not type(None)):
            try:
                return coerce(a, value, key)
            except ConfigError:
                pass
        raise _wrong(key, t, value)
    if value is None:
        raise ConfigError(f"config key {key!r} may not be null (it expects {describe(t)})")
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
        raise _wrong(key, t, value)
    if origin in (list, tuple):
        return _sequence(t, origin, args, value, key)
    if t is float:
        return _float(value, key)
    if t in (bool, int, str):
        if isinstance(value, t) and not (t is int and isinstance(value, bool)):
            return value
        raise _wrong(key, t, value)
    raise TypeError(f"config schema type {t!r} of {key!r} is not supported")


def _float(value: Any, key: str) -> float:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        out = float(value)
    elif isinstance(value, str):
        try:
            out = float(value)
        except ValueError:
            raise _wrong(key, float, value) from None
    else:
        raise _wrong(key, float, value)
    if math.isnan(out):
        raise ConfigError(f"config key {key!r} must be a number, got NaN")
    return out


def _sequence(t: Any, origin: Any, args: tuple, value: Any, key: str) -> list:
    if not isinstance(value, (list, tuple)):
        raise _wrong(key, t, value)
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(f"config key {key!r} must be {describe(t)}, got {value!r} ({len(value)} items)")
        return [coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
    item = args[0] if args else Any
    return [coerce(item, v, f"{key}[{i}]") for i, v in enumerate(value)]


def _wrong(key: str, t: Any, value: Any) -> ConfigError:
    hint = " (YAML reads 1e9 as text: write 1.0e9)" if isinstance(value, str) and t in (int,) else ""
    return ConfigError(f"config key {key!r} must be {describe(t)}, got {value!r} "
                       f"({type(value).__name__}){hint}")


def merge(schema: type, base: dict, update: Any, prefix: str = "") -> dict:
    """``base`` (plain data of ``schema``) with ``update`` merged in, every key and value checked."""
    if not isinstance(update, dict):
        where = f"config key {prefix[:-1]!r} is a section" if prefix else "a config must be a mapping of sections"
        raise ConfigError(f"{where}; got {update!r}" + (f" (give {prefix}SUBKEY=VALUE)" if prefix else ""))
    fields = field_types(schema)
    out = copy.deepcopy(base)
    for k, v in update.items():
        key = f"{prefix}{k}"
        if k not in fields:
            raise ConfigError(f"unknown config key {key!r} (known here: {', '.join(sorted(fields))})")
        t = fields[k]
        out[k] = merge(t, out[k], v, key + ".") if is_section(t) else coerce(t, v, key)
    return out


def parse_override(item: str) -> dict:
    """``"train.lr=3e-4"`` -> ``{"train": {"lr": 3e-4}}``; the value is read as YAML (``true``, ``[1, 2]``)."""
    key, sep, raw = item.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(parts):
        raise ConfigError(f"--set expects key=value or key.sub=value, got {item!r}")
    try:
        value: Any = yaml.safe_load(raw)
    except yaml.YAMLError as e:
        raise ConfigError(f"--set {item!r}: the value is not valid YAML ({str(e).splitlines()[0]})") from None
    for part in reversed(parts):
        value = {part: value}
    return value


def read_yaml(path: str | Path) -> dict:
    """The mapping in the YAML file ``path`` (empty file: {})."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} not found" if not p.exists() else f"config file {p} is a folder")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping of sections, got {type(data).__name__}")
    return data


def load(schema: type, path: str | Path | None = None, overrides: Iterable[str] = (),
         base: dict | None = None) -> dict:
    """``base`` (the schema's defaults when None), then the YAML file ``path``, then ``overrides``.

    Raises:
        ConfigError naming the file or override, and the key and value at fault.
    """
    cfg = defaults(schema) if base is None else merge(schema, defaults(schema), base)
    if path is not None:
        try:
            cfg = merge(schema, cfg, read_yaml(path))
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}" if str(path) not in str(e) else str(e)) from None
    for item in overrides:
        try:
            cfg = merge(schema, cfg, parse_override(item))
        except ConfigError as e:
            raise ConfigError(f"--set {item!r}: {e}" if "--set" not in str(e) else str(e)) from None
    return cfg


def build(schema: type, data: dict) -> Any:
    """The dataclass instance of checked plain ``data`` (lists of tuple fields made tuples)."""
    fields = field_types(schema)
    kwargs = {k: build(fields[k], v) if is_section(fields[k]) else _native(fields[k], v) for k, v in data.items()}
    return schema(**kwargs)


def _native(t: Any, value: Any) -> Any:
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin in (Union, types.UnionType) and value is not None:
        t = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(t), typing.get_args(t)
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    return value
