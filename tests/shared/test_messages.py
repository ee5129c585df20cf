"""Message schemas: round trips, refused payloads, descriptors usable by other readers (MCAP)."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FieldDescriptor

from shared import messages as m
from shared.messages import schema


def _repeated(field) -> bool:
    # protobuf 7 dropped FieldDescriptor.label for is_repeated; older versions have only label.
    flag = getattr(field, "is_repeated", None)
    return bool(flag) if flag is not None else field.label == FieldDescriptor.LABEL_REPEATED


def _filled(cls, seed: int = 1):
    """An instance of ``cls`` with every field set to a non-default value (shapes kept consistent)."""
    rng = np.random.default_rng(seed)
    msg = cls()
    for field in cls.DESCRIPTOR.fields:
        if field.name == "header":
            h = msg.header
            h.seq, h.sample_index, h.acq_time_ns = 7, 1234, 1_700_000_000_000_000_000
            h.send_time_ns, h.publisher_id, h.session_id = 1_700_000_000_000_500_000, 2**63 + 5, "s-1"
            continue
        repeated = _repeated(field)
        t = field.type
        if t == FieldDescriptor.TYPE_MESSAGE:
            sub = getattr(msg, field.name)
            for i in range(2):
                item = sub.add()
                for f in item.DESCRIPTOR.fields:
                    _set_scalar(item, f, rng, i + 1)
        elif repeated:
            values = getattr(msg, field.name)
            n = 6 if field.name in ("data_uv", "position_m", "u") else 3
            if t == FieldDescriptor.TYPE_STRING:
                values.extend([f"ch{i}" for i in range(3)])
            else:
                values.extend(rng.normal(size=n).tolist())
        else:
            _set_scalar(msg, field, rng, 1)
    # Consistent shapes for the types whose checks demand them.
    if cls in m.BLOCK_TYPES:
        msg.n_channels = 3
    if cls is m.Features:
        msg.n_inputs, msg.n_outputs = 3, 1
        del msg.y[:]
        msg.y.extend([0.5, -0.5])
    if cls is m.StreamInfo:
        msg.n_channels = 3
    if cls is m.RobotInfo:
        msg.n_task = 2
    return msg


def _set_scalar(msg, field, rng, i):
    t = field.type
    if t == FieldDescriptor.TYPE_STRING:
        setattr(msg, field.name, f"{field.name}-{i}")
    elif t == FieldDescriptor.TYPE_BYTES:
        setattr(msg, field.name, b"\x00\x01model")
    elif t == FieldDescriptor.TYPE_BOOL:
        setattr(msg, field.name, True)
    elif t == FieldDescriptor.TYPE_ENUM:
        setattr(msg, field.name, field.enum_type.values[-1].number)
    elif t in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
        setattr(msg, field.name, float(rng.normal()))
    else:
        setattr(msg, field.name, 40 + i)


ALL_TYPES = list(m.MESSAGE_TYPES.values())


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.DESCRIPTOR.name)
def test_round_trip_every_type(cls):
    msg = _filled(cls)
    back = m.decode(cls, m.encode(msg), key="neurogaze/lab1/x")
    assert back == msg
    # Every field really travelled (a default value would not prove it).
    for field in cls.DESCRIPTOR.fields:
        if _repeated(field):
            assert len(getattr(back, field.name)) > 0, field.name
        elif field.type == FieldDescriptor.TYPE_MESSAGE:
            assert back.HasField(field.name)
        else:
            assert getattr(back, field.name) != field.default_value, field.name


@pytest.mark.parametrize(
    "sent, expected",
    [(a, b) for a, b in itertools.permutations(ALL_TYPES, 2)],
    ids=lambda c: c.DESCRIPTOR.name,
)
def test_payload_of_another_type_is_refused(sent, expected):
    payload = m.encode(_filled(sent))
    with pytest.raises(m.MessageError) as err:
        m.decode(expected, payload, key="neurogaze/lab1/eeg/raw")
    text = str(err.value)
    assert expected.DESCRIPTOR.full_name in text and "neurogaze/lab1/eeg/raw" in text
    assert sent.DESCRIPTOR.name in text  # the error says what it looks like instead


def test_field_numbers_are_unique_across_types():
    seen: dict[int, str] = {}
    for spec in schema.MESSAGES:
        if spec.name in ("Header", "Counter", "StreamHealth"):  # never sent on their own
            continue
        for field in spec.fields:
            if field.name == "header":
                assert field.number == 1, spec.name
                continue
            assert field.number not in seen, f"{spec.name}.{field.name} reuses {seen.get(field.number)}"
            seen[field.number] = f"{spec.name}.{field.name}"
            if spec.name in ("EegBlock", "EmgBlock", "TrackerBlock", "Features"):
                assert field.number <= 15, "500 Hz fields keep one-byte tags"


@pytest.mark.parametrize(
    "payload, needle",
    [
        (b"\xff\xff\xff\xff", "cannot parse"),
        (b"", "without a header"),
        (b"not a protobuf message at all", "cannot parse"),
    ],
)
def test_malformed_payloads(payload, needle):
    with pytest.raises(m.MessageError, match=needle):
        m.decode(m.EegBlock, payload)


def test_truncated_payload_is_refused():
    payload = m.encode(m.sample_block(m.EegBlock, np.arange(32.0), sample_index=1, acq_time_ns=2))
    with pytest.raises(m.MessageError, match="cannot parse"):
        m.decode(m.EegBlock, payload[:-5])


def test_shape_errors_on_encode_and_decode():
    block = m.sample_block(m.EegBlock, np.ones((2, 4)), sample_index=0, acq_time_ns=1)
    block.data_uv.append(1.0)  # 9 values for 4 channels
    with pytest.raises(m.MessageError, match="9 values, not a positive multiple of n_channels=4"):
        m.encode(block)
    raw = block.SerializeToString()  # what a foreign publisher might send
    with pytest.raises(m.MessageError, match="malformed neurogaze.v1.EegBlock on k: data_uv holds 9"):
        m.decode(m.EegBlock, raw, key="k")
    event = m.SessionEvent()
    event.header.seq = 1
    with pytest.raises(m.MessageError, match="EVENT_KIND_UNSPECIFIED"):
        m.encode(event)


def test_unknown_types_and_foreign_objects():
    with pytest.raises(m.MessageError, match="unknown message type 'Eeg'; expected one of EegBlock"):
        m.decode("Eeg", b"")
    with pytest.raises(m.MessageError, match="expected a neurogaze message to encode"):
        m.encode(descriptor_pb2.FileDescriptorProto())
    with pytest.raises(m.MessageError, match="expected a neurogaze message type"):
        m.message_type(dict)
    assert m.message_type("neurogaze.v1.JointState") is m.JointState
    assert m.full_name("Features") == "neurogaze.v1.Features"


def test_enums():
    assert m.EventKind.SESSION_START == 1 and m.EventKind.name(4) == "PHASE_END"
    with pytest.raises(m.MessageError, match="expected one of"):
        m.EventKind.name(99)


def test_sample_blocks_one_and_many_samples():
    one = np.linspace(-100, 100, 32)
    msg = m.decode(m.EegBlock, m.encode(m.sample_block(m.EegBlock, one, sample_index=9, acq_time_ns=5)))
    assert m.block_array(msg).shape == (1, 32) and np.array_equal(m.block_array(msg)[0], one)
    assert m.n_samples(msg) == 1 and msg.header.sample_index == 9
    many = np.random.default_rng(0).normal(size=(10, 3))
    tracker = m.sample_block(m.TrackerBlock, many, sample_index=0, acq_time_ns=1, session_id="s")
    back = m.decode("TrackerBlock", m.encode(tracker))
    assert np.array_equal(m.block_array(back), many)  # float64 on the wire: exact
    assert m.n_samples(back) == 10 and back.header.session_id == "s"
    assert m.values_field(m.TrackerBlock) == "position_m"
    with pytest.raises(m.MessageError, match=r"got \(2, 2, 2\)"):
        m.sample_block(m.EegBlock, np.ones((2, 2, 2)), sample_index=0, acq_time_ns=0)
    with pytest.raises(m.MessageError, match="expected a sample block type"):
        m.sample_block(m.Features, [1.0], sample_index=0, acq_time_ns=0)


def test_features_helpers():
    u = np.arange(8.0).reshape(2, 4)
    y = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    msg = m.decode(m.Features, m.encode(m.features_message(u, y, sample_index=3, acq_time_ns=4)))
    u2, y2 = m.features_arrays(msg)
    assert np.array_equal(u2, u) and np.array_equal(y2, y) and m.n_samples(msg) == 2
    test_phase = m.decode(m.Features, m.encode(m.features_message(u[0], sample_index=3, acq_time_ns=4)))
    assert m.features_arrays(test_phase)[1] is None
    with pytest.raises(m.MessageError, match=r"expected shape \(2, l\)"):
        m.features_message(u, y[0:1], sample_index=0, acq_time_ns=0)


def test_check_block_against_stream_info():
    names = [f"E{i}" for i in range(32)]
    info = m.decode(m.StreamInfo, m.encode(m.stream_info(m.EegBlock, names, sample_rate_hz=500.0)))
    assert info.unit == "uV" and info.stream == "eeg" and info.message_type == "neurogaze.v1.EegBlock"
    good = m.sample_block(m.EegBlock, np.zeros(32), sample_index=0, acq_time_ns=0)
    m.check_block(good, info)
    bad = m.sample_block(m.EegBlock, np.zeros(31), sample_index=0, acq_time_ns=0)
    with pytest.raises(m.MessageError) as err:
        m.check_block(bad, info, key="neurogaze/lab1/eeg/raw")
    assert str(err.value) == ("eeg block on neurogaze/lab1/eeg/raw has 31 channels; stream declares 32 "
                              "(E0, E1, E2, E3, ...)")
    emg = m.sample_block(m.EmgBlock, np.zeros(32), sample_index=0, acq_time_ns=0)
    with pytest.raises(m.MessageError, match="is neurogaze.v1.EmgBlock; stream declares neurogaze.v1.EegBlock"):
        m.check_block(emg, info)
    with pytest.raises(m.MessageError, match="positive sample rate"):
        m.stream_info(m.EegBlock, names, sample_rate_hz=0)


def test_descriptor_set_loads_in_a_fresh_pool_and_decodes_our_bytes():
    fds = descriptor_pb2.FileDescriptorSet.FromString(m.file_descriptor_set())
    assert [f.name for f in fds.file] == [schema.PROTO_FILE] and not fds.file[0].dependency
    pool = descriptor_pool.DescriptorPool()
    for file in fds.file:
        pool.Add(file)
    for name, cls in m.MESSAGE_TYPES.items():
        other = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"neurogaze.v1.{name}"))
        original = _filled(cls)
        parsed = other.FromString(m.encode(original))
        assert parsed.SerializeToString(deterministic=True) == original.SerializeToString(deterministic=True)
        assert parsed.header.seq == 7


def test_committed_proto_file_matches_the_schema():
    committed = (Path(schema.__file__).parent / "neurogaze.proto").read_text()
    assert committed == schema.render_proto(), "run: python -m shared.messages --proto > shared/messages/neurogaze.proto"


def test_schema_embedded_in_mcap_decodes_with_only_the_file():
    """What Foxglove and the official readers do: take the schema record, build the type, decode."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start()
    schema_id = writer.register_schema(name=m.full_name(m.EegBlock), encoding="protobuf",
                                       data=m.file_descriptor_set())
    channel = writer.register_channel(topic="/eeg/raw", message_encoding="protobuf", schema_id=schema_id)
    sent = []
    for k in range(5):
        block = m.sample_block(m.EegBlock, np.full(32, float(k)), sample_index=k, acq_time_ns=1000 + k)
        block.header.seq = k
        sent.append(block)
        writer.add_message(channel, log_time=1000 + k, data=m.encode(block), publish_time=1000 + k,
                           sequence=k)
    writer.finish()
    buf.seek(0)
    decoded = []
    for mcap_schema, _channel, message in make_reader(buf).iter_messages():
        pool = descriptor_pool.DescriptorPool()
        for file in descriptor_pb2.FileDescriptorSet.FromString(mcap_schema.data).file:
            pool.Add(file)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(mcap_schema.name))
        msg = cls.FromString(message.data)
        decoded.append((message.sequence, msg.header.sample_index, list(msg.data_uv)))
    assert decoded == [(k, k, [float(k)] * 32) for k in range(5)]
