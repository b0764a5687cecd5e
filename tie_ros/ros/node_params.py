"""The predictor node's interface as plain data and logic (no rclpy): its parameters
as one spec (PARAMETERS: a frozen Param per parameter, with default, description and
range or choices), their validation, and what is rendered from the spec: --help
(USAGE), config/predictor.yaml (predictor_yaml) and the README's parameter table
(readme_table); plus the parameter-change decisions, log throttling and the
diagnostics summary. node.py wires ROS to these.

  .venv/bin/python -m tie_ros.ros.node_params --write   # config/predictor.yaml and the README table
"""
from __future__ import annotations

import re
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tie_ros.runtime.preview_service import PLAN_QUEUE_DEPTH  # noqa: F401 - the plan subscription's depth too
from tie_ros.sim.tracking import TrackingConfig

DEFAULT_CHECKPOINT = "rice_grip_tie_plus"   # shipped in tie_ros/checkpoints/
DEFAULT_SCENE = "rice_grip"                 # shipped bag bags/rice_grip (share/tie_ros/bags/)
NODE_NAME = "predictor"
LOG_THROTTLE_S = 5.0
DIAGNOSTICS_PERIOD_S = 1.0
PREVIEW_QUEUE_DEPTH = 256                   # reliable keep-last depth of ~/preview/particles
USE_SIM_TIME_HELP = "follow /clock (replayed bags); a backwards jump resets the twin"
REPO = Path(__file__).resolve().parents[2]
README_BEGIN, README_END = "<!-- parameters:begin -->", "<!-- parameters:end -->"


def _bf16_supported(value: str) -> str | None:
    if value == "bf16":
        # sim.checkpoint loads the models: only when bf16 is asked for (--help stays light)
        from tie_ros.sim.checkpoint import native_bf16
        if not native_bf16("cpu"):
            return "precision bf16 needs a CPU with AMX or AVX512-BF16 (this one has neither); use auto or fp32"
    return None


def _cuda_available(value: str) -> str | None:
    if value == "cuda":
        # the checkpoint module loads the models: only when a cuda device is asked for
        from tie_ros.sim.checkpoint import device_problem
        return device_problem(value)
    return None


@dataclass(frozen=True)
class Param:
    """One node parameter: its type is its default's (bool, int, float or str)."""

    name: str
    default: bool | int | float | str
    description: str
    range: tuple[float, float] | None = None   # numbers: inclusive [lo, hi]
    choices: tuple[str, ...] = ()              # strings: the values accepted
    non_empty: bool = False                    # strings: blank is refused
    check: Callable[[str], str | None] | None = None   # strings: a check of the machine (None = fine)

    def validate(self, value) -> str | None:
        """Reason `value` is refused, or None."""
        name, default = self.name, self.default
        if isinstance(default, bool):
            return None if isinstance(value, bool) else f"{name} must be a bool"
        if isinstance(default, str):
            if not isinstance(value, str):
                return f"{name} must be a string"
            if self.choices and value not in self.choices:
                return f"{name} must be one of {', '.join(self.choices)}, got {value!r}"
            if self.non_empty and not value.strip():
                return f"{name} must not be empty"
            return self.check(value) if self.check else None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"{name} must be a number"
        if isinstance(default, int) and not isinstance(value, int):
            return f"{name} must be an integer"
        if self.range and not (self.range[0] <= value <= self.range[1]):
            return f"{name}={value} is outside [{self.range[0]}, {self.range[1]}]"
        return None

    def limits(self, style: str = "help") -> str:
        """The range or choices: help `[lo..hi]` / `{a|b}`, yaml `range lo..hi` / `one of: a, b`,
        readme `lo .. hi` / `a, b`; '' for none."""
        if self.range:
            lo, hi = self.range
            return {"help": f"[{lo}..{hi}]", "yaml": f"range {lo}..{hi}", "readme": f"{lo} .. {hi}"}[style]
        if self.choices:
            return {"help": "{" + "|".join(self.choices) + "}", "yaml": f"one of: {', '.join(self.choices)}",
                    "readme": ", ".join(self.choices)}[style]
        return ""

    def help_line(self) -> str:
        """This parameter's line in --help."""
        limits = self.limits("help")
        return f"  {self.name:<33} {self.default!r:<21} {self.description}" + (f" {limits}" if limits else "")

    def yaml_value(self) -> str:
        if isinstance(self.default, bool):
            return str(self.default).lower()
        if isinstance(self.default, str):
            return self.default if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_./-]*", self.default) \
                and self.default.lower() not in ("true", "false", "yes", "no", "on", "off", "null") \
                else '"' + self.default.replace("\\", "\\\\").replace('"', '\\"') + '"'
        return repr(self.default)


