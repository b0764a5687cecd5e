"""Scene descriptions: what a bag's clouds and poses cannot say by themselves.

One schema, two carriers: a YAML file a user writes by hand (``bag2data --scene FILE``)
and the text on ``/tie_ros/scene_info`` (JSON or YAML; what ``write_episode_bag`` puts
there, ``Episode.info()``, is a valid scene).  ``bag2data --scene-template`` prints
:data:`TEMPLATE`, every key with its meaning; docs/flex.md walks through an example.

Everything in a scene is in the bag's own frame and units: ``up_axis`` and ``scale``
say how to turn them into ROS's (z up, metres), and the reader applies that to the
clouds, the poses, the walls and the spacing alike.

Every problem raises :class:`SceneError` (a ``ValueError``): one line naming the file,
the key (``materials[1].kind``) and the fix.
"""
from __future__ import annotations

import difflib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from tie_ros.core.episode import MATERIAL_KINDS, BoxShape, Material
from tie_ros.core.kinematics import quat_multiply, quat_to_matrix

IDENTITY = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
KIND_HINT = "fluid (flows: water), plastic (deforms and stays deformed: dough, sand), rigid (moves as one body: a cube)"
_S = float(np.sqrt(0.5))
# rotation taking the data's up axis to +z (ROS, REP 103), as [qx, qy, qz, qw]
UP_AXES = {"z": [0.0, 0.0, 0.0, 1.0], "y": [_S, 0.0, 0.0, _S], "x": [0.0, -_S, 0.0, _S],
           "-z": [1.0, 0.0, 0.0, 0.0], "-y": [-_S, 0.0, 0.0, _S], "-x": [0.0, _S, 0.0, _S]}

TOP_KEYS = ("version", "domain", "dt", "spacing", "up_axis", "scale", "materials", "particle_material",
            "container_walls", "container_pose", "gripper_shapes", "start_time", "num_frames", "num_particles",
            "meta")
MATERIAL_KEYS = ("name", "kind", "indices", "field", "value", "values")
BOX_KEYS = ("name", "half_extents", "offset")
POSE_KEYS = ("topic", "index", "fixed")

TEMPLATE = """\
# tie_ros scene description (bag2data --scene FILE; the same keys, as JSON or YAML,
# may travel in the bag on /tie_ros/scene_info).  Lengths are in the bag's units and
# frame; up_axis and scale turn them into metres, z up.
version: 1
domain: MyScene            # free text, stored with the dataset
dt: 1/60                   # seconds per frame, a number or a fraction (leave out: from the cloud stamps)
spacing: 0.025             # particle spacing (leave out: estimated from the first frame)
up_axis: z                 # which axis of the data points up: x, y, z, -x, -y or -z (FleX: y)
scale: 1.0                 # multiply lengths by this to get metres (millimetres: 0.001)
materials:                 # one entry per material; each point belongs to exactly one
  - name: water            # the name a checkpoint knows it by (shipped BoxBath: water, rigid)
    kind: fluid            # fluid | plastic | rigid
    indices: rest          # every point no other material claims
  - name: rigid
    kind: rigid
    indices: "0:64"        # point indices: "a:b" ranges (b excluded, "a:" to the end), commas between
  # or by a per-point field of the PointCloud2:   field: label   value: 2   (or values: [2, 3])
container_pose:            # pose of the frame the walls are given in
  fixed: [0, 0, 0, 0, 0, 0, 1]   # x y z qx qy qz qw; or  topic: /container_pose  (PoseStamped,
                                 # or a PoseArray with  index: k)
container_walls:           # solid boxes, relative to the container pose
  - name: floor
    half_extents: [0.35, 0.15, 0.025]
    offset: [0, 0, -0.025, 0, 0, 0, 1]   # x y z qx qy qz qw (or just x y z)
gripper_shapes:            # kinematic boxes with their own pose each; [] when there are none
  - name: finger_left
    half_extents: [0.025, 0.2, 0.12]
    pose: {topic: /gripper_poses, index: 0}   # PoseArray index k, a PoseStamped topic, or fixed: [...]
meta: {}                   # anything else to keep with the episode (meta.radius: interaction radius, m)
"""


class SceneError(ValueError):
    """A scene description that cannot be used; the message is one line."""


@dataclass
class PoseSource:
    """Where a pose comes from: a topic (PoseStamped, or PoseArray element `index`) or fixed."""
    topic: str | None = None
    index: int | None = None
    fixed: list[float] | None = None


