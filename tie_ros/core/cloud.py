"""sensor_msgs/PointCloud2 <-> numpy, without sensor_msgs_py and without rclpy.

Works on any object that has the PointCloud2 attributes (rclpy's
``sensor_msgs.msg.PointCloud2``, rosbags' message dataclasses, mcap_ros2's
decoded messages, a ``types.SimpleNamespace``).

Our layout (what :func:`pack_cloud_bytes` and :func:`make_cloud` write)
------------------------------------------------------------------------
One point per particle, little endian, no padding::

    name      offset  datatype        count  meaning
    x          0      FLOAT32 (7)     1      position, metres, in header.frame_id
    y          4      FLOAT32 (7)     1
    z          8      FLOAT32 (7)     1
    vx        12      FLOAT32 (7)     1      velocity, metres/second, same frame
    vy        16      FLOAT32 (7)     1
    vz        20      FLOAT32 (7)     1
    material  24      UINT32  (6)     1      material label: index into the scene's
                                             material list (Episode.materials)

    point_step = 28, height = 1, width = N, row_step = 28 * N,
    is_bigendian = False, is_dense = True (all values finite).

Without velocities the layout is x y z at 0, 4, 8 and ``material`` at 12
(point_step 16); without material it simply ends after the last float field.

Reading (:func:`unpack_cloud`)
------------------------------
Fields are found by *name* and *offset*, so any layout works: other offsets, extra
fields (rgb, intensity, ...), padding between fields or at the end of each point,
row padding (row_step > width * point_step), big-endian data, and FLOAT32 or
FLOAT64 position/velocity fields.  The material label is read from a field named
``material`` (or, failing that, ``label``) of any integer datatype, or a float
datatype holding whole numbers.  Anything that cannot be read raises
:class:`CloudError` (a ``ValueError``) with a one-line message naming the problem.
"""
from __future__ import annotations

import array
import dataclasses
from typing import Any, NamedTuple

import numpy as np

