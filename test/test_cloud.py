"""PointCloud2 <-> numpy: our layout round trip and foreign layouts."""
from __future__ import annotations

import types

import numpy as np
import pytest

from tie_ros.core.cloud import (FLOAT32, FLOAT64, UINT8, UINT16, UINT32, CloudError, FieldSpec, make_cloud,
                           pack_cloud_bytes, unpack_cloud)


def _msg(fields, point_step, data, width, height=1, row_step=None, bigendian=False):
    return types.SimpleNamespace(
        header=None, height=height, width=width,
        fields=[types.SimpleNamespace(name=f[0], offset=f[1], datatype=f[2], count=f[3] if len(f) > 3 else 1)
                for f in fields],
        is_bigendian=bigendian, point_step=point_step,
        row_step=point_step * width if row_step is None else row_step, data=data, is_dense=True)


@pytest.fixture
def state():
    rng = np.random.default_rng(1)
    return (rng.normal(size=(17, 3)).astype(np.float32), rng.normal(size=(17, 3)).astype(np.float32),
            rng.integers(0, 3, 17).astype(np.int32))


def test_layout_and_round_trip(state):
    pos, vel, mat = state
    fields, step, raw = pack_cloud_bytes(pos, vel, mat)
    assert step == 28 and len(raw) == 28 * 17
    assert [(f.name, f.offset, f.datatype) for f in fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("vx", 12, 7), ("vy", 16, 7), ("vz", 20, 7), ("material", 24, 6)]
    p, v, m = unpack_cloud(_msg(fields, step, raw, 17))
    assert p.dtype == np.float32 and v.dtype == np.float32 and m.dtype == np.int32
    np.testing.assert_array_equal(p, pos)
    np.testing.assert_array_equal(v, vel)
    np.testing.assert_array_equal(m, mat)


def test_without_velocity(state):
    pos, _, mat = state
    fields, step, raw = pack_cloud_bytes(pos, None, mat)
    assert step == 16 and [f.name for f in fields] == ["x", "y", "z", "material"]
    p, v, m = unpack_cloud(_msg(fields, step, raw, 17))
    assert v is None
    np.testing.assert_array_equal(p, pos)
    np.testing.assert_array_equal(m, mat)
    with pytest.raises(CloudError, match="vx"):
        unpack_cloud(_msg(fields, step, raw, 17), require_velocity=True)


