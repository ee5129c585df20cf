"""Message classes of ``neurogaze.v1`` and their binary encoding, with clear errors for bad payloads.

The classes are made by the protobuf runtime from the descriptors of :mod:`shared.messages.schema`.
:func:`encode` and :func:`decode` add what protobuf alone does not: a payload of another type, a
truncated or corrupt one, or a block whose shape does not add up raises :class:`MessageError` naming
the expected type, the key it came on and what came instead, rather than yielding a half-filled
message.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

from google.protobuf import descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message
from google.protobuf.unknown_fields import UnknownFieldSet

from shared.messages import schema

__all__ = [
    "MessageError",
    "MESSAGE_TYPES",
    "Header",
    "EegBlock",
    "EmgBlock",
    "TrackerBlock",
    "Features",
    "DecodedPosition",
    "RobotTarget",
    "JointCommand",
    "JointState",
    "EndEffectorState",
    "SessionEvent",
    "ModelAnnouncement",
    "Counter",
    "StreamHealth",
    "Health",
    "StreamInfo",
    "RobotInfo",
    "Anchor",
    "EventKind",
    "ServiceState",
    "Direction",
    "message_type",
    "full_name",
    "encode",
    "decode",
]


class MessageError(ValueError):
    """A payload or message that is not what its key or type promises (expected vs. got in the text)."""


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(schema.file_descriptor_proto())


def _cls(name: str) -> type[Message]:
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{schema.PACKAGE}.{name}"))


Header = _cls("Header")
EegBlock = _cls("EegBlock")
EmgBlock = _cls("EmgBlock")
TrackerBlock = _cls("TrackerBlock")
Features = _cls("Features")
DecodedPosition = _cls("DecodedPosition")
RobotTarget = _cls("RobotTarget")
JointCommand = _cls("JointCommand")
JointState = _cls("JointState")
EndEffectorState = _cls("EndEffectorState")
SessionEvent = _cls("SessionEvent")
ModelAnnouncement = _cls("ModelAnnouncement")
Counter = _cls("Counter")
StreamHealth = _cls("StreamHealth")
Health = _cls("Health")
StreamInfo = _cls("StreamInfo")
Anchor = _cls("Anchor")
RobotInfo = _cls("RobotInfo")


class _Enum:
    """Names and numbers of one protobuf enum: ``EventKind.SESSION_START == 1``, ``EventKind.name(1)``."""

    def __init__(self, name: str) -> None:
        self._descriptor = _POOL.FindEnumTypeByName(f"{schema.PACKAGE}.{name}")
        prefix = self._descriptor.values[0].name.removesuffix("UNSPECIFIED")
        for value in self._descriptor.values:
            setattr(self, value.name.removeprefix(prefix), value.number)

    def name(self, number: int) -> str:
        """The short name of ``number`` (e.g. ``'SESSION_START'``); MessageError if unknown."""
        value = self._descriptor.values_by_number.get(number)
        if value is None:
            known = sorted(self._descriptor.values_by_number)
            raise MessageError(f"{self._descriptor.full_name}: expected one of {known}, got {number}")
        prefix = self._descriptor.values[0].name.removesuffix("UNSPECIFIED")
        return value.name.removeprefix(prefix)


EventKind = _Enum("EventKind")
ServiceState = _Enum("ServiceState")
Direction = _Enum("Direction")

# Every message type that travels on the bus on its own (Counter and StreamHealth only inside Health).
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.DESCRIPTOR.name: cls
    for cls in (
        EegBlock,
        EmgBlock,
        TrackerBlock,
        Features,
        DecodedPosition,
        RobotTarget,
        JointCommand,
        JointState,
        EndEffectorState,
        SessionEvent,
        ModelAnnouncement,
        Health,
        StreamInfo,
        Anchor,
        RobotInfo,
    )
}

M = TypeVar("M", bound=Message)


def message_type(kind: str | type[M]) -> type[M]:
    """The message class for ``kind``: a class, its short name (``'EegBlock'``) or full name.

    Raises
    ------
    MessageError
        If ``kind`` names no bus message type; the text lists the known ones.
    """
    if isinstance(kind, type):
        descriptor = getattr(kind, "DESCRIPTOR", None)
        if descriptor is not None and MESSAGE_TYPES.get(descriptor.name) is kind:
            return kind
        raise MessageError(f"expected a neurogaze message type, got {kind!r}")
    if not isinstance(kind, str):
        raise MessageError(f"expected a neurogaze message type or its name, got {kind!r}")
    name = kind.removeprefix(schema.PACKAGE + ".")
    try:
        return MESSAGE_TYPES[name]  # type: ignore[return-value]
    except KeyError:
        raise MessageError(
            f"unknown message type {kind!r}; expected one of {', '.join(MESSAGE_TYPES)}"
        ) from None


def full_name(kind: str | type[Message]) -> str:
    """Full protobuf name of a message type, e.g. ``'neurogaze.v1.EegBlock'`` (the MCAP schema name)."""
    return message_type(kind).DESCRIPTOR.full_name


# --- shape checks, cheap enough for every message ---------------------------------------------------


def _check_block(values_field: str) -> Callable[[Any], str | None]:
    def check(msg: Any) -> str | None:
        n_channels = msg.n_channels
        n_values = len(getattr(msg, values_field))
        if n_channels == 0:
            return "n_channels is 0"
        if n_values == 0 or n_values % n_channels:
            return f"{values_field} holds {n_values} values, not a positive multiple of n_channels={n_channels}"
        return None

    return check


def _check_features(msg: Any) -> str | None:
    n_inputs, n_u = msg.n_inputs, len(msg.u)
    if n_inputs == 0 or n_u == 0 or n_u % n_inputs:
        return f"u holds {n_u} values, not a positive multiple of n_inputs={n_inputs}"
    n_samples = n_u // n_inputs
    if len(msg.y) != msg.n_outputs * n_samples:
        return (
            f"y holds {len(msg.y)} values; expected n_outputs={msg.n_outputs} x {n_samples} samples"
        )
    return None


def _check_joint_state(msg: Any) -> str | None:
    if msg.velocity_rad_s and len(msg.velocity_rad_s) != len(msg.position_rad):
        return (
            f"velocity_rad_s has {len(msg.velocity_rad_s)} joints, position_rad {len(msg.position_rad)}"
        )
    return None


def _check_robot_info(msg: Any) -> str | None:
    if not msg.arm:
        return "arm is empty"
    if not msg.joint_names:
        return "joint_names is empty"
    if not 0 < msg.n_task <= len(msg.joint_names):
        return f"n_task={msg.n_task} for {len(msg.joint_names)} joints"
    return None


def _check_event(msg: Any) -> str | None:
    return "kind is EVENT_KIND_UNSPECIFIED" if msg.kind == 0 else None


def _check_info(msg: Any) -> str | None:
    if msg.n_channels == 0:
        return "n_channels is 0"
    if msg.channel_names and len(msg.channel_names) != msg.n_channels:
        return f"{len(msg.channel_names)} channel names for n_channels={msg.n_channels}"
    return None


_CHECKS: dict[type[Message], Callable[[Any], str | None]] = {
    EegBlock: _check_block("data_uv"),
    EmgBlock: _check_block("data_uv"),
    TrackerBlock: _check_block("position_m"),
    Features: _check_features,
    JointState: _check_joint_state,
    SessionEvent: _check_event,
    StreamInfo: _check_info,
    RobotInfo: _check_robot_info,
}


def _describe(payload: bytes | bytearray | memoryview) -> str:
    head = bytes(payload[:16]).hex(" ")
    more = " ..." if len(payload) > 16 else ""
    return f"{len(payload)} bytes [{head}{more}]"


def _guess(payload: bytes, expected: type[Message]) -> str:
    """Name the bus types ``payload`` parses cleanly as (only on the error path: it tries them all)."""
    fits = []
    for name, cls in MESSAGE_TYPES.items():
        if cls is expected:
            continue
        other = cls()
        try:
            other.ParseFromString(payload)
        except DecodeError:
            continue
        if not len(UnknownFieldSet(other)) and other.ByteSize() > 0:
            fits.append(name)
    return f" (it parses as {', '.join(fits)})" if fits else ""


# Per class: (has a header field, shape check or None); looked up once per message on the hot path.
_DECODE_PLAN: dict[type[Message], tuple[bool, Callable[[Any], str | None] | None]] = {
    cls: ("header" in cls.DESCRIPTOR.fields_by_name, _CHECKS.get(cls)) for cls in MESSAGE_TYPES.values()
}


def encode(msg: Message) -> bytes:
    """Serialize a bus message to its protobuf wire form, after the same shape checks as :func:`decode`.

    A message without a header gets an empty one (publishers fill it; see ``shared.service``).

    Raises
    ------
    MessageError
        If ``msg`` is not a neurogaze bus message or its shape does not add up (e.g. a block whose
        values are not a multiple of its channel count).
    """
    plan = _DECODE_PLAN.get(type(msg))
    if plan is None:
        cls = type(msg)
        raise MessageError(f"expected a neurogaze message to encode, got {cls.__module__}.{cls.__name__}")
    has_header, check = plan
    if check is not None:
        problem = check(msg)
        if problem is not None:
            raise MessageError(f"cannot encode {msg.DESCRIPTOR.full_name}: {problem}")
    if has_header and not msg.HasField("header"):
        msg.header.SetInParent()  # decode demands a header; an empty one costs two bytes
    return msg.SerializeToString()


def decode(kind: str | type[M], payload: bytes | bytearray | memoryview, *, key: str = "") -> M:
    """Parse ``payload`` as a message of type ``kind`` and check that it really is one.

    Parameters
    ----------
    kind
        The expected message class or its (short or full) name.
    payload
        The bytes that came off the bus or out of a file.
    key
        The key expression (or MCAP channel) the payload came on, quoted in errors.

    Returns
    -------
    Message
        The decoded message, of class ``kind``.

    Raises
    ------
    MessageError
        If the payload is not a protobuf message, holds fields ``kind`` does not define (a message of
        another type, or from a newer schema), lacks its header, or its shape does not add up.
    """
    cls = kind if kind in _DECODE_PLAN else message_type(kind)  # type: ignore[operator]
    has_header, check = _DECODE_PLAN[cls]  # type: ignore[index]
    data = payload if isinstance(payload, bytes) else bytes(payload)
    msg = cls()
    try:
        msg.ParseFromString(data)
    except DecodeError as exc:
        raise MessageError(
            f"expected {cls.DESCRIPTOR.full_name}{_on(key)}, got {_describe(data)} that protobuf "
            f"cannot parse ({exc})"
        ) from None
    if len(UnknownFieldSet(msg)):
        numbers = sorted({field.field_number for field in UnknownFieldSet(msg)})
        raise MessageError(
            f"expected {cls.DESCRIPTOR.full_name}{_on(key)}, got {_describe(data)} with fields "
            f"{numbers} it does not define: a message of another type or a newer schema"
            f"{_guess(data, cls)}"
        )
    if has_header and not msg.HasField("header"):
        raise MessageError(
            f"expected {cls.DESCRIPTOR.full_name}{_on(key)}, got {_describe(data)} without a header"
        )
    if check is not None:
        problem = check(msg)
        if problem is not None:
            raise MessageError(f"malformed {cls.DESCRIPTOR.full_name}{_on(key)}: {problem}")
    return msg  # type: ignore[return-value]


def _on(key: str) -> str:
    return f" on {key}" if key else ""
