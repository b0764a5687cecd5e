"""Config dataclasses from YAML/dicts: defaults live in the dataclass, unknown keys
are rejected with a message naming the key and the valid ones."""
from __future__ import annotations

import dataclasses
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
        if dataclasses.is_dataclass(kind) and isinstance(value, dict):
            value = from_dict(kind, value, f"{where}{name}.")
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:  # a dataclass's own validation (__post_init__)
        raise ConfigError(f"invalid {where.rstrip('.') or cls.__name__} config: {err}") from None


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
