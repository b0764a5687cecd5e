"""Building a Twin: a checkpoint and a scene (a bag, a shipped bag name or a teacher
scene config) checked against each other."""
from __future__ import annotations

from pathlib import Path

from tie_ros.data import scenes
from tie_ros.data.bags import read_episode
from tie_ros.runtime.twin import DEFAULT_MAX_PARTICLES, SceneError, Twin
from tie_ros.sim.checkpoint import Checkpoint, RuntimeOptions


def episode_for_scene(scene: str):
    """(Episode with at least frame 0, label) for a bag path, a shipped bag name, or a
    config/scenes name/file (the teacher simulates the first frames: slow)."""
    path = Path(scene)
    looks_like_path = path.parent != Path(".") or path.suffix != ""
    if looks_like_path and not path.exists():
        raise SceneError(f"scene not found: {path} (a rosbag2 folder, a .mcap file, a shipped bag name "
                         "or a config/scenes name)")
    candidates = [path] if looks_like_path else [d / scene for d in shipped_bag_dirs()]
    for c in candidates:
        if c.exists() and (c.is_dir() or c.suffix == ".mcap"):
            try:
                episode, _report = read_episode(c)
            except Exception as err:  # noqa: BLE001 - bag readers raise many types
                raise SceneError(f"scene bag {c} is not readable: {err}") from None
            return episode, str(c)
    if path.suffix in ("", ".yaml", ".yml"):
        try:
            cfg = scenes.load_scene(scene)
        except Exception as err:  # noqa: BLE001
            raise SceneError(f"scene {scene!r} is neither a bag nor a scene config: {err}") from None
        try:
            return scenes.simulate(cfg, seed=0, num_frames=2), f"{scene} (teacher, seed 0)"
        except Exception as err:  # noqa: BLE001 - the teacher raises many types
            raise SceneError(f"scene {scene!r}: the teacher simulation failed: {type(err).__name__}: {err}") from None
    raise SceneError(f"scene {scene!r} not found (a rosbag2 folder, a .mcap file, a shipped bag name "
                     "or a config/scenes name)")


def shipped_bag_dirs() -> list[Path]:
    dirs = []
    try:   # ament_index_python only inside a sourced ROS workspace
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory("tie_ros")) / "bags")
    except Exception:  # noqa: BLE001 - not in a sourced workspace
        pass
    return dirs + [Path(__file__).resolve().parents[2] / "bags"]


NODE_OPTIONS = RuntimeOptions(precision="auto")   # the node's defaults: cpu, bf16 where native


def build_twin(checkpoint: str, scene: str, options: RuntimeOptions = NODE_OPTIONS, **twin_options) -> Twin:
    """Load a checkpoint (CheckpointError) and a scene (SceneError), check they match,
    and return the Twin at the scene's first frame, its model run with `options`."""
    ckpt = Checkpoint.load(checkpoint)
    episode, label = episode_for_scene(scene)
    return twin_from_episode(ckpt, episode, scene_name=label, model_name=ckpt.name, options=options, **twin_options)


def twin_from_episode(ckpt, episode, scene_name: str = "", model_name: str = "",
                      options: RuntimeOptions = NODE_OPTIONS, **twin_options) -> Twin:
    """A Twin of a loaded checkpoint.Checkpoint at the episode's first frame (SceneError
    where the scene does not fit it)."""
    known = ckpt.material_names
    missing = [m.name for m in episode.materials if m.name not in known]
    if missing:
        raise SceneError(f"scene {scene_name} has material(s) {', '.join(missing)} the checkpoint does not know "
                         f"(it knows {', '.join(known)})")
    max_particles = twin_options.get("max_particles", DEFAULT_MAX_PARTICLES)
    if episode.num_particles > max_particles:
        raise SceneError(f"scene {scene_name} has {episode.num_particles} particles > max_particles {max_particles}")
    if episode.num_particles == 0:
        raise SceneError(f"scene {scene_name} has no particles")
    sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes, options)
    state = sim.initial_state(episode, 0)
    names = [g.name for g in episode.gripper_shapes]
    # one throw-away step: compiles (or loads) the inference kernels and sizes the
    # GEMMs now, not on the first live step
    sim.predict_velocities(state, state.container_pose, state.gripper_poses)
    return Twin(sim, state, gripper_names=names, scene_name=scene_name, model_name=model_name, **twin_options)