TRACKING_HELP = {
    "gain": "fraction of the registered move applied per observation",
    "height_passes": "global fits per observation before the local ones: each body's vertical move, linear in "
                     "height (a lift and a stretch), moves its occluded particles too (0: off)",
    "iterations": "registration iterations per observation (coarse to fine)",
    "coarse_spacings": "length scale of the first iteration, in particle spacings",
    "support_spacings": "only particles this near an observed point move (spacings), less the farther they are; "
                        "occluded parts beyond it keep the prediction",
    "reach_spacings": "an observed point farther than this from every particle is ignored as an outlier (spacings)",
    "max_correction_spacings": "largest move of a particle per observation (spacings)",
    "velocity_gain": "fraction of move / time since the last correction added to the velocities",
    "reinit_spacings": "observed points this far (mean, spacings) from the particles count toward a "
                       "re-initialisation",
    "reinit_after": "that many such observations in a row re-initialise the twin from the observation (0: never)",
}
_SPEC = (
    Param("checkpoint", DEFAULT_CHECKPOINT, "shipped checkpoint name or path to a .pt file", non_empty=True),
    Param("scene", DEFAULT_SCENE, "initial state and geometry: a rosbag2 folder or .mcap (frame 0), a shipped bag "
          "name, or a config/scenes name/file (simulated by the teacher: slow)", non_empty=True),
    Param("rate_hz", 60.0, "timer rate: each tick steps the twin (in steps of the model's dt) up to the clock; on "
          "the wall clock it also steps as soon as a step falls due or a pose arrives", range=(0.1, 1000.0)),
    Param("frame_id", "world", "frame of published clouds; inputs with another non-empty frame_id are rejected",
          non_empty=True),
    Param("device", "cpu", "torch device for the model", choices=("cpu", "cuda"), check=_cuda_available),
    Param("precision", "auto", "GEMM precision: auto = bf16 on a CPU with AMX/AVX512-BF16, else fp32",
          choices=("auto", "fp32", "bf16"), check=_bf16_supported),
    Param("torch_threads", 1, "torch intra-op threads (0 = torch's default); 1 is fastest for small scenes and "
          "on a busy CPU", range=(0, 256)),
    Param("max_particles", 20000, "largest scene / observed cloud accepted", range=(1, 10_000_000)),
    Param("publish_velocities", True, "add vx vy vz fields to published clouds"),
    Param("input_timeout_s", 0.5, "inputs older than this are held still (reported as stale)",
          range=(0.001, 3600.0)),
    Param("max_lag_s", 0.5, "a twin further behind the clock than this (a model slower than real time) jumps to "
          "the clock: lower = fresher clouds, more jumps", range=(0.05, 3600.0)),
    Param("preview_max_steps", 600, "longest preview plan accepted, in model steps", range=(1, 100_000)),
    Param("preview_worker", True, "roll previews out in a worker process (another core; the live twin keeps its "
          "pace); false, or until the worker is up: on a node thread"),
    Param("voxelise_initial_state", False, "~/initial_state clouds are a sensor's: one particle per occupied "
          "voxel of the model's spacing (false: one point per particle)"),
    Param("tracking", True, "correct the twin with the clouds on ~/observed_particles (false: ignore them)"),
    Param("observed_material", "", "material name of observed clouds without a material field ('' = any)"),
    # tracking_<field> for each TrackingConfig field: the defaults and ranges live there
    *(Param(f"tracking_{name}", getattr(TrackingConfig(), name), text, range=TrackingConfig.RANGES[name])
      for name, text in TRACKING_HELP.items()),
)
PARAMETERS: dict[str, Param] = {p.name: p for p in _SPEC}
DEFAULTS = {p.name: p.default for p in _SPEC}
RELOAD = ("checkpoint", "scene", "device", "precision")
WORKER = RELOAD + ("torch_threads", "preview_worker")   # a change restarts the preview worker