@dataclass
class MaterialSpec:
    material: Material
    ranges: list[tuple[int, int | None]] | None = None   # half-open point ranges, stop None: to the end
    rest: bool = False
    field: str | None = None
    values: list[float] | None = None

    @property
    def selects(self) -> bool:
        return self.rest or self.ranges is not None or self.field is not None


@dataclass
class Gripper:
    shape: BoxShape
    pose: PoseSource | None = None   # None: element k of the default gripper PoseArray topic


@dataclass
class Scene:
    where: str
    materials: list[MaterialSpec]
    domain: str | None = None
    dt: float | None = None
    spacing: float | None = None
    up_axis: str = "z"
    scale: float = 1.0
    particle_material: np.ndarray | None = None
    container_walls: list[BoxShape] = field(default_factory=list)
    container_pose: PoseSource | None = None
    grippers: list[Gripper] = field(default_factory=list)
    start_time: float | None = None
    num_frames: int | None = None
    num_particles: int | None = None
    meta: dict = field(default_factory=dict)

    @property
    def identity_frame(self) -> bool:
        return self.up_axis == "z" and self.scale == 1.0

    def fields_needed(self) -> list[str]:
        return sorted({m.field for m in self.materials if m.field})

    def labels(self, n: int, fields: dict[str, np.ndarray], cloud_labels: np.ndarray | None) -> np.ndarray:
        """Material index per point from the selectors, the listed labels or the cloud's own."""
        if self.particle_material is not None:
            if len(self.particle_material) != n:
                raise SceneError(f"{self.where}: particle_material lists {len(self.particle_material)} points, "
                                 f"the cloud has {n}; fix the list or drop it and select points per material")
            return self.particle_material
        if not any(m.selects for m in self.materials):
            return self._cloud_labels(n, cloud_labels)
        label = np.full(n, -1, dtype=np.int32)
        for k, spec in enumerate(self.materials):
            if spec.rest:
                continue
            mine = self._members(k, spec, n, fields)
            clash = mine & (label >= 0)
            if clash.any():
                first = int(np.flatnonzero(clash)[0])
                raise SceneError(f"{self.where}: point {first} (and {int(clash.sum()) - 1} more) belongs to both "
                                 f"materials[{label[first]}] and materials[{k}]; make their selections disjoint")
            label[mine] = k
        rest = [k for k, s in enumerate(self.materials) if s.rest]
        label[label < 0] = rest[0] if rest else -1
        if (label < 0).any():
            free = np.flatnonzero(label < 0)
            raise SceneError(f"{self.where}: {len(free)} point(s) (first: {free[0]}) belong to no material; widen a "
                             f"material's indices/values or give one material `indices: rest`")
        return label

    def _members(self, k: int, spec: MaterialSpec, n: int, fields: dict[str, np.ndarray]) -> np.ndarray:
        mine = np.zeros(n, dtype=bool)
        if spec.ranges is not None:
            for start, stop in spec.ranges:
                if start >= n or (stop is not None and stop > n):
                    span = f"{start}:{'' if stop is None else stop}"
                    raise SceneError(f"{self.where}: materials[{k}].indices: range {span} goes past the cloud's "
                                     f"{n} points; fix the range")
                mine[start:stop] = True
            return mine
        values = fields[spec.field]
        mine = np.isin(values, spec.values)
        if not mine.any():
            seen = ", ".join(f"{v:g}" for v in np.unique(values)[:10])
            raise SceneError(f"{self.where}: materials[{k}]: no point has {spec.field} in {spec.values} "
                             f"(the cloud has {seen}); fix the value(s)")
        return mine

    def _cloud_labels(self, n: int, cloud_labels: np.ndarray | None) -> np.ndarray:
        if cloud_labels is None:
            if len(self.materials) == 1:
                return np.zeros(n, dtype=np.int32)
            raise SceneError(f"{self.where}: materials: {len(self.materials)} materials but neither selects its "
                             f"points and the cloud has no 'material' field; give each `indices:` or "
                             f"`field:` and `value:`")
        if n and cloud_labels.max() >= len(self.materials):
            raise SceneError(f"{self.where}: the cloud's material labels go up to {int(cloud_labels.max())} but "
                             f"materials lists {len(self.materials)}; list one material per label, in label order")
        return cloud_labels.astype(np.int32)


# --------------------------------------------------------------------------- parsing

