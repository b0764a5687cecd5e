"""Checkpoints: one file holds everything needed to rebuild and run a model —
configs, weights (abstract tokens keyed by material name), normalisation statistics,
materials, domain, dt, radius, data summary and metrics. Shipped checkpoints live in
tie_ros/checkpoints/ and are installed to share/tie_ros/checkpoints/.

    ckpt = Checkpoint.load("rice_grip_tie_plus")          # a shipped name or a .pt path
    sim = ckpt.simulator(walls, grippers, RuntimeOptions(precision="auto"))
    ckpt.save("copy.pt")

A Checkpoint is the typed view of the file; the file itself stays a torch.save of a
plain dict of tensors, lists and numbers (FORMAT, FORMAT_VERSION), read with
weights_only=True. How a model runs (device, GEMM precision, threads) is a
RuntimeOptions given at build time and never stored."""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import platform
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from tie_ros import __version__, models
from tie_ros.core.configs import ConfigError, from_dict
from tie_ros.core.episode import Material
from tie_ros.models import ModelConfig
from tie_ros.sim.rollout import PhysicsConfig, Simulator

FORMAT = "tie_ros.checkpoint"
FORMAT_VERSION = 1
SOURCE_DIR = Path(__file__).resolve().parents[1] / "checkpoints"

# top-level keys of the file that are Checkpoint fields; every other key (the resume
# state below, or anything a newer writer added) is kept in Checkpoint.training
STORED = ("format", "format_version", "tie_ros_version", "model_config", "physics", "train_config", "state_dict",
          "materials", "domain", "dt", "radius", "spacing", "stats", "data_summary", "metrics")
# train's resume state also holds epoch, step and best_rollout (kept by export); what
# export leaves out is what only resuming needs (trained_state_dict: the raw weights
# beside a weight average, as large as the model itself)
TRAINING_STATE = ("optimizer", "scheduler", "best_valid", "train_seconds", "train_cpu_seconds",
                  "validation_cpu_seconds", "trained_state_dict")


class CheckpointError(ValueError):
    pass


def shipped_dirs() -> list[Path]:
    dirs = []
    try:   # ament_index_python only inside a sourced ROS workspace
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


# ---------------------------------------------------------------- how a model runs

PRECISIONS = ("auto", "fp32", "bf16")


def native_bf16(device: str = "cpu") -> bool:
    """True where bfloat16 GEMMs run natively: a CPU with AMX or AVX512-BF16."""
    if device != "cpu":
        return False
    cpu = torch.cpu
    return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)()
                or getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())


@functools.cache   # read once: every checkpoint a run saves names it
def cpu_model() -> str:
    """This machine's CPU as /proc/cpuinfo names it: a run's CPU-time budget buys another
    number of steps on another CPU, so every training record says which one it had."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def device_problem(device: str) -> str | None:
    """Why torch cannot run on `device` on this machine ("cpu", "cuda" or "cuda:N"), or None."""
    if device == "cpu":
        return None
    if not re.fullmatch(r"cuda(:\d+)?", device):
        return f"device must be cpu, cuda or cuda:N, got {device!r}"
    if not torch.cuda.is_available():
        return f"device {device} requested but torch.cuda.is_available() is False (no CUDA build or GPU here); use cpu"
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        return f"device {device} requested but this machine has {torch.cuda.device_count()} CUDA device(s)"
    return None


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """'auto' -> 'bf16' on a CPU with native bfloat16, else 'fp32'."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


@dataclass(frozen=True)
class RuntimeOptions:
    """How a checkpoint's model runs here (never stored in the checkpoint): the device,
    the GEMM precision ("fp32" as trained; "bf16" runs the GEMMs in bfloat16, on AMX
    CPUs ~3x faster with the same rollout error on the shipped bags, see
    docs/precision.md; "auto" picks bf16 where the CPU runs it natively) and torch's
    intra-op threads for a process that owns its torch (0: leave torch's setting)."""

    device: str = "cpu"
    precision: str = "fp32"
    threads: int = 0

    def __post_init__(self):
        resolve_precision(self.precision, self.device)   # ValueError naming the choices
        problem = device_problem(self.device)
        if problem:
            raise ValueError(problem)

    @property
    def bf16(self) -> bool:
        return resolve_precision(self.precision, self.device) == "bf16"

    def resolved(self) -> "RuntimeOptions":
        """The same options with 'auto' replaced by what it picks on this machine."""
        return dataclasses.replace(self, precision=resolve_precision(self.precision, self.device))

    def apply_threads(self) -> None:
        if self.threads > 0:
            torch.set_num_threads(int(self.threads))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "RuntimeOptions":
        return cls(**json.loads(text))