USAGE = f"""usage: ros2 run tie_ros predictor [--ros-args --params-file config/predictor.yaml -p NAME:=VALUE ...]

TIE+ particle digital twin: steps a learned simulator at the model's dt following the
latest gripper/container poses and publishes the predicted particles.

parameters (node "{NODE_NAME}"):
""" + "\n".join(p.help_line() for p in _SPEC) + f"""
  {'use_sim_time':<33} {False!r:<21} {USE_SIM_TIME_HELP}

topics (relative names, remappable):
  in  gripper_poses        geometry_msgs/PoseArray       one pose per gripper, scene order (sensor-data QoS)
  in  container_pose       geometry_msgs/PoseStamped     container frame pose (sensor-data QoS)
  in  ~/initial_state      sensor_msgs/PointCloud2       re-initialise from an observed cloud (x y z material [vx vy vz])
  in  ~/observed_particles sensor_msgs/PointCloud2       a camera's cloud (x y z [material]; any number of points):
                                                         corrects the twin at the next step (sensor-data QoS)
  in  ~/preview/plan       trajectory_msgs/MultiDOFJointTrajectory  planner "what if": joint_names = grippers
                                                         (+ optional "container"), one transform per joint per point
  out particles            sensor_msgs/PointCloud2       x y z [vx vy vz] float32 + material uint32; stamp = state time
  out ~/preview/particles  sensor_msgs/PointCloud2       one cloud per preview step, stamp = plan start + time_from_start
  out ~/preview/done       std_msgs/String               JSON {{ok, steps, elapsed_ms, start_stamp, last_stamp, reason}}:
                                                         ends every preview (the cloud stamped last_stamp was the last)
  out /diagnostics         diagnostic_msgs/DiagnosticArray  step time, rate, input ages, rejections, model, finiteness
  srv ~/reset              std_srvs/Trigger              back to the scene's initial state
"""


def predictor_yaml() -> str:
    """config/predictor.yaml: every parameter at its default, its description above it."""
    lines = ["# Parameters of the tie_ros predictor node (the defaults; every key is optional).",
             "#   ros2 run tie_ros predictor --ros-args --params-file config/predictor.yaml",
             "# Floating-point parameters must be written with a decimal point (rclpy types are strict).",
             "# Generated from tie_ros/ros/node_params.py: .venv/bin/python -m tie_ros.ros.node_params --write",
             f"{NODE_NAME}:", "  ros__parameters:"]
    for p in _SPEC:
        lines += textwrap.wrap(p.description, 100, initial_indent="    # ", subsequent_indent="    #   ")
        lines.append(f"    {p.name}: {p.yaml_value()}" + (f"   # {p.limits('yaml')}" if p.limits() else ""))
    return "\n".join(lines) + "\n"


def readme_table() -> str:
    """The README's markdown table of the parameters (what goes between the markers)."""
    def cell(text: str) -> str:
        return text.replace("|", "\\|")
    rows = ["| parameter | default | range | what it does |", "|---|---|---|---|"]
    rows += [f"| `{p.name}` | `{p.yaml_value()}` | {cell(p.limits('readme'))} | {cell(p.description)} |"
             for p in _SPEC]
    rows.append(f"| `use_sim_time` | `false` |  | ROS's own: {USE_SIM_TIME_HELP} |")
    return "\n".join(rows)


def readme_block(readme: str) -> str | None:
    """The text between the README's parameter markers, None without them."""
    match = re.search(re.escape(README_BEGIN) + r"\n(.*?)\n?" + re.escape(README_END), readme, flags=re.S)
    return None if match is None else match.group(1)


def validate_value(name: str, value) -> str | None:
    """Reason a parameter value is refused, or None."""
    return PARAMETERS[name].validate(value)


def merged_parameters(current: dict, changes) -> tuple[dict, str | None]:
    """(`current` with the (name, value) `changes` to known parameters, None) or (current,
    the first change's reason it is refused)."""
    new = dict(current)
    for name, value in changes:
        if name not in PARAMETERS:
            continue
        reason = validate_value(name, value)
        if reason:
            return current, reason
        new[name] = value
    return new, None


