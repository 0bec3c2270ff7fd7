"""Config machinery: nested frozen-or-not dataclasses, YAML round trip, dotted CLI overrides.

Branch configs live next to their code (``models/lidar/config.py`` …); the top-level pre-training
config composes them and defines the named presets. This module only knows dataclasses:

    cfg = apply_overrides(cfg, ["lidar.mask_ratio=0.6", "train.lr=1e-4"])   # type-checked
    dump_yaml(cfg, path);  cfg2 = load_yaml(type(cfg), path)               # exact round trip

Named presets: :data:`PRESETS` is the one list of preset names. Every config class with presets
(model branches, data, training …) has one classmethod per name taking no arguments
(``LidarConfig.paper()``); :func:`preset_of` resolves a name for any of them, and an unknown name is an
:class:`UnknownPresetError` listing the known ones. Variations are overrides, not preset arguments:
``dataclasses.replace(CameraConfig.tiny(), window_size=3)``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value, key or file is wrong; the message names it."""


# The one list of preset names (name -> what it is for); every preset-bearing config has all of them.
PRESETS: dict[str, str] = {
    "paper": "the official configuration (the paper's numbers; a GPU job)",
    "tiny": "every component present, sized for CPU tests and demos",
}


class UnknownPresetError(ConfigError, KeyError):
    """A preset name that is not in :data:`PRESETS` (a ``ConfigError``; also a ``KeyError`` for lookups)."""

    __str__ = ConfigError.__str__  # KeyError would quote the message


def check_preset(name: str, kind: str = "") -> str:
    """``name`` when it is a known preset; else :class:`UnknownPresetError` naming ``kind`` and the known names."""
    if not isinstance(name, str) or name not in PRESETS:
        what = f"unknown {kind} preset" if kind else "unknown preset"
        raise UnknownPresetError(f"{what} {name!r}; known: {', '.join(PRESETS)}")
    return name


def preset_of(cls: type[T], name: str) -> T:
    """The preset ``name`` of config class ``cls`` (its no-argument classmethod of that name)."""
    check_preset(name, cls.__name__)
    return getattr(cls, name)()


def to_dict(cfg: Any) -> Any:
    """Dataclass (nested) -> plain dict/list/scalars (tuples become lists)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    return cfg


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert a YAML/CLI value to the annotated type ``tp``; raise ConfigError when it does not fit."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: {value!r} fits none of {tp}")
    if typing.get_origin(tp) is typing.Literal:
        if isinstance(value, bool):  # YAML 1.1 reads off/on/no/yes as booleans: take the literal spelled so
            spellings = ("on", "yes", "true") if value else ("off", "no", "false")
            named = [a for a in args if isinstance(a, str) and a.lower() in spellings]
            if len(named) == 1:
                return named[0]
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {args}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (tuple, list):
        if isinstance(value, str):
            value = yaml.safe_load(value)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a sequence, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            items = [_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            a = args[0] if args else Any
            items = [_coerce(v, a, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected a bool, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an int, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"{where}: expected an int, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a float, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a float, got {value!r}")
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{where}: cannot read {value!r} as {tp}")


def from_dict(cls: type[T], data: dict, where: str = "") -> T:
    """Build dataclass ``cls`` from a dict; unknown keys are errors, missing keys take defaults."""
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown key(s) {sorted(unknown)}; known: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:  # a __post_init__ check: the values do not fit together
        raise ConfigError(f"{where}: {e}" if where else str(e)) from e


def apply_overrides(cfg: T, overrides: list[str]) -> T:
    """Return a copy of ``cfg`` with ``a.b.c=value`` overrides applied (values parsed as YAML scalars).

    Every override is set first and the config is built once, so values that must change together
    (``model.lidar.vfe_channels=[16,64] model.lidar.d_model=64``) may come in any order; each key and value is
    checked as it is set, the combination when the config is built."""
    if not overrides:
        return cfg
    data = to_dict(cfg)
    keys = []
    for item in overrides:
        item = item[2:] if item.startswith("--") else item
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key.path=value")
        key, raw = item.split("=", 1)
        _set(data, type(cfg), key.split("."), yaml.safe_load(raw) if raw != "" else "", key)
        keys.append(key)
    try:
        return from_dict(type(cfg), data)
    except ConfigError as e:
        raise ConfigError(f"overrides {', '.join(keys)}: {e}") from e


def _set(data: dict, cls: type, path: list[str], value: Any, full: str) -> None:
    """Set ``path`` in ``data`` (the dict form of a ``cls`` config) to ``value`` coerced to the field's type."""
    names = {f.name for f in dataclasses.fields(cls)}
    if path[0] not in names:
        raise ConfigError(f"override {full}: unknown key {path[0]!r}; known: {sorted(names)}")
    hint = _hints(cls)[path[0]]
    if len(path) == 1:
        data[path[0]] = to_dict(_coerce(value, hint, full))
        return
    sections = [t for t in (hint, *typing.get_args(hint)) if isinstance(t, type) and dataclasses.is_dataclass(t)]
    if not sections or not isinstance(data[path[0]], dict):
        raise ConfigError(f"override {full}: {path[1]!r} is not inside a config section")
    _set(data[path[0]], sections[0], path[1:], value, full)


def dump_yaml(cfg: Any, path: str | Path) -> None:
    """Write a config as YAML (keys in field order)."""
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))


def load_yaml(cls: type[T], path: str | Path) -> T:
    """Read a config written by :func:`dump_yaml`; errors name the file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"{path}: cannot read config: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        return from_dict(cls, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e