# ---------------------------------------------------------------- the checkpoint

def _material(m) -> Material:
    return Material(name=m["name"], kind=m["kind"]) if isinstance(m, dict) else Material(name=m.name, kind=m.kind)


@dataclass(eq=False)   # tensors inside: compare fields, not checkpoints
class Checkpoint:
    """Everything a stored model is: its architecture (model_config), how the step
    around it runs (physics), weights, materials in the model's order, normalisation
    statistics, the data's domain, dt, interaction radius and particle spacing; what it
    was trained with (train_config: TrainConfig as a dict, data_summary, metrics) and,
    in train's last.pt, the resume state (`training`: optimizer, scheduler, epoch, step,
    best_valid, best_rollout, train_seconds, trained_state_dict). `path`: the file it
    was loaded from ("" for one built in memory)."""

    model_config: ModelConfig
    materials: list[Material]
    stats: dict[str, list[float]]
    state_dict: dict[str, torch.Tensor]
    dt: float
    radius: float
    spacing: float
    domain: str = ""
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    train_config: dict | None = None
    data_summary: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)
    tie_ros_version: str = __version__
    path: str = ""

    def __post_init__(self):
        self.materials = [_material(m) for m in self.materials]

    @classmethod
    def of_model(cls, model: torch.nn.Module, model_config, **fields) -> "Checkpoint":
        """A checkpoint of a model in memory (its weights copied to the CPU); `fields`
        are the other Checkpoint fields (materials, stats, dt, radius, spacing, ...)."""
        stats = {k: [float(x) for x in v] for k, v in fields.pop("stats").items()}
        train_config = fields.pop("train_config", None)
        if dataclasses.is_dataclass(train_config):
            train_config = dataclasses.asdict(train_config)
        return cls(model_config=model_config, state_dict={k: v.detach().cpu() for k, v in model.state_dict().items()},
                   stats=stats, train_config=train_config, **fields)

    # ---- reading

    @classmethod
    def load(cls, name_or_path: str | os.PathLike) -> "Checkpoint":
        """A shipped checkpoint's name or a .pt path -> Checkpoint; CheckpointError (one
        line) for a missing, unreadable, foreign or mismatched file."""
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
        return cls.from_payload(payload, str(path))

    @classmethod
    def from_payload(cls, payload: dict, path: str = "") -> "Checkpoint":
        """The typed view of a file's dict (as torch.load returns it)."""
        missing = [k for k in ("model_config", "state_dict", "materials", "stats", "dt", "radius", "spacing")
                   if k not in payload]
        if missing:
            raise CheckpointError(f"checkpoint {path} lacks {', '.join(missing)}")
        model = dict(payload["model_config"])
        # written before precision became a run-time option (RuntimeOptions): the flag
        # changed no parameter, only how the GEMMs ran, so it is dropped
        model.pop("bf16", None)
        try:
            model_config = from_dict(ModelConfig, model)
            physics = from_dict(PhysicsConfig, payload.get("physics") or {})   # None: from before it existed
        except (ConfigError, ValueError) as err:
            raise CheckpointError(f"checkpoint {path}: {err}") from None
        if model_config.radius is None:   # written by a tie_ros that left it to the payload
            model_config = dataclasses.replace(model_config, radius=float(payload["radius"]))
        return cls(model_config=model_config, physics=physics, materials=list(payload["materials"]),
                   stats=payload["stats"], state_dict=payload["state_dict"], dt=float(payload["dt"]),
                   radius=float(payload["radius"]), spacing=float(payload["spacing"]),
                   domain=payload.get("domain", ""), train_config=payload.get("train_config"),
                   data_summary=payload.get("data_summary") or {}, metrics=payload.get("metrics") or {},
                   training={k: v for k, v in payload.items() if k not in STORED},
                   tie_ros_version=payload.get("tie_ros_version", ""), path=path)

    @property
    def name(self) -> str:
        """The file's stem (a shipped checkpoint's name)."""
        return Path(self.path).stem

    @property
    def material_names(self) -> list[str]:
        return [m.name for m in self.materials]

    @property
    def parameters(self) -> int:
        return sum(v.numel() for v in self.state_dict.values())

    @property
    def weights_digest(self) -> str:
        """16 hex digits of sha256 over the weights (names, dtypes, shapes, values): what
        says whether a score was measured with these weights, whatever the file's date."""
        digest = hashlib.sha256()
        for name in sorted(self.state_dict):
            tensor = self.state_dict[name].detach().cpu().contiguous()
            digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
            digest.update(tensor.numpy().tobytes() if tensor.dtype != torch.bfloat16 else tensor.float().numpy().tobytes())
        return digest.hexdigest()[:16]

    # ---- writing

    def to_payload(self) -> dict:
        """The dict torch.save writes: plain tensors, lists, numbers and strings."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "tie_ros_version": self.tie_ros_version,
            "model_config": dataclasses.asdict(self.model_config),
            "physics": dataclasses.asdict(self.physics),
            "train_config": self.train_config,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict.items()},
            "materials": [dataclasses.asdict(m) for m in self.materials],
            "domain": self.domain,
            "dt": float(self.dt),
            "radius": float(self.radius),
            "spacing": float(self.spacing),
            "stats": {k: [float(x) for x in v] for k, v in self.stats.items()},
            "data_summary": self.data_summary or {},
            "metrics": self.metrics or {},
            **self.training,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically (temporary file, then rename) so a crash never leaves half a checkpoint."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        torch.save(self.to_payload(), tmp)
        os.replace(tmp, path)
        return path

    # ---- running

    def build_model(self, options: RuntimeOptions | None = None) -> torch.nn.Module:
        """The model (eval mode, on options.device, GEMMs in options' precision) with
        these weights."""
        options = options or RuntimeOptions()
        model = models.build_model(self.model_config, self.material_names, bf16=options.bf16)
        try:
            model.load_state_dict(self.state_dict)
        except RuntimeError as err:
            # torch: "Error(s) in loading state_dict for TIE:" then one problem per line
            lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
            problems = lines[1:] if len(lines) > 1 and lines[0].startswith("Error(s) in loading") else lines[:1]
            first = problems[0] + (f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else "")
            raise CheckpointError(f"checkpoint {self.path} does not match its model config: {first}") from None
        return model.to(options.device).eval()

    def physics_with(self, constraints: str | None = None) -> PhysicsConfig:
        """The stored PhysicsConfig, with `constraints` ("none" | "project") overriding
        the stored choice when given."""
        if constraints is None:
            return self.physics
        try:
            return dataclasses.replace(self.physics, constraints=constraints)
        except ValueError as err:
            raise CheckpointError(f"checkpoint {self.path}: {err}") from None

    def simulator(self, walls, grippers, options: RuntimeOptions | None = None,
                  constraints: str | None = None) -> Simulator:
        """The one factory: a rollout.Simulator for a scene with these kinematic shapes
        (episode.BoxShape lists), the model built with `options`."""
        options = options or RuntimeOptions()
        physics = self.physics_with(constraints)
        return Simulator.create(self.build_model(options), self.model_config, self.stats, self.materials, walls,
                                grippers, dt=self.dt, spacing=self.spacing, physics=physics, device=options.device)


def export(source: str | os.PathLike, target: str | os.PathLike) -> Path:
    """A shippable copy: everything needed to run and describe the model, without the
    optimiser, scheduler and raw (not averaged) weights that only resuming needs."""
    ckpt = Checkpoint.load(source)
    training = dict(ckpt.training)
    metrics = dict(ckpt.metrics)
    for key in ("train_seconds", "train_cpu_seconds", "validation_cpu_seconds"):
        if key in training:
            metrics[key] = training[key]
    for key in TRAINING_STATE:
        training.pop(key, None)
    return dataclasses.replace(ckpt, metrics=metrics, training=training).save(target)