def load_scene_file(path: str | Path) -> Scene:
    """Read and validate a scene YAML (or JSON) file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise SceneError(f"{path}: cannot read the scene file ({err.strerror or err}); check the path") from None
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a text file; give the scene YAML (bag2data --scene-template)") from None
    return scene_from_text(text, str(path))


def scene_from_text(text: str, where: str) -> Scene:
    """A scene from JSON (what write_episode_bag stores) or YAML text."""
    try:
        data = json.loads(text)
    except ValueError:
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            problem = getattr(err, "problem", None) or type(err).__name__
            raise SceneError(f"{where}: not valid YAML{at} ({problem}); check the indentation and quoting there "
                             f"(template: bag2data --scene-template)") from None
    return parse_scene(data, where)


def _fail(where: str, key: str, problem: str, fix: str) -> SceneError:
    return SceneError(f"{where}: {key}: {problem}; {fix}")


def _check_keys(data, allowed, where: str, key: str) -> dict:
    if not isinstance(data, dict):
        raise _fail(where, key or "scene", f"expected a mapping of keys, got {type(data).__name__} {data!r:.60}",
                    "see bag2data --scene-template")
    for name in data:
        if name not in allowed:
            close = difflib.get_close_matches(str(name), allowed, n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"valid keys: {', '.join(allowed)}"
            raise _fail(where, f"{key}.{name}" if key else str(name), "unknown key", hint)
    return data


def _number(value, where, key, positive=False, minimum=None) -> float:
    if isinstance(value, str):   # YAML 1.1 reads 5e-2 (no dot) as a string
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise _fail(where, key, f"expected a number, got {value!r}", "write a plain number such as 0.025")
    if positive and value <= 0:
        raise _fail(where, key, f"must be positive, got {value}", "give a value above 0")
    if minimum is not None and value < minimum:
        raise _fail(where, key, f"must be at least {minimum}, got {value}", f"give a value of {minimum} or more")
    return float(value)


def _vector(value, where, key, sizes, what) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) not in sizes:
        raise _fail(where, key, f"expected {what}, got {value!r}",
                    f"write it as a list of {' or '.join(map(str, sizes))} numbers")
    return [_number(v, where, f"{key}[{i}]") for i, v in enumerate(value)]


def _pose7(value, where, key) -> list[float]:
    """x y z [qx qy qz qw]; a quaternion must be (close to) unit length."""
    pose = _vector(value, where, key, (3, 7), "a pose [x, y, z, qx, qy, qz, qw] or a position [x, y, z]")
    if len(pose) == 3:
        return pose + [0.0, 0.0, 0.0, 1.0]
    norm = float(np.linalg.norm(pose[3:]))
    if abs(norm - 1.0) > 1e-3:
        raise _fail(where, key, f"quaternion {pose[3:]} has length {norm:.4g}",
                    "give a unit quaternion in ROS order qx qy qz qw (identity: 0, 0, 0, 1)")
    return pose


def _text(value, where, key) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(where, key, f"expected a non-empty string, got {value!r}", "quote it if it looks like a number")
    return value


def _box(data, where, key, default_name, extra=()) -> BoxShape:
    _check_keys(data, BOX_KEYS + tuple(extra), where, key)
    if "half_extents" not in data:
        raise _fail(where, key, "missing half_extents", "give the box's half sizes along its x, y, z: [hx, hy, hz]")
    half = _vector(data["half_extents"], where, f"{key}.half_extents", (3,), "3 half sizes [hx, hy, hz]")
    if min(half) < 0:
        raise _fail(where, f"{key}.half_extents", f"negative size in {half}", "half sizes are >= 0")
    offset = _pose7(data.get("offset", IDENTITY), where, f"{key}.offset")
    return BoxShape(_text(data.get("name", default_name), where, f"{key}.name"), half, offset)


def _pose_source(data, where, key) -> PoseSource:
    _check_keys(data, POSE_KEYS, where, key)
    if ("topic" in data) == ("fixed" in data):
        raise _fail(where, key, "needs exactly one of topic or fixed",
                    "write  topic: /name  (PoseStamped or PoseArray)  or  fixed: [x, y, z, qx, qy, qz, qw]")
    if "fixed" in data:
        if "index" in data:
            raise _fail(where, f"{key}.index", "only applies to a topic", "drop it or give a topic")
        return PoseSource(fixed=_pose7(data["fixed"], where, f"{key}.fixed"))
    index = data.get("index")
    if index is not None and (isinstance(index, bool) or not isinstance(index, int) or index < 0):
        raise _fail(where, f"{key}.index", f"expected a pose index 0, 1, ..., got {index!r}",
                    "give the pose's position in the PoseArray")
    return PoseSource(topic=_text(data["topic"], where, f"{key}.topic"), index=index)


def _ranges(value, where, key) -> tuple[list[tuple[int, int | None]] | None, bool]:
    """'rest', "a:b, c:d, e", or [[a, b], ...] -> (half-open ranges, rest)."""
    if value == "rest":
        return None, True
    fix = 'write ranges as "0:64, 100:" (start:stop, stop excluded, empty stop: to the end), or rest'
    out = []
    if isinstance(value, str):
        for part in value.split(","):
            bits = [b.strip() for b in part.split(":")]
            try:
                if len(bits) == 1:
                    out.append((int(bits[0]), int(bits[0]) + 1))
                elif len(bits) == 2:
                    out.append((int(bits[0] or 0), int(bits[1]) if bits[1] else None))
                else:
                    raise ValueError
            except ValueError:
                raise _fail(where, key, f"cannot read {part.strip()!r}", fix) from None
    elif isinstance(value, list) and value and all(isinstance(r, list) and len(r) == 2 for r in value):
        for r in value:
            if not all(isinstance(v, int) and not isinstance(v, bool) for v in r):
                raise _fail(where, key, f"range {r} is not two integers", fix)
            out.append((r[0], r[1]))
    else:
        raise _fail(where, key, f"cannot read {value!r}", fix)
    for start, stop in out:
        if start < 0 or (stop is not None and stop <= start):
            raise _fail(where, key, f"range {start}:{'' if stop is None else stop} is empty or negative", fix)
    return out, False


def _material(data, where, key) -> MaterialSpec:
    _check_keys(data, MATERIAL_KEYS, where, key)
    if "name" not in data:
        raise _fail(where, key, "missing name", "give the name the model knows it by, e.g. name: water")
    name = _text(data["name"], where, f"{key}.name")
    kind = data.get("kind")
    if kind not in MATERIAL_KINDS:
        problem = "missing kind" if kind is None else f"{kind!r} is not a material kind"
        raise _fail(where, f"{key}.kind", problem, f"use one of {KIND_HINT}")
    spec = MaterialSpec(Material(name, kind))
    chosen = [k for k in ("indices", "field") if k in data]
    if len(chosen) > 1:
        raise _fail(where, key, "has both indices and field", "select its points one way")
    if "indices" in data:
        spec.ranges, spec.rest = _ranges(data["indices"], where, f"{key}.indices")
    has_values = [k for k in ("value", "values") if k in data]
    if "field" in data:
        spec.field = _text(data["field"], where, f"{key}.field")
        if len(has_values) != 1:
            raise _fail(where, key, "field needs exactly one of value or values", "e.g.  field: label  value: 2")
        raw = data[has_values[0]]
        raw = raw if has_values[0] == "values" else [raw]
        if not isinstance(raw, list) or not raw:
            raise _fail(where, f"{key}.values", f"expected a list of numbers, got {raw!r}", "e.g. values: [2, 3]")
        spec.values = [_number(v, where, f"{key}.{has_values[0]}") for v in raw]
    elif has_values:
        raise _fail(where, f"{key}.{has_values[0]}", "needs a field", "say which cloud field holds it: field: label")
    return spec


def _materials(value, where) -> list[MaterialSpec]:
    if not isinstance(value, list) or not value:
        raise _fail(where, "materials", f"expected a list with one entry per material, got {value!r:.60}",
                    "see bag2data --scene-template")
    specs = [_material(m, where, f"materials[{k}]") for k, m in enumerate(value)]
    names = [s.material.name for s in specs]
    for k, name in enumerate(names):
        if name in names[:k]:
            raise _fail(where, f"materials[{k}].name", f"{name!r} appears twice", "give each material its own name")
    rest = [k for k, s in enumerate(specs) if s.rest]
    if len(rest) > 1:
        raise _fail(where, f"materials[{rest[1]}].indices", "a second `rest`", "only one material can take the rest")
    if any(s.selects for s in specs) and not all(s.selects for s in specs):
        k = next(k for k, s in enumerate(specs) if not s.selects)
        raise _fail(where, f"materials[{k}]", "says nothing about its points while others do",
                    "give it indices, field/value, or indices: rest")
    return specs


def _labels_list(value, where, n_materials) -> np.ndarray:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise _fail(where, "particle_material", "expected a list of integer material indices",
                    "or drop it and select points per material (materials[].indices)")
    labels = np.asarray(value, dtype=np.int32)
    if len(labels) and (labels.min() < 0 or labels.max() >= n_materials):
        raise _fail(where, "particle_material", f"labels must be 0..{n_materials - 1}, found "
                    f"{labels.min()}..{labels.max()}", "one label per point, indexing materials")
    return labels


def parse_scene(data, where: str) -> Scene:
    """Validate a scene mapping (a parsed file or scene info text)."""
    data = _check_keys(data, TOP_KEYS, where, "")
    if data.get("version", 1) != 1:
        raise _fail(where, "version", f"this tie_ros reads version 1, got {data['version']!r}", "write version: 1")
    if "materials" not in data:
        raise _fail(where, "materials", "missing", "list the materials (name, kind, which points) as in "
                                                   "bag2data --scene-template")
    materials = _materials(data["materials"], where)
    scene = Scene(where=where, materials=materials)
    if "particle_material" in data:
        if any(m.selects for m in materials):
            raise _fail(where, "particle_material", "given while materials select their points too", "keep one")
        scene.particle_material = _labels_list(data["particle_material"], where, len(materials))
    if data.get("domain") is not None:
        scene.domain = _text(str(data["domain"]), where, "domain")
    if isinstance(data.get("dt"), str):
        data = dict(data, dt=_fraction(data["dt"], where))
    for key in ("dt", "spacing", "scale"):
        if data.get(key) is not None:
            setattr(scene, key, _number(data[key], where, key, positive=True))
    up = data.get("up_axis", "z")
    if up not in UP_AXES:
        raise _fail(where, "up_axis", f"{up!r} is not an axis", f"use one of {', '.join(UP_AXES)} (FleX and Unity: y)")
    scene.up_axis = up
    scene.container_walls = [_box(w, where, f"container_walls[{k}]", f"wall_{k}")
                             for k, w in enumerate(_list(data.get("container_walls"), where, "container_walls"))]
    if data.get("container_pose") is not None:
        scene.container_pose = _pose_source(data["container_pose"], where, "container_pose")
    for k, g in enumerate(_list(data.get("gripper_shapes"), where, "gripper_shapes")):
        box = _box(g, where, f"gripper_shapes[{k}]", f"gripper_{k}", extra=("pose",))
        pose = _pose_source(g["pose"], where, f"gripper_shapes[{k}].pose") if g.get("pose") is not None else None
        scene.grippers.append(Gripper(box, pose))
    if data.get("start_time") is not None:
        scene.start_time = _number(data["start_time"], where, "start_time")
    for key in ("num_frames", "num_particles"):
        if data.get(key) is not None:
            setattr(scene, key, int(_number(data[key], where, key, minimum=0)))
    meta = data.get("meta") or {}
    if not isinstance(meta, dict):
        raise _fail(where, "meta", f"expected a mapping, got {meta!r:.60}", "write meta: {key: value, ...} or drop it")
    scene.meta = dict(meta)
    return scene


def _fraction(text: str, where: str) -> float:
    """'1/60' -> 0.01666..."""
    try:
        top, _, bottom = text.partition("/")
        return float(top) / float(bottom or 1)
    except (ValueError, ZeroDivisionError):
        raise _fail(where, "dt", f"cannot read {text!r}", "write seconds per frame: 0.0166667 or 1/60") from None


def _list(value, where, key) -> list:
    if value is None:
        return []
    if not isinstance(value, list):
        raise _fail(where, key, f"expected a list, got {value!r:.60}", "write [] for none, or one entry per box")
    return value


# --------------------------------------------------------------------------- frames

def frame_rotation(up_axis: str) -> tuple[np.ndarray, np.ndarray]:
    """(3x3 matrix, quaternion) turning the data's axes into z-up ones; exact (a signed permutation)."""
    q = np.asarray(UP_AXES[up_axis], dtype=np.float64)
    return np.round(quat_to_matrix(q)), q


