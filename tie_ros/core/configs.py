"""Config dataclasses from YAML/dicts: defaults live in the dataclass, unknown keys
are rejected with a message naming the key and the valid ones."""
from __future__ import annotations

import dataclasses
import inspect
import typing
from pathlib import Path

import yaml


class ConfigError(ValueError):
    pass


def from_dict(cls, data: dict | None, where: str = ""):
    """Build dataclass `cls` from `data`, recursing into nested dataclass fields."""
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown config key {where + unknown[0]!r} for {cls.__name__}; valid keys: {', '.join(sorted(fields))}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {where + name!r} is a section; give its keys "
                                  f"({where + name}.<key>=...), not {value!r}")
            value = from_dict(kind, value, f"{where}{name}.")
        else:
            value = coerce(value, kind, where + name)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:  # a dataclass's own validation (__post_init__)
        raise ConfigError(f"invalid {where.rstrip('.') or cls.__name__} config: {err}") from None


def coerce(value, kind, key: str):
    """`value` as the field's type (int, float, bool, str, or one of them or None), or a
    ConfigError naming the key: YAML reads `2e-4` as a string, and a typo must not reach
    the optimiser as one."""
    options = [t for t in typing.get_args(kind) if t is not type(None)] if typing.get_origin(kind) in (
        typing.Union, getattr(__import__("types"), "UnionType", None)) else [kind]
    if value is None and len(options) < (len(typing.get_args(kind)) or 1):
        return None
    for option in options:
        converted = _as(option, value)
        if converted is not _NO:
            return converted
    wanted = " or ".join(getattr(t, "__name__", str(t)) for t in options)
    raise ConfigError(f"config key {key!r} must be {wanted}, got {value!r}")


_NO = object()


def _as(option, value):
    """`value` as type `option`, or _NO; other annotations (lists, dicts) pass unchanged
    for the dataclass itself to check."""
    if option is bool:
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        return value if isinstance(value, bool) else _NO
    if option in (int, float):
        if isinstance(value, bool):
            return _NO
        if isinstance(value, (int, float)) and (option is float or float(value).is_integer()):
            return option(value)
        if isinstance(value, str):
            try:
                return option(value)
            except ValueError:
                return _NO
        return _NO
    if option is str:
        return value if isinstance(value, str) else _NO
    return value


def describe(cls, prefix: str = "") -> list[str]:
    """One line per config key, `key = default  # comment`, nested sections flattened
    (`model.hidden`): what `train --help` lists."""
    source = inspect.getsource(cls)
    notes = {}
    for line in source.splitlines():
        text = line.strip()
        if ":" in text and "#" in text and not text.startswith("#"):
            notes[text.split(":", 1)[0].strip()] = text.split("#", 1)[1].strip()
    hints = typing.get_type_hints(cls)
    lines = []
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            lines += describe(kind, f"{prefix}{f.name}.")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        lines.append(f"  {prefix}{f.name} = {default!r}" + (f"   # {notes[f.name]}" if f.name in notes else ""))
    return lines


def read_mapping(path: str | Path) -> dict:
    """The top-level mapping of a YAML file, or one ConfigError line saying what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {path} is not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    return data


def load_yaml(cls, path: str | Path, overrides: dict | None = None):
    data = read_mapping(path)
    data.update(overrides or {})
    return from_dict(cls, data)


def parse_overrides(items: list[str]) -> dict:
    """`key=value` pairs from the command line; values parsed as YAML scalars."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out