def test_make_cloud_rosbags_and_rclpy(state):
    from rosbags.typesys import Stores, get_typestore
    pos, vel, mat = state
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=5), frame_id="world")
    msg = make_cloud(T["sensor_msgs/msg/PointCloud2"], T["sensor_msgs/msg/PointField"], header, pos, vel, mat)
    raw = ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")
    back = ts.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    p, v, m = unpack_cloud(back)
    np.testing.assert_array_equal(p, pos)
    np.testing.assert_array_equal(m, mat)

    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header
    rmsg = make_cloud(PointCloud2, PointField, Header(frame_id="world"), pos, vel, mat)
    rmsg.header.stamp.sec, rmsg.header.stamp.nanosec = 1, 5
    rbytes = serialize_message(rmsg)
    # Same bytes except CDR alignment padding, which rclpy leaves uninitialised (seen here):
    # so compare decoded messages both ways, and the bytes with rosbags' zero padding masked.
    assert len(rbytes) == len(raw)
    assert deserialize_message(bytes(raw), PointCloud2) == rmsg
    p2, v2, m2 = unpack_cloud(ts.deserialize_cdr(rbytes, "sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(p2, pos)
    np.testing.assert_array_equal(m2, mat)
    mask = np.frombuffer(bytes(raw), np.uint8) != 0
    assert (np.frombuffer(rbytes, np.uint8)[mask] == np.frombuffer(bytes(raw), np.uint8)[mask]).all()
    p, v, m = unpack_cloud(rmsg)
    np.testing.assert_array_equal(v, vel)


def test_foreign_layout_extra_fields_padding_float64(state):
    pos, vel, mat = state
    n = len(pos)
    dt = np.dtype({"names": ["rgb", "x", "y", "z", "intensity", "vx", "vy", "vz", "label"],
                   "formats": ["<u4", "<f8", "<f8", "<f8", "<f4", "<f4", "<f4", "<f4", "<u2"],
                   "offsets": [0, 8, 16, 24, 32, 40, 44, 48, 56], "itemsize": 64})
    rows = np.zeros(n, dtype=dt)
    for i, k in enumerate("xyz"):
        rows[k] = pos[:, i]
        rows["v" + k] = vel[:, i]
    rows["label"] = mat
    fields = [("rgb", 0, UINT32), ("x", 8, FLOAT64), ("y", 16, FLOAT64), ("z", 24, FLOAT64), ("intensity", 32, FLOAT32),
              ("vx", 40, FLOAT32), ("vy", 44, FLOAT32), ("vz", 48, FLOAT32), ("label", 56, UINT16)]
    p, v, m = unpack_cloud(_msg(fields, 64, rows.tobytes(), n))
    np.testing.assert_array_equal(p, pos)
    np.testing.assert_array_equal(v, vel)
    np.testing.assert_array_equal(m, mat)


def test_big_endian_and_row_padding(state):
    pos, vel, mat = state
    n = len(pos)
    dt = np.dtype({"names": ["z", "y", "x", "material"], "formats": [">f4", ">f4", ">f4", ">u1"],
                   "offsets": [0, 4, 8, 12], "itemsize": 16})
    rows = np.zeros(n - 1, dtype=dt)  # 16 points as 2 rows of 8, each row padded by 5 bytes
    for i, k in enumerate("xyz"):
        rows[k] = pos[:16, i]
    rows["material"] = mat[:16]
    raw = b"".join(rows[r * 8:(r + 1) * 8].tobytes() + b"\xff" * 5 for r in range(2))
    fields = [("z", 0, FLOAT32), ("y", 4, FLOAT32), ("x", 8, FLOAT32), ("material", 12, UINT8)]
    p, v, m = unpack_cloud(_msg(fields, 16, np.frombuffer(raw, np.uint8), 8, height=2, row_step=133,
                                bigendian=True))
    assert v is None
    np.testing.assert_array_equal(p, pos[:16])
    np.testing.assert_array_equal(m, mat[:16])


@pytest.mark.parametrize("fields, step, length, width, match", [
    ([("x", 0, FLOAT32), ("y", 4, FLOAT32)], 12, 24, 2, "lacks field.*z"),
    ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)], 12, 23, 2, "data length 23"),
    ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, 9)], 12, 24, 2, "unsupported datatype 9"),
    ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, UINT32)], 12, 24, 2, "unsupported datatype UINT32"),
    ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 10, FLOAT32)], 12, 24, 2, "exceeds point_step"),
    ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("x", 0, FLOAT32)], 12, 24, 2, "twice"),
])
def test_errors(fields, step, length, width, match):
    with pytest.raises(CloudError, match=match) as info:
        unpack_cloud(_msg(fields, step, bytes(length), width))
    assert "\n" not in str(info.value)
    assert isinstance(info.value, ValueError)


def test_require_material():
    fields = [FieldSpec("x", 0, FLOAT32), FieldSpec("y", 4, FLOAT32), FieldSpec("z", 8, FLOAT32)]
    with pytest.raises(CloudError, match="material"):
        unpack_cloud(_msg(fields, 12, bytes(24), 2), require_material=True)
    p, v, m = unpack_cloud(_msg(fields, 12, bytes(24), 2))
    assert p.shape == (2, 3) and m is None


def test_empty_cloud():
    fields, step, raw = pack_cloud_bytes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int))
    p, v, m = unpack_cloud(_msg(fields, step, raw, 0))
    assert p.shape == (0, 3) and v.shape == (0, 3) and m.shape == (0,)
