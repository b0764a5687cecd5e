"""The predictor node's interface as plain data and logic (no rclpy): its parameters
(defaults, ranges, help), their validation, --help, log throttling and the
diagnostics summary. node.py wires ROS to these; config/predictor.yaml and the tests
check against PARAMETERS."""
from __future__ import annotations

from tie_ros.sim.tracking import TrackingConfig

DEFAULT_CHECKPOINT = "rice_grip_tie_plus"   # shipped in tie_ros/checkpoints/
DEFAULT_SCENE = "rice_grip"                 # shipped bag bags/rice_grip (share/tie_ros/bags/)
NODE_NAME = "predictor"
LOG_THROTTLE_S = 5.0
DIAGNOSTICS_PERIOD_S = 1.0
PREVIEW_QUEUE_DEPTH = 256                   # reliable keep-last depth of ~/preview/particles
PLAN_QUEUE_DEPTH = 5                        # plans waiting for the preview thread (as the subscription's depth)

# name: (default, description, range (lo, hi) or choices or None)
PARAMETERS = {
    "checkpoint": (DEFAULT_CHECKPOINT, "shipped checkpoint name or path to a .pt file", None),
    "scene": (DEFAULT_SCENE, "initial state and geometry: a rosbag2 folder or .mcap (frame 0), a shipped bag "
              "name, or a config/scenes name/file (simulated by the teacher: slow)", None),
    "rate_hz": (60.0, "timer rate: each tick steps the twin (in steps of the model's dt) up to the clock; on the "
                "wall clock it also steps as soon as a step falls due or a pose arrives",
                (0.1, 1000.0)),
    "frame_id": ("world", "frame of published clouds; inputs with another non-empty frame_id are rejected", None),
    "device": ("cpu", "torch device for the model", ("cpu", "cuda")),
    "precision": ("auto", "GEMM precision: auto = bf16 on a CPU with AMX/AVX512-BF16, else fp32",
                  ("auto", "fp32", "bf16")),
    "torch_threads": (1, "torch intra-op threads (0 = torch's default); 1 is fastest for small scenes and on a "
                      "busy CPU", (0, 256)),
    "max_particles": (20000, "largest scene / observed cloud accepted", (1, 10_000_000)),
    "publish_velocities": (True, "add vx vy vz fields to published clouds", None),
    "input_timeout_s": (0.5, "inputs older than this are held still (reported as stale)", (0.001, 3600.0)),
    "max_lag_s": (0.5, "a twin further behind the clock than this (a model slower than real time) jumps to the "
                  "clock: lower = fresher clouds, more jumps", (0.05, 3600.0)),
    "preview_max_steps": (600, "longest preview plan accepted, in model steps", (1, 100_000)),
    "preview_worker": (True, "roll previews out in a worker process (another core; the live twin keeps its pace); "
                       "false, or until the worker is up: on a node thread", None),
    "voxelise_initial_state": (False, "~/initial_state clouds are a sensor's: one particle per occupied "
                               "voxel of the model's spacing (false: one point per particle)", None),
    "tracking": (True, "correct the twin with the clouds on ~/observed_particles (false: ignore them)", None),
    "observed_material": ("", "material name of observed clouds without a material field ('' = any)",
                          None),
}
# tracking_<field> for each TrackingConfig field: the defaults and ranges live there
TRACKING_HELP = {
    "gain": "fraction of the registered move applied per observation",
    "iterations": "registration iterations per observation (coarse to fine)",
    "coarse_spacings": "length scale of the first iteration, in particle spacings",
    "support_spacings": "only particles this near an observed point move (spacings): occluded parts keep the "
                        "prediction",
    "reach_spacings": "an observed point with no particle near pulls its nearest one from this far (spacings)",
    "max_correction_spacings": "largest move of a particle per observation (spacings)",
    "velocity_gain": "fraction of move / time since the last correction added to the velocities",
    "reinit_spacings": "observed points this far (mean, spacings) from the particles count toward a "
                       "re-initialisation",
    "reinit_after": "that many such observations in a row re-initialise the twin from the observation (0: never)",
}
_DEFAULT_TRACKING = TrackingConfig()
for _name, _help in TRACKING_HELP.items():
    PARAMETERS[f"tracking_{_name}"] = (getattr(_DEFAULT_TRACKING, _name), _help, TrackingConfig.RANGES[_name])
RELOAD = ("checkpoint", "scene", "device", "precision")
WORKER = RELOAD + ("torch_threads", "preview_worker")   # a change restarts the preview worker

USAGE = f"""usage: ros2 run tie_ros predictor [--ros-args --params-file config/predictor.yaml -p NAME:=VALUE ...]

TIE+ particle digital twin: steps a learned simulator at the model's dt following the
latest gripper/container poses and publishes the predicted particles.

parameters (node "{NODE_NAME}"):
""" + "\n".join(f"  {name:<33} {default!r:<21} {desc}" + (f" [{rng[0]}..{rng[1]}]" if isinstance(rng, tuple)
                 and not isinstance(rng[0], str) else f" {{{'|'.join(rng)}}}" if rng else "")
                 for name, (default, desc, rng) in PARAMETERS.items()) + """
  use_sim_time                      False                 follow /clock (replayed bags); a backwards jump resets the twin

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
  out ~/preview/done       std_msgs/String               JSON {ok, steps, elapsed_ms, start_stamp, last_stamp, reason}:
                                                         ends every preview (the cloud stamped last_stamp was the last)
  out /diagnostics         diagnostic_msgs/DiagnosticArray  step time, rate, input ages, rejections, model, finiteness
  srv ~/reset              std_srvs/Trigger              back to the scene's initial state
"""


def validate_value(name: str, value) -> str | None:
    """Reason a parameter value is refused, or None."""
    default, _desc, rng = PARAMETERS[name]
    if isinstance(default, bool):
        return None if isinstance(value, bool) else f"{name} must be a bool"
    if isinstance(default, str):
        if not isinstance(value, str):
            return f"{name} must be a string"
        if rng and value not in rng:
            return f"{name} must be one of {', '.join(rng)}, got {value!r}"
        if name in ("checkpoint", "scene", "frame_id") and not value.strip():
            return f"{name} must not be empty"
        if name == "precision" and value == "bf16":
            from tie_ros.sim.checkpoint import native_bf16
            if not native_bf16("cpu"):
                return "precision bf16 needs a CPU with AMX or AVX512-BF16 (this one has neither); use auto or fp32"
        if name == "device" and value == "cuda":
            import torch
            if not torch.cuda.is_available():
                return "device cuda requested but torch.cuda.is_available() is False"
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{name} must be a number"
    if isinstance(default, int) and not isinstance(value, int):
        return f"{name} must be an integer"
    if rng and not (rng[0] <= value <= rng[1]):
        return f"{name}={value} is outside [{rng[0]}, {rng[1]}]"
    return None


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