def convert_poses(poses: np.ndarray, up_axis: str, scale: float) -> np.ndarray:
    """(..., 7) poses in the data frame -> world: position s R t, orientation q_R q q_R^-1.
    The conjugation keeps offsets of child boxes valid when they are converted the same way."""
    rot, q = frame_rotation(up_axis)
    poses = np.asarray(poses, dtype=np.float64)
    out = np.empty_like(poses)
    out[..., :3] = scale * poses[..., :3] @ rot.T
    inverse = q * np.array([-1.0, -1.0, -1.0, 1.0])
    out[..., 3:] = np.round(quat_multiply(quat_multiply(q, poses[..., 3:]), inverse), 12)  # exact for 90 degree turns
    return out


def convert_box(box: BoxShape, up_axis: str, scale: float) -> BoxShape:
    rot, _ = frame_rotation(up_axis)
    half = np.abs(rot) @ np.asarray(box.half_extents, dtype=np.float64) * scale
    offset = convert_poses(np.asarray(box.offset), up_axis, scale)
    return BoxShape(box.name, [float(h) for h in half], [float(v) for v in offset])


def convert_vectors(values: np.ndarray, up_axis: str, scale: float) -> np.ndarray:
    rot, _ = frame_rotation(up_axis)
    return (scale * values.astype(np.float64) @ rot.T).astype(values.dtype)
