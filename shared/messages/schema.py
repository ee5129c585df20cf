"""The neurogaze message schemas, defined once, as protobuf descriptors built in code.

Every message travelling on the bus (and, later, stored in MCAP) is one of the protobuf messages of the
package ``neurogaze.v1`` declared below.  The declaration here is the single source of truth:

* :func:`file_descriptor_proto` builds the ``FileDescriptorProto`` from it, so no ``protoc`` is needed
  at install or run time, and the message classes come from the protobuf runtime's own
  ``message_factory``;
* :func:`file_descriptor_set` serializes that file as a ``FileDescriptorSet``: the MCAP "protobuf"
  schema encoding that Foxglove and the official MCAP readers decode;
* :func:`render_proto` writes the same declaration as ``.proto`` text (the committed
  ``neurogaze.proto`` beside this module, kept equal to it by a test) for users of other languages.

Why protobuf: it is compact for the 500 Hz sample streams, evolves field by field over months of
recordings, and plots by path in Foxglove (``/eeg/raw.data_uv[3]``).  Units are in the field names:
microvolts (``_uv``), metres (``_m``), radians (``_rad``), nanoseconds (``_ns``).

Field numbers: ``header`` is field 1 of every bus message; every other field number is used by one
message type only (EEG 2-3, EMG 4-5, tracker 6-7, features 8-11, ... up to 15 on the 500 Hz path, so
their tags stay one byte).  Protobuf itself cannot tell two types of equal layout apart, so without
this a features payload would parse cleanly as an EEG block; with it, a payload of another type shows
up as unknown fields, which :func:`shared.messages.decode` refuses.  Never renumber a field: add new
ones with fresh numbers (the recordings of past months depend on it).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from google.protobuf import descriptor_pb2

__all__ = [
    "PACKAGE",
    "PROTO_FILE",
    "FieldSpec",
    "MessageSpec",
    "EnumSpec",
    "MESSAGES",
    "ENUMS",
    "file_descriptor_proto",
    "file_descriptor_set",
    "render_proto",
]

PACKAGE = "neurogaze.v1"
PROTO_FILE = "neurogaze/v1/neurogaze.proto"

_F = descriptor_pb2.FieldDescriptorProto

# proto type name -> descriptor type, for scalar fields.
_SCALARS = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64,
    "int32": _F.TYPE_INT32,
    "uint32": _F.TYPE_UINT32,
    "fixed64": _F.TYPE_FIXED64,
    "sfixed64": _F.TYPE_SFIXED64,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}


@dataclass(frozen=True)
class FieldSpec:
    """One field: proto type (a scalar name, or a message/enum name of this package), number, doc."""

    name: str
    type: str
    number: int
    doc: str
    repeated: bool = False


@dataclass(frozen=True)
class MessageSpec:
    """One message type of the package."""

    name: str
    doc: str
    fields: tuple[FieldSpec, ...]


@dataclass(frozen=True)
class EnumSpec:
    """One enum type of the package; ``values`` are (name, number, doc), the first being 0."""

    name: str
    doc: str
    values: tuple[tuple[str, int, str], ...]


def _f(name: str, type_: str, number: int, doc: str) -> FieldSpec:
    return FieldSpec(name, type_, number, doc)


def _r(name: str, type_: str, number: int, doc: str) -> FieldSpec:
    return FieldSpec(name, type_, number, doc, repeated=True)


_HEADER = _f("header", "Header", 1, "Stamps for loss, reordering and latency measurement.")

ENUMS: tuple[EnumSpec, ...] = (
    EnumSpec(
        "EventKind",
        "What a SessionEvent marks.",
        (
            ("EVENT_KIND_UNSPECIFIED", 0, "Never sent; a decoder seeing it has a foreign payload."),
            ("EVENT_KIND_SESSION_START", 1, "A session begins (subject, experiment set)."),
            ("EVENT_KIND_SESSION_END", 2, "A session ends."),
            ("EVENT_KIND_PHASE_START", 3, "A phase begins: 'calibration' or 'test'."),
            ("EVENT_KIND_PHASE_END", 4, "A phase ends."),
            ("EVENT_KIND_TRIAL_START", 5, "A trial (one recording) begins."),
            ("EVENT_KIND_TRIAL_END", 6, "A trial ends."),
            ("EVENT_KIND_MARKER", 7, "A free marker; detail_json says what."),
        ),
    ),
    EnumSpec(
        "ServiceState",
        "Life cycle of a service, as its health reports it.",
        (
            ("SERVICE_STATE_UNSPECIFIED", 0, "Never sent."),
            ("SERVICE_STATE_STARTING", 1, "Declaring its publishers and subscribers."),
            ("SERVICE_STATE_RUNNING", 2, "Ready: its liveliness token is declared."),
            ("SERVICE_STATE_STOPPING", 3, "Shutting down after SIGINT/SIGTERM."),
        ),
    ),
    EnumSpec(
        "Direction",
        "Whether a service publishes or subscribes a stream.",
        (
            ("DIRECTION_UNSPECIFIED", 0, "Never sent."),
            ("DIRECTION_PUBLISHED", 1, "The service publishes this key."),
            ("DIRECTION_SUBSCRIBED", 2, "The service subscribes to this key."),
        ),
    ),
)

MESSAGES: tuple[MessageSpec, ...] = (
    MessageSpec(
        "Header",
        "Carried by every message as field 1, so gaps, reordering and latency can be measured at any hop.",
        (
            _f("seq", "uint64", 1, "Stream sequence number: 0 for a publisher's first message, +1 per message."),
            _f("sample_index", "uint64", 2, "Acquisition sample index of the (first) sample this message is about."),
            _f("acq_time_ns", "sfixed64", 3, "Acquisition time of that sample, ns since the Unix epoch, acquisition clock."),
            _f("send_time_ns", "sfixed64", 4, "Publisher's clock when the message was put, ns since the Unix epoch."),
            _f("publisher_id", "fixed64", 5, "Random per publisher instance: a new value means the sequence restarted."),
            _f("session_id", "string", 6, "Session this message belongs to; empty outside a session."),
        ),
    ),
    MessageSpec(
        "EegBlock",
        "EEG samples, row-major [n_samples][n_channels]; one sample per message on the real-time path.",
        (
            _HEADER,
            _f("n_channels", "uint32", 2, "Channels per sample (K of the paper, 32 for the Biosemi cap)."),
            _r("data_uv", "double", 3, "Potentials in microvolts, n_samples * n_channels values."),
        ),
    ),
    MessageSpec(
        "EmgBlock",
        "Surface EMG samples, row-major [n_samples][n_channels].",
        (
            _HEADER,
            _f("n_channels", "uint32", 4, "Channels per sample (5 upper-arm muscles in the paper)."),
            _r("data_uv", "double", 5, "Potentials in microvolts, n_samples * n_channels values."),
        ),
    ),
    MessageSpec(
        "TrackerBlock",
        "Position-tracker samples Z_i (Sec. II-B), row-major [n_samples][n_channels].",
        (
            _HEADER,
            _f("n_channels", "uint32", 6, "Coordinates per sample: x, y, z per sensor (3 for one sensor)."),
            _r("position_m", "double", 7, "Positions in metres from the user's shoulder, n_samples * n_channels values."),
        ),
    ),
    MessageSpec(
        "Features",
        "Model inputs u_k (PCA projection, eq. 7) and, while calibrating, scaled outputs y_k (eq. 8).",
        (
            _HEADER,
            _f("n_inputs", "uint32", 8, "m, the number of principal components kept."),
            _r("u", "double", 9, "u_k, row-major [n_samples][n_inputs]."),
            _f("n_outputs", "uint32", 10, "l, outputs per sample (3), or 0 when no tracker is present."),
            _r("y", "double", 11, "y_k in [-1, 1] (eq. 8), row-major [n_samples][n_outputs]."),
            _f("model_version", "string", 12, "Model whose selection and PCA made u_k: the decoder uses the same one."),
        ),
    ),
    MessageSpec(
        "DecodedPosition",
        "The decoder's estimate for one sample: y_k of eq. 9 and Z_i recovered by inverting eq. 8.",
        (
            _HEADER,
            _f("x_m", "double", 16, "Z_1, metres, tracker frame."),
            _f("y_m", "double", 17, "Z_2, metres, tracker frame."),
            _f("z_m", "double", 18, "Z_3, metres, tracker frame."),
            _r("y", "double", 19, "y_k, the model's scaled output (eq. 9)."),
            _f("model_version", "string", 20, "Version of the model that produced it (changes on hot-swap)."),
        ),
    ),
    MessageSpec(
        "RobotTarget",
        "Desired end-effector position Z_d of eq. (25), robot base frame, after the workspace map.",
        (
            _HEADER,
            _f("x_m", "double", 21, "Metres, robot base frame."),
            _f("y_m", "double", 22, "Metres, robot base frame."),
            _f("z_m", "double", 23, "Metres, robot base frame."),
        ),
    ),
    MessageSpec(
        "JointCommand",
        "Joint velocity command q-dot of eq. (25), one per control period.",
        (
            _HEADER,
            _r("velocity_rad_s", "double", 24, "Joint velocities, radians per second, joint order of the robot model."),
            _f("stop", "bool", 25, "True when the watchdog holds the robot (velocities are then zero)."),
            _f("reason", "string", 26, "Why the robot is stopped; empty while running."),
        ),
    ),
    MessageSpec(
        "JointState",
        "Measured (or simulated) joint state.",
        (
            _HEADER,
            _r("position_rad", "double", 27, "Joint angles q, radians."),
            _r("velocity_rad_s", "double", 28, "Joint velocities, radians per second."),
            _f("sim_time_ns", "sfixed64", 29, "Simulator time of this state, ns (0 on real hardware)."),
        ),
    ),
    MessageSpec(
        "EndEffectorState",
        "End-effector pose Z of eq. (25), robot base frame.",
        (
            _HEADER,
            _f("x_m", "double", 30, "Metres."),
            _f("y_m", "double", 31, "Metres."),
            _f("z_m", "double", 32, "Metres."),
            _f("qw", "double", 33, "Orientation quaternion, scalar part."),
            _f("qx", "double", 34, "Orientation quaternion, x."),
            _f("qy", "double", 35, "Orientation quaternion, y."),
            _f("qz", "double", 36, "Orientation quaternion, z."),
            _f("sim_time_ns", "sfixed64", 37, "Simulator time of this state, ns (0 on real hardware)."),
        ),
    ),
    MessageSpec(
        "SessionEvent",
        "Session and phase boundaries; the session id is in the header.",
        (
            _HEADER,
            _f("kind", "EventKind", 38, "What this event marks."),
            _f("subject", "string", 39, "Subject code, e.g. 'B'."),
            _f("experiment", "string", 40, "Experiment of the paper: 'I', 'I*', 'II' or 'III'."),
            _f("phase", "string", 41, "'calibration' or 'test' for phase events."),
            _f("trial", "uint32", 42, "Trial number within the phase."),
            _f("detail_json", "string", 43, "Anything else, as one JSON object (low rate)."),
        ),
    ),
    MessageSpec(
        "ModelAnnouncement",
        "A fitted model made available; decoders hot-swap to it.",
        (
            _HEADER,
            _f("model_version", "string", 44, "Unique version string of the model."),
            _f("uri", "string", 45, "Where the model can be fetched (file path under the lake root), if not inline."),
            _f("sha256", "string", 46, "Hex SHA-256 of the serialized model."),
            _f("subject", "string", 47, "Subject the model was trained for."),
            _f("trained_on_session", "string", 48, "Session id of the training data."),
            _f("n_inputs", "uint32", 49, "m, inputs per sample."),
            _f("n_outputs", "uint32", 50, "l, outputs per sample."),
            _f("order", "uint32", 51, "n, the state dimension of eq. 9."),
            _f("model", "bytes", 52, "The serialized model itself, so a decoder on another host needs no shared disk."),
            _f("media_type", "string", 53, "Media type of `model`, e.g. 'application/json'."),
        ),
    ),
    MessageSpec(
        "Counter",
        "A named figure a service reports in its health.",
        (
            _f("name", "string", 1, "What is counted."),
            _f("value", "double", 2, "Its value."),
        ),
    ),
    MessageSpec(
        "StreamHealth",
        "Counts and latency of one stream as one service sees it.",
        (
            _f("key", "string", 1, "Zenoh key expression of the stream."),
            _f("direction", "Direction", 2, "Published or subscribed."),
            _f("message_type", "string", 3, "Full protobuf name of the stream's messages."),
            _f("policy", "string", 4, "Queue or congestion policy: 'block', 'drop', 'fifo', 'ring', 'inline'."),
            _f("messages", "uint64", 5, "Messages published or received."),
            _f("samples", "uint64", 6, "Samples in them (a block holds several)."),
            _f("lost", "uint64", 7, "Messages missing by sequence number (still missing now)."),
            _f("reordered", "uint64", 8, "Messages that arrived after a later one."),
            _f("duplicates", "uint64", 9, "Messages seen twice."),
            _f("restarts", "uint64", 10, "Times a new publisher instance appeared after another."),
            _f("malformed", "uint64", 11, "Payloads refused (foreign, corrupt, wrong shape)."),
            _f("skipped_samples", "uint64", 12, "Forward jumps of the acquisition sample index beyond the block."),
            _f("rate_hz", "double", 13, "Messages per second over the recent window."),
            _f("latency_p50_ms", "double", 14, "Publisher send to receipt here, median over the recent window."),
            _f("latency_p99_ms", "double", 15, "Publisher send to receipt here, 99th percentile."),
            _f("latency_max_ms", "double", 16, "Publisher send to receipt here, maximum over the window."),
            _f("acq_latency_p50_ms", "double", 17, "Acquisition time to receipt here, median."),
            _f("acq_latency_p99_ms", "double", 18, "Acquisition time to receipt here, 99th percentile."),
            _f("handler_p50_ms", "double", 19,
               "Receipt here to the end of this service's handler (with what it published), median."),
            _f("handler_p99_ms", "double", 20, "Receipt here to the end of the handler, 99th percentile."),
            _f("superseded", "uint64", 21,
               "Messages a newer one replaced in a newest-only (ring) queue before they were read: "
               "gaps by design, counted here instead of in lost."),
        ),
    ),
    MessageSpec(
        "Health",
        "A service's status, answered by its health queryable.",
        (
            _HEADER,
            _f("service", "string", 54, "Service name, e.g. 'decoder'."),
            _f("host", "string", 55, "Host name the service runs on."),
            _f("pid", "uint32", 56, "Process id."),
            _f("state", "ServiceState", 57, "Life-cycle state."),
            _f("uptime_s", "double", 58, "Seconds since the service started."),
            _f("model_version", "string", 59, "Model in use, if the service uses one."),
            _r("streams", "StreamHealth", 60, "One entry per published or subscribed stream."),
            _r("counters", "Counter", 61, "Service-specific figures."),
            _f("zenoh_id", "string", 62, "Zenoh session id of the service."),
            _f("mode", "string", 63, "Zenoh mode: 'router', 'peer' or 'client'."),
            _f("software_version", "string", 64, "neurogaze version."),
        ),
    ),
    MessageSpec(
        "StreamInfo",
        "Declares a sample stream once (channels, units, rate) so receivers validate blocks against it.",
        (
            _HEADER,
            _f("stream", "string", 65, "Stream name: 'eeg', 'emg' or 'tracker'."),
            _f("message_type", "string", 66, "Full protobuf name of the stream's blocks."),
            _f("n_channels", "uint32", 67, "Channels per sample."),
            _r("channel_names", "string", 68, "One name per channel, e.g. 10-20 labels, or x, y, z."),
            _f("unit", "string", 69, "Unit of the values: 'uV' or 'm'."),
            _f("sample_rate_hz", "double", 70, "Nominal sample rate (500 Hz on the real-time path)."),
            _f("source", "string", 71, "Acquisition source, e.g. 'synthetic', 'lsl', 'bdf'."),
            _f("device", "string", 72, "Device description, e.g. 'Biosemi ActiveTwo'."),
        ),
    ),
    MessageSpec(
        "Anchor",
        "A known point the person looks at (a drift check, issue 15): the decoder fuses it as a position "
        "measurement for the samples header.sample_index <= k < end_index.",
        (
            _HEADER,
            _f("x_m", "double", 73, "The point, metres, positions' (tracker) frame."),
            _f("y_m", "double", 74, "The point, metres, positions' (tracker) frame."),
            _f("z_m", "double", 75, "The point, metres, positions' (tracker) frame."),
            _f("end_index", "uint64", 76, "One past the last acquisition sample index at which the person looks at it."),
            _f("sd_m", "double", 77, "Standard deviation of the anchor, metres; 0: the decoder's default."),
            _f("check_id", "uint32", 78, "Number of the drift check within the session, from 1."),
            _f("source", "string", 79, "What gave the point, e.g. 'drift-check', 'robot', 'screen'."),
            _f("move_from_index", "uint64", 80, "Sample index from which the person is asked to move the eyes to it."),
            _f("dwell_from_index", "uint64", 81, "Sample index from which the person fixates it (anchors start later, once settled)."),
        ),
    ),
    MessageSpec(
        "RobotInfo",
        "Declares the arm a robot (the simulator, or a driver of real hardware) is, four times a second, so that "
        "controllers, sessions, the recorder and the live view use the same arm (issue 18).",
        (
            _HEADER,
            _f("arm", "string", 82, "Registry name of the arm (shared.robot.arms): 'pa10', 'panda', 'xarm7', 'ur5', 'jaco', 'so101'."),
            _f("title", "string", 83, "Maker and model, e.g. 'Franka Emika Panda'."),
            _r("joint_names", "string", 84, "The joints of JointState and JointCommand, in their order."),
            _f("n_task", "uint32", 85, "d of eq. (25): the first n_task joints follow the target."),
            _f("description", "string", 86, "Where the arm's description (URDF or MJCF) comes from."),
            _f("end_effector", "string", 87, "The description's end-effector link (or site)."),
        ),
    ),
)

_MESSAGE_NAMES = {m.name for m in MESSAGES}
_ENUM_NAMES = {e.name for e in ENUMS}


@lru_cache(maxsize=1)
def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """Build the ``FileDescriptorProto`` of ``neurogaze.v1`` from :data:`MESSAGES` and :data:`ENUMS`.

    Returns
    -------
    descriptor_pb2.FileDescriptorProto
        A proto3 file with no imports; callers must not modify it (it is cached).
    """
    fd = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package=PACKAGE, syntax="proto3")
    for enum in ENUMS:
        e = fd.enum_type.add(name=enum.name)
        for value_name, number, _doc in enum.values:
            e.value.add(name=value_name, number=number)
    for message in MESSAGES:
        m = fd.message_type.add(name=message.name)
        for spec in message.fields:
            field = m.field.add(name=spec.name, number=spec.number, json_name=_json_name(spec.name))
            field.label = _F.LABEL_REPEATED if spec.repeated else _F.LABEL_OPTIONAL
            if spec.type in _SCALARS:
                field.type = _SCALARS[spec.type]
            elif spec.type in _MESSAGE_NAMES:
                field.type = _F.TYPE_MESSAGE
                field.type_name = f".{PACKAGE}.{spec.type}"
            elif spec.type in _ENUM_NAMES:
                field.type = _F.TYPE_ENUM
                field.type_name = f".{PACKAGE}.{spec.type}"
            else:  # a typo in the table above: fail at import, not on the wire
                raise ValueError(f"{message.name}.{spec.name}: unknown type {spec.type!r}")
    return fd


def _json_name(name: str) -> str:
    # protoc fills json_name with the lowerCamelCase form; doing the same keeps our descriptors equal to
    # what protoc makes of neurogaze.proto.
    head, *rest = name.split("_")
    return head + "".join(part[:1].upper() + part[1:] for part in rest)


@lru_cache(maxsize=1)
def file_descriptor_set() -> bytes:
    """Serialized ``FileDescriptorSet`` holding ``neurogaze.proto``: the MCAP schema data of every type.

    The file has no dependencies, so this one set is complete for each message type; an MCAP schema
    record uses it with ``encoding="protobuf"`` and ``name`` set to the full message name.
    """
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(file_descriptor_proto())
    return fds.SerializeToString()


def _comment(doc: str, indent: str) -> list[str]:
    return [f"{indent}// {doc}"]


def render_proto() -> str:
    """The schemas as ``.proto`` text (what ``neurogaze.proto`` beside this module holds)."""
    lines = [
        "// neurogaze message schemas. GENERATED from shared/messages/schema.py: edit that, then run",
        "// `python -m shared.messages --proto > shared/messages/neurogaze.proto`.",
        "// Field 1 is the header of every bus message; every other field number belongs to one message",
        "// type only, so a payload of one type never parses cleanly as another. Never renumber.",
        'syntax = "proto3";',
        "",
        f"package {PACKAGE};",
        "",
    ]
    for enum in ENUMS:
        lines += _comment(enum.doc, "")
        lines.append(f"enum {enum.name} {{")
        for value_name, number, doc in enum.values:
            lines += _comment(doc, "  ")
            lines.append(f"  {value_name} = {number};")
        lines += ["}", ""]
    for message in MESSAGES:
        lines += _comment(message.doc, "")
        lines.append(f"message {message.name} {{")
        for spec in message.fields:
            lines += _comment(spec.doc, "  ")
            label = "repeated " if spec.repeated else ""
            lines.append(f"  {label}{spec.type} {spec.name} = {spec.number};")
        lines += ["}", ""]
    return "\n".join(lines)
