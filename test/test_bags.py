"""Bags: write -> read round trip, determinism, foreign bare .mcap, bad inputs."""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import cloud_msg, episode_items, make_episode, write_bare_mcap, write_raw_bag

from tie_ros.data.bags import (SCENE_INFO_KEY, BagError, ReadOptions, TopicNames, read_episode, typestore,
                          write_episode_bag)
from tie_ros.core.episode import info_to_json

VENV_BIN = Path(sys.executable).parent
ARRAYS = ("positions", "velocities", "container_poses", "gripper_poses", "particle_material")


def assert_same_episode(a, b):
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.info() == b.info()
    assert a.start_time == b.start_time


def raw_messages(path):
    from rosbags.rosbag2 import Reader
    with Reader(path) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def one_line_error(path, match, **kw):
    with pytest.raises(BagError) as info:
        read_episode(path, **kw)
    text = str(info.value)
    assert "\n" not in text
    assert str(path) in text
    assert match in text, text
    return text


# ------------------------------------------------------------------ round trip

def test_round_trip(tmp_path, episode):
    bag = write_episode_bag(episode, tmp_path / "ep")
    assert sorted(p.name for p in bag.iterdir()) == ["ep.mcap", "metadata.yaml"]
    back, report = read_episode(bag)
    assert_same_episode(episode, back)
    assert report.clean and report.scene_info == "topic"
    assert (report.frames, report.particles) == (6, 40)
    assert not list(tmp_path.glob(".*"))  # no temporary folder left


def test_bag_layout_and_custom_data(tmp_path, episode):
    from rosbags.rosbag2 import Reader
    bag = write_episode_bag(episode, tmp_path / "ep")
    with Reader(bag) as reader:
        assert reader.storage.metadata.custom[SCENE_INFO_KEY] == info_to_json(episode.info())
        topics = {t: i.msgtype for t, i in reader.topics.items()}
        counts = {t: i.msgcount for t, i in reader.topics.items()}
    assert topics == {"/gripper_poses": "geometry_msgs/msg/PoseArray", "/container_pose": "geometry_msgs/msg/PoseStamped",
                      "/clock": "rosgraph_msgs/msg/Clock", "/particles_gt": "sensor_msgs/msg/PointCloud2",
                      "/tie_ros/scene_info": "std_msgs/msg/String"}
    assert counts["/particles_gt"] == 6 and counts["/clock"] == 6 and counts["/tie_ros/scene_info"] == 1
    meta = (bag / "metadata.yaml").read_text()
    assert "version: 9" in meta and "storage_identifier: mcap" in meta
    # log time == header stamp
    ts = typestore()
    for topic, t, raw in raw_messages(bag):
        if topic == "/particles_gt":
            msg = ts.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t
            assert msg.header.frame_id == "world" and msg.point_step == 28 and msg.is_dense


def test_scene_info_from_custom_data(tmp_path, episode):
    items = [i for i in episode_items(episode) if i[0] != "/tie_ros/scene_info"]
    bag = write_raw_bag(tmp_path / "ep", items, custom={SCENE_INFO_KEY: info_to_json(episode.info())})
    back, report = read_episode(bag)
    assert report.scene_info == "custom_data"
    assert_same_episode(episode, back)


def test_deterministic_payloads(tmp_path, episode):
    a = raw_messages(write_episode_bag(episode, tmp_path / "a"))
    b = raw_messages(write_episode_bag(make_episode(), tmp_path / "b"))
    assert len(a) == 25 and a == b


def test_overwrite(tmp_path, episode):
    bag = write_episode_bag(episode, tmp_path / "ep")
    with pytest.raises(BagError, match="already exists"):
        write_episode_bag(episode, bag)
    other = make_episode(frames=3, seed=5)
    write_episode_bag(other, bag, overwrite=True)
    assert read_episode(bag)[0].num_frames == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep"]


