"""Every neurogaze bus message, defined once (protobuf ``neurogaze.v1``), with its encoding.

Typical use::

    from shared import messages as msgs

    block = msgs.sample_block(msgs.EegBlock, sample_uv, sample_index=k, acq_time_ns=t)
    payload = msgs.encode(block)
    same = msgs.decode(msgs.EegBlock, payload, key="neurogaze/lab1/eeg/raw")  # MessageError if foreign

For MCAP, each type's schema is ``(full_name(kind), "protobuf", file_descriptor_set())``.
"""

from shared.messages.blocks import (
    BLOCK_TYPES,
    block_array,
    check_block,
    features_arrays,
    features_message,
    n_samples,
    sample_block,
    stream_info,
    values_field,
)
from shared.messages.codec import (
    Anchor,
    MESSAGE_TYPES,
    Counter,
    DecodedPosition,
    Direction,
    EegBlock,
    EmgBlock,
    EndEffectorState,
    EventKind,
    Features,
    Header,
    Health,
    JointCommand,
    JointState,
    MessageError,
    ModelAnnouncement,
    RobotInfo,
    RobotTarget,
    ServiceState,
    SessionEvent,
    StreamHealth,
    StreamInfo,
    TrackerBlock,
    decode,
    encode,
    full_name,
    message_type,
)
from shared.messages.schema import PACKAGE, file_descriptor_proto, file_descriptor_set, render_proto

__all__ = [
    "Anchor",
    "BLOCK_TYPES",
    "MESSAGE_TYPES",
    "PACKAGE",
    "Counter",
    "DecodedPosition",
    "Direction",
    "EegBlock",
    "EmgBlock",
    "EndEffectorState",
    "EventKind",
    "Features",
    "Header",
    "Health",
    "JointCommand",
    "JointState",
    "MessageError",
    "ModelAnnouncement",
    "RobotInfo",
    "RobotTarget",
    "ServiceState",
    "SessionEvent",
    "StreamHealth",
    "StreamInfo",
    "TrackerBlock",
    "block_array",
    "check_block",
    "decode",
    "encode",
    "features_arrays",
    "features_message",
    "file_descriptor_proto",
    "file_descriptor_set",
    "full_name",
    "message_type",
    "n_samples",
    "render_proto",
    "sample_block",
    "stream_info",
    "values_field",
]
