"""Checkpoints: one file holds everything needed to rebuild and run a model —
configs, weights (abstract tokens keyed by material name), normalisation statistics,
materials, domain, dt, radius, data summary and metrics. Shipped checkpoints live in
tie_ros/checkpoints/ and are installed to share/tie_ros/checkpoints/."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from tie_ros import __version__
from tie_ros.core.configs import ConfigError, from_dict

FORMAT = "tie_ros.checkpoint"
FORMAT_VERSION = 1
SOURCE_DIR = Path(__file__).resolve().parents[1] / "checkpoints"


class CheckpointError(ValueError):
    pass


def shipped_dirs() -> list[Path]:
    dirs = []
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory("tie_ros")) / "checkpoints")
    except Exception:  # not in a sourced ROS workspace: the source tree still works
        pass
    return dirs + [SOURCE_DIR]


def shipped_names() -> list[str]:
    return sorted({p.stem for d in shipped_dirs() if d.is_dir() for p in d.glob("*.pt")})


def resolve(name_or_path: str | os.PathLike) -> Path:
    """A path to a .pt file, or the name of a shipped checkpoint (e.g. "rice_grip_tie_plus")."""
    path = Path(name_or_path)
    if path.suffix == ".pt" or path.parent != Path("."):
        if not path.is_file():
            raise CheckpointError(f"checkpoint file not found: {path}")
        return path
    for folder in shipped_dirs():
        candidate = folder / f"{name_or_path}.pt"
        if candidate.is_file():
            return candidate
    raise CheckpointError(
        f"no checkpoint named {str(name_or_path)!r}; shipped ones: {', '.join(shipped_names()) or 'none'}"
        " (or give a path to a .pt file)")


def save(path: str | os.PathLike, *, model, model_config, materials, domain: str, dt: float, radius: float,
         spacing: float, stats: dict, physics=None, train_config=None, data_summary=None, metrics=None,
         extra=None) -> Path:
    """Write atomically (temporary file, then rename) so a crash never leaves half a checkpoint."""
    path = Path(path)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tie_ros_version": __version__,
        "model_config": dataclasses.asdict(model_config),
        "physics": dataclasses.asdict(physics) if physics is not None else None,
        "train_config": dataclasses.asdict(train_config) if train_config is not None else None,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "materials": [dataclasses.asdict(m) for m in materials],
        "domain": domain,
        "dt": float(dt),
        "radius": float(radius),
        "spacing": float(spacing),
        "stats": {k: [float(x) for x in v] for k, v in stats.items()},
        "data_summary": data_summary or {},
        "metrics": metrics or {},
        **(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load(name_or_path: str | os.PathLike) -> dict:
    path = resolve(name_or_path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        raise CheckpointError(f"checkpoint {path} is not readable ({type(err).__name__}); "
                              "re-download or retrain it") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a tie_ros checkpoint")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {payload.get('format_version')}, "
                              f"this tie_ros reads version {FORMAT_VERSION}")
    payload["path"] = str(path)
    return payload


PRECISIONS = ("auto", "fp32", "bf16")


def native_bf16(device: str = "cpu") -> bool:
    """True where bfloat16 GEMMs run natively: a CPU with AMX or AVX512-BF16."""
    import torch
    if device != "cpu":
        return False
    cpu = torch.cpu
    return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)()
                or getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """'auto' -> 'bf16' on a CPU with native bfloat16, else 'fp32'."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


def build(payload: dict, device: str = "cpu", precision: str = "fp32"):
    """Model (eval mode) and its ModelConfig from a loaded checkpoint. precision 'bf16'
    runs the GEMMs in bfloat16 (on AMX CPUs ~3x faster GEMMs; the same rollout error
    as fp32 on the shipped bags, see docs/precision.md), 'auto' picks it where native."""
    import dataclasses

    from tie_ros.models import ModelConfig, build_model
    precision = resolve_precision(precision, device)
    try:
        model_config = from_dict(ModelConfig, payload["model_config"])
    except ConfigError as err:
        raise CheckpointError(f"checkpoint {payload.get('path')}: {err}") from None
    # the flag changes no parameter, only how the GEMMs run
    model_config = dataclasses.replace(model_config, bf16=precision == "bf16")
    model = build_model(model_config, [m["name"] for m in payload["materials"]])
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as err:
        # torch: "Error(s) in loading state_dict for TIE:" then one problem per line
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        problems = lines[1:] if len(lines) > 1 and lines[0].startswith("Error(s) in loading") else lines[:1]
        first = problems[0] + (f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else "")
        raise CheckpointError(f"checkpoint {payload.get('path')} does not match its model config: {first}") from None
    return model.to(device).eval(), model_config


def physics(payload: dict, constraints: str | None = None):
    """The checkpoint's PhysicsConfig (checkpoints from before it existed: the defaults),
    with `constraints` ("none" | "project") overriding the stored choice when given."""
    from tie_ros.sim.rollout import PhysicsConfig
    try:
        config = from_dict(PhysicsConfig, payload.get("physics") or {})
        return config if constraints is None else dataclasses.replace(config, constraints=constraints)
    except (ConfigError, ValueError) as err:
        raise CheckpointError(f"checkpoint {payload.get('path')}: {err}") from None


def simulator(payload: dict, walls, grippers, device: str = "cpu", precision: str = "fp32",
              constraints: str | None = None):
    """A rollout.Simulator for a scene with these kinematic shapes (episode.BoxShape lists)."""
    from tie_ros.sim.rollout import Simulator
    model, model_config = build(payload, device, precision)
    if model_config.radius is None:   # written by a tie_ros that left it to the payload
        model_config = dataclasses.replace(model_config, radius=float(payload["radius"]))
    return Simulator.create(model, model_config, payload["stats"], payload["materials"], walls, grippers,
                            dt=payload["dt"], spacing=payload["spacing"], physics=physics(payload, constraints),
                            device=device)


TRAINING_STATE = ("optimizer", "scheduler", "best_valid", "train_seconds")


def export(source: str | os.PathLike, target: str | os.PathLike) -> Path:
    """A shippable copy: everything needed to run and describe the model, without the
    optimiser and scheduler state that only resuming needs."""
    payload = load(source)
    payload.pop("path")
    if "train_seconds" in payload:
        payload["metrics"] = {**payload.get("metrics", {}), "train_seconds": payload["train_seconds"]}
    for key in TRAINING_STATE:
        payload.pop(key, None)
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, target)
    return target
