"""Scene descriptions: the YAML file (bag2data --scene), the same schema on
/tie_ros/scene_info, frame conversion (up axis, scale), point selection, pose topics,
one-line errors naming the key, and the checkpoint compatibility checks."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml
from conftest import episode_items, make_episode, write_raw_bag

from tie_ros.data import bag2data
from tie_ros.sim.checkpoint import Checkpoint
from tie_ros.tools import evaluate
from tie_ros.data.bags import BagError, ReadOptions, read_episode, typestore
from tie_ros.core.cloud import make_cloud
from tie_ros.data.dataset import load_dataset
from tie_ros.core.episode import Material
from tie_ros.core.kinematics import quat_multiply, transform_points
from tie_ros.data.scene_file import (TEMPLATE, SceneError, convert_poses, convert_vectors, load_scene_file, parse_scene,
                                scene_from_text)

MM = 0.001   # the foreign recorder writes millimetres, y up


def to_data_frame(points):
    """World (z up, m) -> the foreign frame (y up, mm): the inverse of up_axis y, scale 0.001."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1) / MM


def pose_to_data_frame(pose):
    """Inverse of convert_poses(.., 'y', MM) for one pose (translation and conjugated rotation)."""
    s = np.sqrt(0.5)
    q_inv = np.array([-s, 0, 0, s])
    q = quat_multiply(quat_multiply(q_inv, pose[3:]), q_inv * [-1, -1, -1, 1])
    return [float(v) for v in to_data_frame(pose[:3])] + [float(v) for v in q]


def foreign_bag(path, episode, *, label_field="segment"):
    """A bag as another recorder writes it: y-up millimetre clouds with the material in a
    float field `segment` (10 = dough, 20 = water), one PoseStamped per gripper on its own
    topic, no container topic, no scene info."""
    T = typestore().types
    items = []
    for topic, msgtype, ns, msg in episode_items(episode):
        k = round((ns / 1e9 - episode.start_time) / episode.dt)
        if topic == "/particles_gt":
            labels = np.where(episode.particle_material == 0, 10, 20)
            msg = make_cloud(T[msgtype], T["sensor_msgs/msg/PointField"], msg.header,
                             to_data_frame(episode.positions[k]), to_data_frame(episode.velocities[k]), labels)
            msg = dataclasses.replace(msg, fields=[dataclasses.replace(f, name=label_field) if f.name == "material"
                                                   else f for f in msg.fields])
            items.append([topic, msgtype, ns, msg])
        elif topic == "/gripper_poses":
            for g, pose in enumerate(episode.gripper_poses[k]):
                p = pose_to_data_frame(pose)
                ros = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=p[3], y=p[4], z=p[5], w=p[6]))
                items.append([f"/robot/finger_{g}", "geometry_msgs/msg/PoseStamped", ns,
                              T["geometry_msgs/msg/PoseStamped"](header=msg.header, pose=ros)])
        elif topic == "/clock":
            items.append([topic, msgtype, ns, msg])
    return write_raw_bag(path, items)


def foreign_scene(episode) -> dict:
    """The hand-written scene for foreign_bag(episode): everything in the bag's frame and units."""
    def box(b):
        offset = pose_to_data_frame(np.asarray(b.offset))
        half = np.asarray(b.half_extents)[[0, 2, 1]] / MM
        return {"name": b.name, "half_extents": half.tolist(), "offset": offset}
    return {
        "domain": "RiceGrip", "dt": episode.dt, "spacing": episode.spacing / MM, "up_axis": "y", "scale": MM,
        "materials": [{"name": "dough", "kind": "plastic", "field": "segment", "value": 10},
                      {"name": "water", "kind": "fluid", "field": "segment", "values": [20]}],
        "container_pose": {"fixed": [0, 0, 0, 0, 0, 0, 1]},
        "container_walls": [box(w) for w in episode.container_walls],
        "gripper_shapes": [dict(box(g), pose={"topic": f"/robot/finger_{k}"})
                           for k, g in enumerate(episode.gripper_shapes)],
    }


def write_scene(path, scene: dict):
    path.write_text(yaml.safe_dump(scene, sort_keys=False))
    return path


@pytest.fixture
def episode():
    ep = make_episode(frames=5, particles=30)
    ep.container_poses[:] = [0, 0, 0, 0, 0, 0, 1]   # the foreign scene's container is fixed
    return ep


