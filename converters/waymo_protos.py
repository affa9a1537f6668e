"""Waymo Open Dataset protobuf messages, built at run time (no protoc, no TensorFlow).

The messages are declared here as data (a ``FileDescriptorProto``) with the OFFICIAL field
numbers and wire types of the waymo-open-dataset sources (checked against the 1.6.7 wheel's
generated ``*_pb2`` modules by ``tests/test_waymo_convert.py``):

* ``src/waymo_open_dataset/protos/metrics.proto``: ``Object``, ``Objects``.
* ``src/waymo_open_dataset/label.proto``: ``Label``, ``Label.Box``, ``Label.Metadata``.
* ``src/waymo_open_dataset/dataset.proto``: ``Frame`` (REDUCED), ``Context`` (reduced; its
  ``Stats`` without the object counts),
  ``LaserCalibration`` (reduced), ``Transform``.

Only what fpeval reads is declared, and nothing more (so the runtime and the numba decoder of
:mod:`fpeval.converters.waymo_objects_wire` agree on what a valid record is). Anything else in a
message (camera images, range images, keypoints, camera-synced boxes, ...) is an unknown field
to the runtime: kept as bytes, never interpreted. For ``Frame``,
:mod:`fpeval.converters.waymo_tfrecord` goes further and never hands the image / laser fields to the
parser at all.

Enums are declared as ``int32`` (same varint wire format). Why: proto2 enums are closed, so
the runtime would silently move an out-of-range value (say ``type: 7``) into the unknown fields
and report the field as unset, i.e. TYPE_UNKNOWN; as ``int32`` the converter sees the value and
rejects it with a message naming the record.

protobuf is the optional extra ``fpeval[waymo]``: it is imported on first use, and
:class:`~fpeval.errors.MissingExtraError` is raised when it is absent.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from fpeval.errors import MissingExtraError
from fpeval.protocol_data import waymo_type_names

PACKAGE = "fpeval.waymo"  # our own package name: never clashes with official modules in a pool

# (name, number, type, label, type_name or None, default or None)
# type: protobuf FieldDescriptorProto.Type names; label: "optional" / "repeated".
_Field = tuple[str, int, str, str, str | None, str | None]

# label.proto: message Label { message Box {...} message Metadata {...} ... }
LABEL_BOX_FIELDS: list[_Field] = [
    ("center_x", 1, "double", "optional", None, None),
    ("center_y", 2, "double", "optional", None, None),
    ("center_z", 3, "double", "optional", None, None),
    ("width", 4, "double", "optional", None, None),   # note: width = 4, length = 5 (official)
    ("length", 5, "double", "optional", None, None),
    ("height", 6, "double", "optional", None, None),
    ("heading", 7, "double", "optional", None, None),
]
LABEL_METADATA_FIELDS: list[_Field] = [
    ("speed_x", 1, "double", "optional", None, None),
    ("speed_y", 2, "double", "optional", None, None),
    # 3 accel_x, 4 accel_y, 5 speed_z, 6 accel_z: not declared
]
LABEL_FIELDS: list[_Field] = [
    ("box", 1, "message", "optional", ".fpeval.waymo.Label.Box", None),
    ("metadata", 2, "message", "optional", ".fpeval.waymo.Label.Metadata", None),
    ("type", 3, "int32", "optional", None, None),                        # enum Label.Type
    ("id", 4, "string", "optional", None, None),
    ("detection_difficulty_level", 5, "int32", "optional", None, None),  # enum DifficultyLevel
    # 6 tracking_difficulty_level: not declared
    ("num_lidar_points_in_box", 7, "int32", "optional", None, None),
    # 8 laser_keypoints, 9 camera_keypoints, 10 association, 11 most_visible_camera_name,
    # 12 camera_synced_box, 13 num_top_lidar_points_in_box: not declared
]
# metrics.proto: message Object / message Objects
OBJECT_FIELDS: list[_Field] = [
    ("object", 1, "message", "optional", ".fpeval.waymo.Label", None),
    ("score", 2, "float", "optional", None, "1.0"),                  # [default = 1.0]
    ("overlap_with_nlz", 3, "bool", "optional", None, None),
    ("context_name", 4, "string", "optional", None, None),
    ("frame_timestamp_micros", 5, "int64", "optional", None, None),
    # 6 camera_name: not declared
]
OBJECTS_FIELDS: list[_Field] = [
    ("objects", 1, "message", "repeated", ".fpeval.waymo.Object", None),
    # 2 no_label_zone_objects: not declared; the .bin reader walks (and counts) them itself
]
OBJECTS_FIELD_OBJECTS = 1
OBJECTS_FIELD_NO_LABEL_ZONES = 2

# dataset.proto (reduced)
TRANSFORM_FIELDS: list[_Field] = [
    ("transform", 1, "double", "repeated", None, None),  # 4x4 row major; proto2: not packed
]
LASER_CALIBRATION_FIELDS: list[_Field] = [
    ("name", 1, "int32", "optional", None, None),  # enum LaserName.Name: TOP = 1
    # 2 beam_inclinations, 3/4 beam_inclination_min/max: not declared
    ("extrinsic", 5, "message", "optional", ".fpeval.waymo.Transform", None),  # lidar -> vehicle
]
CONTEXT_STATS_FIELDS: list[_Field] = [
    # 1 laser_object_counts, 5 camera_object_counts: not declared
    ("time_of_day", 2, "string", "optional", None, None),
    ("location", 3, "string", "optional", None, None),
    ("weather", 4, "string", "optional", None, None),
]
CONTEXT_FIELDS: list[_Field] = [
    ("name", 1, "string", "optional", None, None),
    # 2 camera_calibrations: not declared
    ("laser_calibrations", 3, "message", "repeated", ".fpeval.waymo.LaserCalibration", None),
    ("stats", 4, "message", "optional", ".fpeval.waymo.Context.Stats", None),
]
FRAME_FIELDS: list[_Field] = [
    ("context", 1, "message", "optional", ".fpeval.waymo.Context", None),
    ("timestamp_micros", 2, "int64", "optional", None, None),
    ("pose", 3, "message", "optional", ".fpeval.waymo.Transform", None),  # vehicle -> global
    # 4 images, 5 lasers: never parsed (waymo_tfrecord skips them before the runtime sees them)
    ("laser_labels", 6, "message", "repeated", ".fpeval.waymo.Label", None),
    # 7 no_label_zones, 8 camera_labels, 9 projected_lidar_labels, 10 map_features,
    # 11 map_pose_offset: not declared
]
FRAME_FIELD_CONTEXT = 1
FRAME_FIELD_TIMESTAMP = 2
FRAME_FIELD_POSE = 3
FRAME_FIELD_LASER_LABELS = 6
FRAME_FIELDS_READ = frozenset({FRAME_FIELD_CONTEXT, FRAME_FIELD_TIMESTAMP, FRAME_FIELD_POSE, FRAME_FIELD_LASER_LABELS})
#: wire types of the read Frame fields (0 varint, 2 length-delimited); another wire type there
#: means the record is not a Frame (e.g. a motion Scenario: 1 = repeated double, 2 = tracks)
FRAME_FIELD_WIRE = {FRAME_FIELD_CONTEXT: 2, FRAME_FIELD_TIMESTAMP: 0, FRAME_FIELD_POSE: 2, FRAME_FIELD_LASER_LABELS: 2}
FRAME_FIELD_NAMES = {FRAME_FIELD_CONTEXT: "context", FRAME_FIELD_TIMESTAMP: "timestamp_micros", FRAME_FIELD_POSE: "pose",
                     FRAME_FIELD_LASER_LABELS: "laser_labels"}
#: every real Frame has these
FRAME_FIELDS_REQUIRED = (FRAME_FIELD_CONTEXT, FRAME_FIELD_TIMESTAMP, FRAME_FIELD_POSE)

# label.proto enums (values, not declared as enums: see the module docstring)
TYPE_UNKNOWN, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_CYCLIST = 0, 1, 2, 3, 4
TYPE_NAMES = tuple(f"TYPE_{name}" for name in waymo_type_names())  # Label.Type, in enum order
DIFFICULTY_LEVELS = (0, 1, 2)  # UNKNOWN, LEVEL_1, LEVEL_2
LASER_NAME_TOP = 1

# (message name, fields, nested messages)
_MESSAGES: list[tuple[str, list[_Field], list[tuple[str, list[_Field]]]]] = [
    ("Label", LABEL_FIELDS, [("Box", LABEL_BOX_FIELDS), ("Metadata", LABEL_METADATA_FIELDS)]),
    ("Object", OBJECT_FIELDS, []),
    ("Objects", OBJECTS_FIELDS, []),
    ("Transform", TRANSFORM_FIELDS, []),
    ("LaserCalibration", LASER_CALIBRATION_FIELDS, []),
    ("Context", CONTEXT_FIELDS, [("Stats", CONTEXT_STATS_FIELDS)]),
    ("Frame", FRAME_FIELDS, []),
]


@dataclass(frozen=True)
class WaymoMessages:
    """The runtime message classes."""

    Label: Any
    Box: Any
    Metadata: Any
    Object: Any
    Objects: Any
    Transform: Any
    LaserCalibration: Any
    Context: Any
    Frame: Any
    DecodeError: type[Exception]
    protobuf_version: str


def _import_protobuf(purpose: str):
    try:
        import google.protobuf
        from google.protobuf import descriptor_pb2, descriptor_pool, message, message_factory
    except ImportError:
        raise MissingExtraError("protobuf", "waymo", purpose) from None
    return google.protobuf, descriptor_pb2, descriptor_pool, message, message_factory


def _add_fields(descriptor_pb2, msg, fields: list[_Field]) -> None:
    fdp = descriptor_pb2.FieldDescriptorProto
    for name, number, type_name, label, ref, default in fields:
        f = msg.field.add()
        f.name = name
        f.number = number
        f.type = getattr(fdp, f"TYPE_{type_name.upper()}")
        f.label = getattr(fdp, f"LABEL_{label.upper()}")
        if ref is not None:
            f.type_name = ref
        if default is not None:
            f.default_value = default


@functools.cache
def _build() -> WaymoMessages:
    pb, descriptor_pb2, descriptor_pool, message, message_factory = _import_protobuf("fpeval")
    fd = descriptor_pb2.FileDescriptorProto()
    fd.name = "fpeval/waymo_reduced.proto"
    fd.package = PACKAGE
    fd.syntax = "proto2"
    for name, fields, nested in _MESSAGES:
        msg = fd.message_type.add()
        msg.name = name
        _add_fields(descriptor_pb2, msg, fields)
        for sub_name, sub_fields in nested:
            sub = msg.nested_type.add()
            sub.name = sub_name
            _add_fields(descriptor_pb2, sub, sub_fields)
    pool = descriptor_pool.DescriptorPool()  # private pool: no clash with official modules
    pool.Add(fd)

    def cls(full_name: str):
        desc = pool.FindMessageTypeByName(f"{PACKAGE}.{full_name}")
        if hasattr(message_factory, "GetMessageClass"):  # protobuf >= 4.22
            return message_factory.GetMessageClass(desc)
        return message_factory.MessageFactory(pool).GetPrototype(desc)  # older releases

    return WaymoMessages(
        Label=cls("Label"), Box=cls("Label.Box"), Metadata=cls("Label.Metadata"),
        Object=cls("Object"), Objects=cls("Objects"), Transform=cls("Transform"),
        LaserCalibration=cls("LaserCalibration"), Context=cls("Context"), Frame=cls("Frame"),
        DecodeError=message.DecodeError, protobuf_version=pb.__version__,
    )


def messages(purpose: str = "Reading Waymo .bin files") -> WaymoMessages:
    """The message classes; raises MissingExtraError naming ``purpose`` if protobuf is absent."""
    _import_protobuf(purpose)
    return _build()


def field_table() -> dict[str, dict[str, tuple[int, str, str]]]:
    """``{message: {field: (number, type, label)}}`` as declared here (for the parity test)."""
    out: dict[str, dict[str, tuple[int, str, str]]] = {}
    for name, fields, nested in _MESSAGES:
        out[name] = {f[0]: (f[1], f[2], f[3]) for f in fields}
        for sub_name, sub_fields in nested:
            out[f"{name}.{sub_name}"] = {f[0]: (f[1], f[2], f[3]) for f in sub_fields}
    return out
