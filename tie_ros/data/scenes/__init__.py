"""Teacher simulator: ground-truth particle episodes from newton's SolverImplicitMPM
(CPU) for the four TIE domains (FluidFall, FluidShake, RiceGrip, BoxBath) and
their generalisation variants.

    cfg = load_scene("fluid_shake")                 # config/scenes/fluid_shake.yaml
    ep = simulate(cfg, seed=3, num_frames=50)       # tie_ros.core.episode.Episode

`simulate` is deterministic in (cfg, seed): all randomness comes from
numpy.random.default_rng(seed) and newton's CPU solver is deterministic.
Importing this package is cheap; warp and newton load on the first simulate().
"""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from tie_ros.core.configs import ConfigError, from_dict, read_mapping
from tie_ros.data.scenes.config import (CONFIG_CLASSES, DOMAINS, BoxBathConfig, FluidFallConfig, FluidShakeConfig, MPMMaterial,
                     RiceGripConfig, SceneConfig, SolverSettings)
from tie_ros.data.scenes.common import run_setup

__all__ = [
    "load_scene", "simulate", "scene_names", "config_dir", "SceneConfig", "FluidFallConfig", "FluidShakeConfig",
    "RiceGripConfig", "BoxBathConfig", "MPMMaterial", "SolverSettings", "DOMAINS", "ConfigError",
]

_MODULES = {"FluidFall": "fluid_fall", "FluidShake": "fluid_shake", "RiceGrip": "rice_grip", "BoxBath": "box_bath"}


def _config_dirs() -> list[Path]:
    dirs = [Path(__file__).resolve().parents[3] / "config" / "scenes"]
    try:   # ament_index_python only inside a sourced ROS workspace
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory("tie_ros")) / "config" / "scenes")
    except Exception:  # not installed with ament, or ament_index_python missing
        pass
    return dirs


def config_dir() -> Path:
    """The first existing scene-config directory (source tree first, then the ament share)."""
    for d in _config_dirs():
        if d.is_dir():
            return d
    raise ConfigError("no config/scenes directory found (source tree or ament share of tie_ros)")


def scene_names() -> list[str]:
    return sorted(p.stem for p in config_dir().glob("*.yaml"))


def _resolve(path_or_name) -> Path:
    p = Path(path_or_name)
    if p.suffix in (".yaml", ".yml") or p.is_file():
        return p
    for d in _config_dirs():
        candidate = d / f"{path_or_name}.yaml"
        if candidate.is_file():
            return candidate
    known = ", ".join(scene_names()) if any(d.is_dir() for d in _config_dirs()) else "none"
    raise ConfigError(f"unknown scene {str(path_or_name)!r}; known scenes: {known}")


def config_from_dict(data: dict, where: str = "") -> SceneConfig:
    """Pick the domain's config class from data['domain'] and build it (unknown keys rejected)."""
    domain = (data or {}).get("domain")
    if domain not in CONFIG_CLASSES:
        raise ConfigError(f"{where}scene config needs 'domain' set to one of {', '.join(DOMAINS)}; got {domain!r}")
    return from_dict(CONFIG_CLASSES[domain], data)


def load_scene(path_or_name, overrides: dict | None = None) -> SceneConfig:
    """Load a scene config by name ("fluid_shake") or YAML path; `overrides` replace top-level keys."""
    path = _resolve(path_or_name)
    data = read_mapping(path)
    data.update(overrides or {})
    try:
        return config_from_dict(data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def simulate(cfg: SceneConfig, seed: int, num_frames: int | None = None, progress=None):
    """Simulate one episode of `cfg` with randomisation from `seed`; returns an Episode."""
    if cfg.domain not in _MODULES:
        raise ConfigError(f"unknown domain {cfg.domain!r}; expected one of {', '.join(DOMAINS)}")
    module = importlib.import_module(f".{_MODULES[cfg.domain]}", __name__)
    return run_setup(cfg, module.build(cfg, np.random.default_rng(int(seed))), int(seed), num_frames, progress)