def test_template_is_a_valid_scene(capsys):
    scene = scene_from_text(TEMPLATE, "template")
    assert [(m.material.name, m.material.kind) for m in scene.materials] == [("water", "fluid"), ("rigid", "rigid")]
    assert scene.dt == pytest.approx(1 / 60) and scene.up_axis == "z" and scene.grippers[0].pose.index == 0
    assert bag2data.main(["--scene-template"]) == 0
    assert capsys.readouterr().out.strip() == TEMPLATE.strip()


def test_foreign_bag_with_scene_file(tmp_path, episode):
    bag = foreign_bag(tmp_path / "foreign", episode)
    scene = load_scene_file(write_scene(tmp_path / "scene.yaml", foreign_scene(episode)))
    back, report = read_episode(bag, options=ReadOptions(scene=scene))
    assert report.scene_info == "file" and any("z up" in n for n in report.notes)
    assert [(m.name, m.kind) for m in back.materials] == [("dough", "plastic"), ("water", "fluid")]
    np.testing.assert_array_equal(back.particle_material, episode.particle_material)
    np.testing.assert_allclose(back.positions, episode.positions, atol=1e-6)
    np.testing.assert_allclose(back.velocities, episode.velocities, atol=1e-5)
    np.testing.assert_allclose(back.gripper_poses, episode.gripper_poses, atol=1e-6)
    assert back.spacing == pytest.approx(episode.spacing)
    boxes = zip(back.container_walls + back.gripper_shapes, episode.container_walls + episode.gripper_shapes)
    for mine, theirs in boxes:
        assert mine.name == theirs.name
        np.testing.assert_allclose(mine.half_extents, theirs.half_extents, atol=1e-9)
        np.testing.assert_allclose(mine.offset, theirs.offset, atol=1e-9)


def test_same_schema_on_the_topic(tmp_path, episode):
    """The hand-written scene, as YAML text on /tie_ros/scene_info, reads the same."""
    bag = foreign_bag(tmp_path / "plain", episode)
    T = typestore().types
    text = yaml.safe_dump(foreign_scene(episode))
    items = [["/tie_ros/scene_info", "std_msgs/msg/String", int(episode.start_time * 1e9),
              T["std_msgs/msg/String"](data=text)]]
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        for conn, ns, raw in reader.messages():
            items.append([conn.topic, conn.msgtype, ns, typestore().deserialize_cdr(raw, conn.msgtype)])
    with_info = write_raw_bag(tmp_path / "with_info", items)
    back, report = read_episode(with_info)
    assert report.scene_info == "topic"
    np.testing.assert_allclose(back.positions, episode.positions, atol=1e-6)