def test_refuses_invalid_episode(tmp_path, episode):
    episode.positions[1, 2, 0] = np.nan
    with pytest.raises(BagError, match="non-finite"):
        write_episode_bag(episode, tmp_path / "ep")
    assert not list(tmp_path.iterdir())


def test_pymcap_doctor_passes(tmp_path, episode):
    bag = write_episode_bag(episode, tmp_path / "ep")
    proc = subprocess.run([str(VENV_BIN / "pymcap-cli"), "doctor", "--format", "jsonl", str(bag / "ep.mcap")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")][-1]
    assert summary["type"] == "summary" and summary["errors"] == 0 and summary["warnings"] == 0
    assert summary["messages"] == 25 and summary["complete"]


# ------------------------------------------------------------------ foreign bags

def test_bare_mcap_with_scene_info(tmp_path, episode):
    path = write_bare_mcap(tmp_path / "ep.mcap", episode_items(episode))
    back, report = read_episode(path)
    assert_same_episode(episode, back)
    assert report.scene_info == "topic"


def test_bare_mcap_without_scene_info_or_velocity(tmp_path, episode):
    items = []
    for topic, mt, ns, msg in episode_items(episode):
        if topic == "/tie_ros/scene_info":
            continue
        if topic == "/particles_gt":
            k = round((ns / 1e9 - episode.start_time) / episode.dt)
            msg = cloud_msg(ns, episode.positions[k], None, episode.particle_material)
        items.append([topic, mt, ns, msg])
    path = write_bare_mcap(tmp_path / "foxglove.mcap", items)
    back, report = read_episode(path, options=ReadOptions(material_kind="plastic", domain="RiceGrip"))
    assert report.scene_info == "absent" and report.velocities_from_differences
    assert any("scene info" in n for n in report.notes)
    assert [(m.name, m.kind) for m in back.materials] == [("material_0", "plastic"), ("material_1", "plastic")]
    assert back.dt == pytest.approx(episode.dt, rel=1e-6) and back.domain == "RiceGrip"
    assert back.container_walls == [] and len(back.gripper_shapes) == 2
    np.testing.assert_array_equal(back.positions, episode.positions)
    np.testing.assert_array_equal(back.gripper_poses, episode.gripper_poses)
    expected = np.gradient(episode.positions, back.dt, axis=0)
    np.testing.assert_allclose(back.velocities, expected, rtol=1e-5, atol=1e-6)
    assert 0 < back.spacing < 0.2


def test_custom_topic_names(tmp_path, episode):
    names = TopicNames(gt="/sim/particles", grippers="/robot/grippers", container="/bowl")
    bag = write_episode_bag(episode, tmp_path / "ep", topics=names)
    assert_same_episode(episode, read_episode(bag, topics=names)[0])
    one_line_error(bag, "/particles_gt is not in the bag")


# ------------------------------------------------------------------ stamps

def test_out_of_order_and_duplicates(tmp_path, episode):
    items = episode_items(episode)
    clouds = [i for i in items if i[0] == "/particles_gt"]
    dup = [clouds[2][0], clouds[2][1], 0, cloud_msg(clouds[2][2], episode.positions[2] + 1.0, episode.velocities[2],
                                                     episode.particle_material)]
    items.append(dup)  # same stamp, arrives last: must be dropped
    items[2], items[-3] = items[-3], items[2]  # shuffle arrival order
    for i, item in enumerate(items):
        item[2] = 10**9 + i  # log time = arrival order, header stamps untouched
    back, report = read_episode(write_raw_bag(tmp_path / "ep", items))
    assert_same_episode(episode, back)
    assert report.duplicates == {"/particles_gt": 1}
    assert report.out_of_order and not report.clean
    assert "duplicates" in report.summary() and "out of order" in report.summary()


def test_missing_frame_keeps_longest_run(tmp_path, episode_factory):
    ep = episode_factory(frames=8)
    stamp3 = int(round(ep.stamps()[3] * 1e9))
    items = [i for i in episode_items(ep) if not (i[0] == "/particles_gt" and i[2] == stamp3)]
    back, report = read_episode(write_raw_bag(tmp_path / "ep", items))
    assert report.gaps == [(pytest.approx(ep.stamps()[2]), pytest.approx(ep.stamps()[4]), 1)]
    assert report.dropped_frames == 3 and back.num_frames == 4  # frames 4..7 kept, 0..2 dropped
    np.testing.assert_array_equal(back.positions, ep.positions[4:])
    np.testing.assert_array_equal(back.gripper_poses, ep.gripper_poses[4:])
    assert back.start_time == pytest.approx(ep.stamps()[4])
    assert "gap" in report.summary()


def test_frame_without_inputs_dropped(tmp_path, episode_factory):
    ep = episode_factory(frames=8)
    stamp6 = int(round(ep.stamps()[6] * 1e9))
    items = [i for i in episode_items(ep) if not (i[0] == "/gripper_poses" and i[2] == stamp6)]
    back, report = read_episode(write_raw_bag(tmp_path / "ep", items))
    assert report.frames_without_inputs == [pytest.approx(ep.stamps()[6])]
    assert back.num_frames == 6 and report.dropped_frames == 2


def test_inputs_matched_within_half_dt(tmp_path, episode):
    shift = int(episode.dt * 1e9 * 0.3)
    items = episode_items(episode)
    for item in items:
        if item[0] == "/gripper_poses":
            ns = item[3].header.stamp.sec * 10**9 + item[3].header.stamp.nanosec + shift
            item[3].header.stamp.sec, item[3].header.stamp.nanosec = divmod(ns, 10**9)
            item[2] = ns
    back, report = read_episode(write_raw_bag(tmp_path / "ep", items))
    np.testing.assert_array_equal(back.gripper_poses, episode.gripper_poses)
    assert not report.frames_without_inputs


# ------------------------------------------------------------------ bad inputs

def test_missing_path(tmp_path):
    one_line_error(tmp_path / "nope", "no such file")


def test_folder_without_metadata(tmp_path, episode):
    bag = write_episode_bag(episode, tmp_path / "ep")
    (bag / "metadata.yaml").unlink()
    text = one_line_error(bag, "no metadata.yaml")
    assert "ep.mcap" in text


@pytest.mark.parametrize("keep", [0.5, 0.95])
def test_truncated_mcap(tmp_path, episode, keep):
    bag = write_episode_bag(episode, tmp_path / "ep")
    mcap = bag / "ep.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * keep)])
    one_line_error(bag, "truncated or corrupt")
    bare = tmp_path / "bare.mcap"
    shutil.copy(mcap, bare)
    one_line_error(bare, "truncated or corrupt")


def test_corrupt_mcap_bytes(tmp_path, episode):
    path = write_bare_mcap(tmp_path / "ep.mcap", episode_items(episode))
    data = bytearray(path.read_bytes())
    data[0:8] = b"NOTMCAP!"
    path.write_bytes(bytes(data))
    one_line_error(path, "truncated or corrupt")
    (tmp_path / "empty.mcap").write_bytes(b"")
    one_line_error(tmp_path / "empty.mcap", "truncated or corrupt")


def test_missing_gt_topic_lists_topics(tmp_path, episode):
    items = [i for i in episode_items(episode) if i[0] != "/particles_gt"]
    text = one_line_error(write_raw_bag(tmp_path / "ep", items), "/particles_gt is not in the bag")
    assert "/gripper_poses (geometry_msgs/msg/PoseArray)" in text and "/clock" in text


def test_missing_gripper_topic(tmp_path, episode):
    items = [i for i in episode_items(episode) if i[0] != "/gripper_poses"]
    one_line_error(write_raw_bag(tmp_path / "ep", items), "topic /gripper_poses is missing")


def test_wrong_type_on_gt(tmp_path, episode):
    T = typestore().types
    items = [i if i[0] != "/particles_gt" else [i[0], "std_msgs/msg/String", i[2], T["std_msgs/msg/String"](data="x")]
             for i in episode_items(episode)]
    one_line_error(write_raw_bag(tmp_path / "ep", items), "has type std_msgs/msg/String, expected sensor_msgs/msg/PointCloud2")


def _edit_clouds(episode, edit):
    items = episode_items(episode)
    for k, item in enumerate(i for i in items if i[0] == "/particles_gt"):
        item[3] = edit(k, item[3], item[2])
    return items


def test_cloud_without_x(tmp_path, episode):
    def rename(k, msg, ns):
        fields = [dataclasses.replace(f, name="q") if f.name == "x" else f for f in msg.fields]
        return dataclasses.replace(msg, fields=fields)
    text = one_line_error(write_raw_bag(tmp_path / "ep", _edit_clouds(episode, rename)), "lacks field(s) x")
    assert "/particles_gt" in text


def test_cloud_without_material_when_needed(tmp_path, episode):
    items = [i for i in _edit_clouds(episode, lambda k, m, ns: cloud_msg(ns, episode.positions[k], episode.velocities[k]))
             if i[0] != "/tie_ros/scene_info"]
    one_line_error(write_raw_bag(tmp_path / "ep", items), "material")
    # with scene info the labels come from the scene: fine
    items = _edit_clouds(episode, lambda k, m, ns: cloud_msg(ns, episode.positions[k], episode.velocities[k]))
    assert_same_episode(episode, read_episode(write_raw_bag(tmp_path / "ok", items))[0])


def test_nan_positions(tmp_path, episode):
    def poison(k, msg, ns):
        pos = episode.positions[k].copy()
        if k == 3:
            pos[5, 1] = np.nan
        return cloud_msg(ns, pos, episode.velocities[k], episode.particle_material)
    one_line_error(write_raw_bag(tmp_path / "ep", _edit_clouds(episode, poison)), "NaN or inf")


def test_inconsistent_particle_count(tmp_path, episode):
    def shrink(k, msg, ns):
        n = 39 if k == 4 else 40
        return cloud_msg(ns, episode.positions[k][:n], episode.velocities[k][:n], episode.particle_material[:n])
    one_line_error(write_raw_bag(tmp_path / "ep", _edit_clouds(episode, shrink)), "inconsistent particle counts")


def test_bad_data_length(tmp_path, episode):
    def cut(k, msg, ns):
        return dataclasses.replace(msg, data=msg.data[:-3]) if k == 1 else msg
    one_line_error(write_raw_bag(tmp_path / "ep", _edit_clouds(episode, cut)), "data length")


def test_crash_while_writing_leaves_no_bag(tmp_path, episode, monkeypatch):
    import tie_ros.data.bags.writer as writer_mod
    real = writer_mod.episode_messages

    def crashing(ep, topics):
        for i, item in enumerate(real(ep, topics)):
            if i == 7:
                raise OSError(28, "No space left on device")
            yield item
    monkeypatch.setattr(writer_mod, "episode_messages", crashing)
    with pytest.raises(BagError, match="writing the bag failed.*No space left") as info:
        write_episode_bag(episode, tmp_path / "ep")
    assert "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_find_bags(tmp_path, episode):
    from tie_ros.data.bags import find_bags
    folder = tmp_path / "bags"
    folder.mkdir()
    a = write_episode_bag(episode, folder / "a")
    b = write_bare_mcap(folder / "b.mcap", episode_items(episode))
    (folder / "notes").mkdir()  # not a bag: ignored in a folder of bags
    assert find_bags([folder]) == [a, b]
    assert find_bags([str(folder / "*"), a]) == [a, b]  # glob, no duplicates
    problems = []
    assert find_bags([tmp_path / "nope", str(tmp_path / "*.xyz"), folder / "notes", a], problems) == [a]
    assert len(problems) == 3 and all("\n" not in p for p in problems)
    with pytest.raises(BagError, match="no such file"):
        find_bags([tmp_path / "nope"])