def needs_reload(old: dict, new: dict, num_particles: int) -> bool:
    """A parameter change that needs a new twin (model or scene, or a particle limit below the scene's)."""
    return any(new[k] != old[k] for k in RELOAD) or new["max_particles"] < num_particles


def tracking_config(p: dict) -> TrackingConfig:
    """The TrackingConfig of the node's tracking_* parameters (ValueError naming a bad one)."""
    return TrackingConfig(**{name: p[f"tracking_{name}"] for name in TRACKING_HELP})


def apply_live_settings(p: dict, twin) -> str | None:
    """Give `twin` the parameters it takes while running (input timeout, lag, particle
    limit, tracking), all or none: -> the reason they are refused, or None."""
    try:
        tracking = tracking_config(p)
    except ValueError as err:
        return str(err)
    if p["observed_material"] and p["observed_material"] not in twin.material_names:
        return (f"observed_material {p['observed_material']!r} is not a material of the model "
                f"({', '.join(twin.material_names)})")
    twin.tracker.config = tracking
    twin.input_timeout_s = float(p["input_timeout_s"])
    twin.max_lag_s = float(p["max_lag_s"])
    twin.max_particles = int(p["max_particles"])
    return None


def build(p: dict):
    """The Twin of parameters `p` (checkpoint, scene, device, precision, live settings);
    ValueError (CheckpointError, SceneError, a refused setting) says why not."""
    # twin_build loads the models and the bag reader: when the node builds, not for --help
    from tie_ros.runtime.twin_build import build_twin
    from tie_ros.sim.checkpoint import RuntimeOptions
    twin = build_twin(p["checkpoint"], p["scene"], RuntimeOptions(device=p["device"], precision=p["precision"]),
                      max_particles=p["max_particles"])   # a larger scene is refused here
    reason = apply_live_settings(p, twin)
    if reason:
        raise ValueError(reason)
    return twin


class LogThrottle:
    """At most one line per key per `period` seconds, with the count suppressed since."""

    def __init__(self, period: float):
        self.period = float(period)
        self._last: dict[str, list] = {}

    def line(self, key: str, text: str, now: float) -> str | None:
        """The line to log now, or None (suppressed and counted)."""
        last, suppressed = self._last.get(key, [-1e18, 0])
        if now - last < self.period:
            self._last[key] = [last, suppressed + 1]
            return None
        self._last[key] = [now, 0]
        return text + (f" (+{suppressed} similar suppressed)" if suppressed else "")


def diagnostics_summary(status: dict, halted: str, new_rejections: int, last_rejection: str,
                        now: float) -> tuple[str, str]:
    """(level ok|warn|error, message) of the twin's diagnostics status."""
    if halted:
        return "error", "state non-finite: not publishing; call ~/reset"
    if status["stale_inputs"] != "none":
        return "warn", f"inputs stale ({status['stale_inputs']}): holding them still"
    if new_rejections > 0:
        return "warn", f"{new_rejections} input(s) rejected: {last_rejection}"
    if now <= 0:
        return "warn", "waiting for /clock (use_sim_time)"
    return "ok", f"stepping at {status['achieved_rate_hz']} Hz, {status['step_time_ms_mean']} ms/step"


def write_generated(repo: Path = REPO) -> list[str]:
    """Rewrite config/predictor.yaml and the README's table (between its markers) from the spec."""
    written = []
    yaml_path = repo / "config" / "predictor.yaml"
    if yaml_path.read_text() != predictor_yaml():
        yaml_path.write_text(predictor_yaml())
        written.append(str(yaml_path))
    readme = repo / "README.md"
    text = readme.read_text()
    old = readme_block(text)
    if old is None:
        raise SystemExit(f"{readme}: no {README_BEGIN} ... {README_END} markers")
    if old != readme_table():
        begin = text.index(README_BEGIN) + len(README_BEGIN)
        readme.write_text(text[:begin] + "\n" + readme_table() + "\n" + text[text.index(README_END, begin):])
        written.append(str(readme))
    return written


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        print("\n".join(write_generated()) or "up to date")
    else:
        print({"--yaml": predictor_yaml, "--readme": readme_table}.get(sys.argv[1] if sys.argv[1:] else "",
                                                                        lambda: USAGE)())