def test_bag2data_scene_and_refusal(tmp_path, episode, capsys):
    bags = tmp_path / "bags"
    bags.mkdir()
    for i in range(2):
        foreign_bag(bags / f"ep{i}", episode)
    scene = write_scene(tmp_path / "scene.yaml", foreign_scene(episode))
    assert bag2data.main([str(bags), "-o", str(tmp_path / "ds"), "--scene", str(scene), "--no-progress"]) == 0
    ds = load_dataset(tmp_path / "ds")
    assert [(m.name, m.kind) for m in ds.materials] == [("dough", "plastic"), ("water", "fluid")]
    assert ds.meta["scene_file"] == str(scene) and ds.info["spacing"] == pytest.approx(episode.spacing)
    # no scene at all: refused, with the way out
    plain = tmp_path / "plain"
    plain.mkdir()
    items = [i for i in episode_items(episode) if i[0] != "/tie_ros/scene_info"]
    write_raw_bag(plain / "ep", items)
    capsys.readouterr()
    assert bag2data.main([str(plain), "-o", str(tmp_path / "refused"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "no scene info" in err and "--scene-template" in err and "Traceback" not in err
    assert bag2data.main([str(plain), "-o", str(tmp_path / "kinds"), "--material-kind", "plastic",
                          "--no-progress"]) == 0
    assert [m.name for m in load_dataset(tmp_path / "kinds").materials] == ["material_0", "material_1"]
    # options for scene-less bags do not mix with a scene file
    assert bag2data.main([str(bags), "-o", str(tmp_path / "x"), "--scene", str(scene), "--spacing", "0.1"]) == 1
    assert "with --scene put them in" in capsys.readouterr().err


def test_index_ranges_and_rest(tmp_path, episode):
    bag = foreign_bag(tmp_path / "foreign", episode)
    data = foreign_scene(episode)
    data["materials"] = [{"name": "water", "kind": "fluid", "indices": "rest"},
                         {"name": "dough", "kind": "plastic", "indices": "0:4, 10, 20:"}]
    back, _ = read_episode(bag, options=ReadOptions(scene=parse_scene(data, "s")))
    expected = np.zeros(30, dtype=np.int32)
    expected[[0, 1, 2, 3, 10, *range(20, 30)]] = 1
    np.testing.assert_array_equal(back.particle_material, expected)
    data["materials"][1]["indices"] = [[0, 4], [10, 11]]
    back, _ = read_episode(bag, options=ReadOptions(scene=parse_scene(data, "s")))
    assert back.particle_material[:12].tolist() == [1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 1, 0]


SCENE_ERRORS = [
    # (change to the foreign scene, what the one line must say)
    (lambda s: s.update(matrials=[]), "matrials: unknown key; did you mean 'materials'?"),
    (lambda s: s["materials"][0].update(kind="solid"), "materials[0].kind: 'solid' is not a material kind; use one of"),
    (lambda s: s["materials"][1].pop("kind"), "materials[1].kind: missing kind"),
    (lambda s: s.update(up_axis="up"), "up_axis: 'up' is not an axis"),
    (lambda s: s.update(scale=-1), "scale: must be positive"),
    (lambda s: s.update(dt="fast"), "dt: cannot read 'fast'"),
    (lambda s: s["container_walls"][0].update(half_extents=[1, 2]), "container_walls[0].half_extents: expected 3"),
    (lambda s: s["container_walls"][0].update(offset=[0, 0, 0, 0, 0, 0, 2]), "container_walls[0].offset: quaternion"),
    (lambda s: s["gripper_shapes"][0].update(pose={"topic": "/a", "fixed": [0, 0, 0]}),
     "gripper_shapes[0].pose: needs exactly one of topic or fixed"),
    (lambda s: s["materials"][0].update(value=None, values="x"), "materials[0].values: expected a list of numbers"),
    (lambda s: s["materials"][0].update(values=[1]), "materials[0]: field needs exactly one of value or values"),
    (lambda s: s["materials"][1].update(name="dough"), "materials[1].name: 'dough' appears twice"),
    (lambda s: s["materials"][0].update(field=None, indices="5:2"), "materials[0].indices: range 5:2 is empty"),
]


@pytest.mark.parametrize("change,message", SCENE_ERRORS)
def test_scene_errors_name_the_key(tmp_path, episode, change, message, capsys):
    data = foreign_scene(episode)
    change(data)
    data["materials"] = [{k: v for k, v in m.items() if v is not None} for m in data["materials"]]
    path = write_scene(tmp_path / "scene.yaml", data)
    with pytest.raises(SceneError) as info:
        load_scene_file(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text, text
    assert bag2data.main([str(tmp_path), "-o", str(tmp_path / "ds"), "--scene", str(path)]) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


BAG_ERRORS = [
    (lambda s: s["materials"][0].update(field="colour"), "selects points by field 'colour'"),
    (lambda s: s["materials"][0].update(value=11), "no point has segment in [11.0]"),
    (lambda s: s.update(materials=[{"name": "dough", "kind": "plastic", "indices": "0:10"},
                                   {"name": "water", "kind": "fluid", "indices": "5:"}]),
     "point 5 (and 4 more) belongs to both materials[0] and materials[1]"),
    (lambda s: s.update(materials=[{"name": "dough", "kind": "plastic", "indices": "0:10"},
                                   {"name": "water", "kind": "fluid", "indices": "12:"}]),
     "2 point(s) (first: 10) belong to no material"),
    (lambda s: s["materials"][1].update(field=None, values=None, indices="0:40"), "goes past the cloud's 30 points"),
    (lambda s: s["gripper_shapes"][1]["pose"].update(topic="/robot/wrist"),
     "gripper_shapes[1].pose: topic /robot/wrist is not in the bag"),
    (lambda s: s.pop("container_pose"), "container_pose: {fixed: [0, 0, 0, 0, 0, 0, 1]}"),
]


@pytest.mark.parametrize("change,message", BAG_ERRORS)
def test_scene_against_the_bag(tmp_path, episode, change, message):
    bag = foreign_bag(tmp_path / "foreign", episode)
    data = foreign_scene(episode)
    change(data)
    data["materials"] = [{k: v for k, v in m.items() if v is not None} for m in data["materials"]]
    scene = load_scene_file(write_scene(tmp_path / "scene.yaml", data))
    with pytest.raises(BagError) as info:
        read_episode(bag, options=ReadOptions(scene=scene))
    text = str(info.value)
    assert text.startswith(f"{bag}: ") and message in text and "\n" not in text, text


def test_bad_yaml_and_bad_scene_info(tmp_path, episode):
    path = tmp_path / "scene.yaml"
    path.write_text("materials:\n  - name: water\n   kind: fluid\n")
    with pytest.raises(SceneError, match=r"not valid YAML at line 3"):
        load_scene_file(path)
    with pytest.raises(SceneError, match="cannot read the scene file"):
        load_scene_file(tmp_path / "missing.yaml")
    # a broken scene info in the bag names the key and the way around it
    T = typestore().types
    items = episode_items(episode)
    for item in items:
        if item[0] == "/tie_ros/scene_info":
            item[3] = T["std_msgs/msg/String"](data='{"materials": [{"name": "dough"}], "dt": 0.01}')
    bag = write_raw_bag(tmp_path / "ep", items)
    with pytest.raises(BagError) as info:
        read_episode(bag)
    assert "scene info on /tie_ros/scene_info: materials[0].kind: missing kind" in str(info.value)
    assert "bag2data --scene FILE" in str(info.value)
    scene = scene_from_text(yaml.safe_dump({"materials": [{"name": "dough", "kind": "plastic"},
                                                          {"name": "water", "kind": "fluid"}],
                                            "container_walls": [], "gripper_shapes": [
                                                {"half_extents": [0.01, 0.02, 0.05]}] * 2}), "fix.yaml")
    back, report = read_episode(bag, options=ReadOptions(scene=scene))
    assert report.scene_info == "file" and [m.name for m in back.materials] == ["dough", "water"]


def test_poses_convert_like_points():
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    pose = np.concatenate([rng.normal(size=3), q / np.linalg.norm(q)])
    local = rng.normal(size=(5, 3))
    for up in ("x", "y", "z", "-x", "-y", "-z"):
        world = convert_poses(pose, up, 2.0)
        expected = convert_vectors(transform_points(local, pose), up, 2.0)
        np.testing.assert_allclose(transform_points(convert_vectors(local, up, 2.0), world), expected, atol=1e-9)


def test_checkpoint_compatibility_messages(tmp_path, capsys):
    payload = Checkpoint.load("box_bath_tie_plus")
    ep = make_episode(frames=3, particles=20, grippers=0, domain="BoxBath")
    ep.materials = [Material("material_0", "fluid"), Material("material_1", "fluid")]
    with pytest.raises(evaluate.EvaluationError) as info:
        evaluate.check_compatible(payload, ep, "ep")
    text = str(info.value)
    assert "knows materials ['rigid', 'water'] (rigid, fluid)" in text and "materials[].name/kind" in text
    ep.materials = [Material("water", "fluid"), Material("rigid", "fluid")]
    with pytest.raises(evaluate.EvaluationError, match="material rigid is fluid in the episode but rigid"):
        evaluate.check_compatible(payload, ep, "ep")
    ep.materials[1].kind = "rigid"
    ep.spacing = 0.05
    with pytest.raises(evaluate.EvaluationError) as info:
        evaluate.check_compatible(payload, ep, "ep")
    assert "spacing 0.05 m is 2x checkpoint box_bath_tie_plus.pt's 0.025 m" in str(info.value)
    assert "set scale" in str(info.value)
    ep.spacing = 0.03
    evaluate.check_compatible(payload, ep, "ep")
    assert "warning: ep: the data's particle spacing 0.03 m is 1.2x" in capsys.readouterr().err
    ep.spacing = 0.025
    evaluate.check_compatible(payload, ep, "ep")
    assert capsys.readouterr().err == ""
