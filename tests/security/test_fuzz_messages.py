"""Fuzz of every bus message decoder: whatever arrives on a key, ``decode`` returns a message of the
asked type or raises :class:`MessageError`, never anything else, within the per-example deadline.

Inputs are noise and mutations of a valid, filled-in message of every type (``mutate.mutated``);
a payload decoded as the wrong type is tried too (a foreign publisher on our key).  Whatever decode
accepts, encode accepts back: the shape checks of both sides agree.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import messages
from shared.messages import MessageError
from tests.security.mutate import FUZZ, examples, mutated


def _seed(kind: type) -> bytes:
    """A valid message of ``kind`` with every field set, encoded."""
    m = messages
    t = 1_700_000_000_000_000_000
    if kind in (m.EegBlock, m.EmgBlock):
        msg = m.sample_block(kind, np.arange(64, dtype=float).reshape(2, 32), sample_index=7, acq_time_ns=t,
                             session_id="s1")
    elif kind is m.TrackerBlock:
        msg = m.sample_block(kind, np.arange(6, dtype=float).reshape(2, 3), sample_index=7, acq_time_ns=t)
    elif kind is m.Features:
        msg = m.features_message(np.arange(8, dtype=float).reshape(2, 4), np.arange(6, dtype=float).reshape(2, 3),
                                 sample_index=7, acq_time_ns=t)
        msg.model_version = "abc"
    elif kind is m.StreamInfo:
        msg = m.stream_info(m.EegBlock, [f"C{i}" for i in range(32)], sample_rate_hz=500.0, source="synthetic",
                            device="dev")
    elif kind is m.SessionEvent:
        msg = m.SessionEvent(kind=m.EventKind.TRIAL_END, subject="B", experiment="I", phase="test", trial=2,
                             detail_json='{"metrics": {"cc": {"x": 0.8}}}')
    elif kind is m.JointCommand:
        msg = m.JointCommand(stop=True, reason="stopping")
        msg.velocity_rad_s.extend([0.1] * 7)
    elif kind is m.JointState:
        msg = m.JointState(sim_time_ns=5)
        msg.position_rad.extend([0.2] * 7)
        msg.velocity_rad_s.extend([0.1] * 7)
    elif kind is m.Health:
        msg = m.Health(service="decoder", host="h", pid=3, uptime_s=1.5, model_version="v", zenoh_id="z", mode="client")
        msg.streams.add(key="neurogaze/lab1/eeg/raw", messages=10, lost=1, rate_hz=500.0)
        msg.counters.add(name="bad_models", value=2.0)
    elif kind is m.ModelAnnouncement:
        msg = m.ModelAnnouncement(model_version="v1", uri="lake://x", sha256="00" * 32, subject="B",
                                  trained_on_session="s0", n_inputs=4, n_outputs=3, order=3, model=b'{"format": 1}',
                                  media_type="application/json")
    elif kind is m.RobotInfo:
        msg = m.RobotInfo(arm="panda", title="Franka Emika Panda", n_task=7, description="example-robot-data",
                          end_effector="panda_hand")
        msg.joint_names.extend([f"panda_joint{i}" for i in range(1, 8)])
    else:
        msg = kind()
        for f in kind.DESCRIPTOR.fields:
            if f.type == f.TYPE_DOUBLE and not getattr(f, "is_repeated", False):
                setattr(msg, f.name, 0.25)
    msg.header.seq, msg.header.publisher_id, msg.header.sample_index = 41, 99, 7
    msg.header.acq_time_ns, msg.header.send_time_ns = t, t + 1
    return m.encode(msg)


KINDS = sorted(messages.MESSAGE_TYPES.values(), key=lambda k: k.DESCRIPTOR.name)
SEEDS = {k: _seed(k) for k in KINDS}


def test_every_message_type_has_a_valid_seed():
    for kind, payload in SEEDS.items():
        assert type(messages.decode(kind, payload)) is kind


def _check(kind: type, payload: bytes) -> None:
    try:
        msg = messages.decode(kind, payload, key="neurogaze/lab1/fuzz")
    except MessageError as exc:
        assert str(exc), "a refusal says why"
        return
    assert type(msg) is kind
    messages.encode(msg)  # what decode accepts, encode accepts


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.DESCRIPTOR.name)
def test_mutated_payloads_decode_or_raise_message_error(kind):
    @settings(FUZZ, max_examples=examples(300))
    @given(payload=mutated(SEEDS[kind], header=64))
    def run(payload: bytes) -> None:
        _check(kind, payload)

    run()


@settings(FUZZ, max_examples=examples(1000))
@given(kind=st.sampled_from(KINDS), other=st.sampled_from(KINDS), noise=st.binary(max_size=4096))
def test_foreign_and_random_payloads_decode_or_raise_message_error(kind, other, noise):
    _check(kind, SEEDS[other])  # another type's payload on this key
    _check(kind, noise)