# sensor_msgs/PointField datatype constants
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPE_NAMES = {INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16",
                  INT32: "INT32", UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64"}
_NUMPY = {INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2", INT32: "i4", UINT32: "u4",
          FLOAT32: "f4", FLOAT64: "f8"}
_FLOATS = (FLOAT32, FLOAT64)

POSITION_FIELDS = ("x", "y", "z")
VELOCITY_FIELDS = ("vx", "vy", "vz")
MATERIAL_FIELDS = ("material", "label")  # first one present wins


class CloudError(ValueError):
    """A PointCloud2 that cannot be read; the message names the problem."""


class FieldSpec(NamedTuple):
    name: str
    offset: int
    datatype: int
    count: int = 1


def cloud_layout(with_velocity: bool = True, with_material: bool = True) -> tuple[list[FieldSpec], int]:
    """Field list and point_step of our layout (see the module docstring)."""
    names = list(POSITION_FIELDS) + (list(VELOCITY_FIELDS) if with_velocity else [])
    fields = [FieldSpec(n, 4 * i, FLOAT32, 1) for i, n in enumerate(names)]
    step = 4 * len(names)
    if with_material:
        fields.append(FieldSpec("material", step, UINT32, 1))
        step += 4
    return fields, step


def pack_cloud_bytes(positions, velocities=None, material=None) -> tuple[list[FieldSpec], int, bytes]:
    """Pack (N,3) positions, optional (N,3) velocities and optional (N,) material
    labels into our layout.  Returns (fields, point_step, data bytes)."""
    pos = np.asarray(positions)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise CloudError(f"positions must have shape (N, 3), got {pos.shape}")
    n = pos.shape[0]
    vel = None if velocities is None else np.asarray(velocities)
    if vel is not None and vel.shape != (n, 3):
        raise CloudError(f"velocities must have shape ({n}, 3), got {vel.shape}")
    mat = None if material is None else np.asarray(material)
    if mat is not None:
        if mat.shape != (n,):
            raise CloudError(f"material must have shape ({n},), got {mat.shape}")
        if n and (mat.min() < 0 or mat.max() > np.iinfo(np.uint32).max):
            raise CloudError("material labels must be non-negative integers")
    fields, step = cloud_layout(vel is not None, mat is not None)
    nfloat = 6 if vel is not None else 3
    buf = np.empty((n, step // 4), dtype="<u4")
    floats = buf[:, :nfloat].view("<f4")
    floats[:, 0:3] = pos
    if vel is not None:
        floats[:, 3:6] = vel
    if mat is not None:
        buf[:, nfloat] = mat
    return fields, step, buf.tobytes()


def make_cloud(msg_cls, field_cls, header, positions, velocities=None, material=None):
    """Build a PointCloud2 of our layout as an instance of `msg_cls` (rosbags'
    ``typestore.types['sensor_msgs/msg/PointCloud2']`` or rclpy's
    ``sensor_msgs.msg.PointCloud2``) with PointFields of `field_cls`."""
    fields, step, raw = pack_cloud_bytes(positions, velocities, material)
    n = len(raw) // step
    if dataclasses.is_dataclass(msg_cls):  # rosbags: uint8[] is a numpy array
        data: Any = np.frombuffer(raw, dtype=np.uint8).copy()
    else:  # rclpy: uint8[] is array.array('B')
        data = array.array("B", raw)
    return msg_cls(
        header=header,
        height=1,
        width=n,
        fields=[field_cls(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in fields],
        is_bigendian=False,
        point_step=step,
        row_step=step * n,
        data=data,
        is_dense=True,
    )


def _as_bytes(data) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else np.frombuffer(data.tobytes(), np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:
        return np.asarray(list(data), dtype=np.uint8)


def _field_table(msg) -> dict[str, FieldSpec]:
    table: dict[str, FieldSpec] = {}
    for f in getattr(msg, "fields", None) or []:
        name = str(f.name)
        if name in table:
            raise CloudError(f"PointCloud2 has field {name!r} twice")
        table[name] = FieldSpec(name, int(f.offset), int(f.datatype), int(f.count))
    return table


def cloud_field_names(msg) -> list[str]:
    return [str(f.name) for f in getattr(msg, "fields", None) or []]


def unpack_cloud(msg, require_velocity: bool = False, require_material: bool = False):
    """Read a PointCloud2 of any layout.

    Returns ``(positions (N,3) float32, velocities (N,3) float32 or None,
    material (N,) int32 or None)``.  Velocities are None unless all of vx vy vz are
    present (CloudError if `require_velocity`); material is None when the cloud has
    no ``material``/``label`` field (CloudError if `require_material`).
    """
    try:
        height, width = int(msg.height), int(msg.width)
        point_step, row_step = int(msg.point_step), int(msg.row_step)
        bigendian = bool(msg.is_bigendian)
        raw = msg.data
    except AttributeError as err:
        raise CloudError(f"not a PointCloud2: {err}") from None
    table = _field_table(msg)
    have = ", ".join(table) or "none"
    missing = [n for n in POSITION_FIELDS if n not in table]
    if missing:
        raise CloudError(f"PointCloud2 lacks field(s) {', '.join(missing)} (fields: {have})")
    vel_names = [n for n in VELOCITY_FIELDS if n in table]
    if require_velocity and len(vel_names) != 3:
        raise CloudError(f"PointCloud2 lacks velocity field(s) "
                         f"{', '.join(n for n in VELOCITY_FIELDS if n not in table)} (fields: {have})")
    mat_name = next((n for n in MATERIAL_FIELDS if n in table), None)
    if require_material and mat_name is None:
        raise CloudError(f"PointCloud2 lacks a 'material' label field (fields: {have})")
    if height < 0 or width < 0 or (point_step <= 0 and height * width > 0):
        raise CloudError(f"bad PointCloud2 geometry height={height} width={width} point_step={point_step}")
    n = height * width
    buf = _as_bytes(raw)
    if row_step == 0 and height <= 1:
        row_step = width * point_step  # some writers leave row_step unset for one row
    if row_step < width * point_step:
        raise CloudError(f"row_step {row_step} < width*point_step {width}*{point_step}")
    if buf.size != height * row_step:
        raise CloudError(f"data length {buf.size} != height*row_step = {height}*{row_step} "
                         f"(width*height*point_step = {n * point_step})")
    wanted = list(POSITION_FIELDS) + (vel_names if len(vel_names) == 3 else []) + ([mat_name] if mat_name else [])
    order = ">" if bigendian else "<"
    for name in wanted:
        f = table[name]
        if f.datatype not in _NUMPY:
            raise CloudError(f"field {name!r} has unsupported datatype {f.datatype}")
        if name != mat_name and f.datatype not in _FLOATS:
            raise CloudError(f"field {name!r} has unsupported datatype {DATATYPE_NAMES[f.datatype]} "
                             f"(need FLOAT32 or FLOAT64)")
        if f.count not in (0, 1):
            raise CloudError(f"field {name!r} has count {f.count} (need 1)")
        size = np.dtype(_NUMPY[f.datatype]).itemsize
        if f.offset < 0 or f.offset + size > point_step:
            raise CloudError(f"field {name!r} at offset {f.offset} (+{size} bytes) exceeds point_step {point_step}")
    dtype = np.dtype({"names": wanted,
                      "formats": [order + _NUMPY[table[k].datatype] for k in wanted],
                      "offsets": [table[k].offset for k in wanted],
                      "itemsize": point_step})
    if n == 0:
        rows = np.zeros(0, dtype=dtype)
    else:
        grid = buf.reshape(height, row_step)[:, : width * point_step]
        rows = np.ascontiguousarray(grid).reshape(-1).view(dtype)
    pos = np.stack([rows[k] for k in POSITION_FIELDS], axis=1).astype(np.float32)
    vel = None
    if len(vel_names) == 3:
        vel = np.stack([rows[k] for k in VELOCITY_FIELDS], axis=1).astype(np.float32)
    mat = None
    if mat_name:
        values = rows[mat_name]
        if table[mat_name].datatype in _FLOATS:
            if not (np.isfinite(values).all() and (values == np.round(values)).all()):
                raise CloudError(f"field {mat_name!r} holds non-integer labels")
        if values.size and (values.min() < 0 or values.max() > np.iinfo(np.int32).max):
            raise CloudError(f"field {mat_name!r} holds labels outside [0, 2^31)")
        mat = values.astype(np.int32)
    return pos, vel, mat
