"""The preprocessing service's body in this process, on a real Zenoh session over loopback (issue 17, item 3).

Raw EEG blocks go in on ``eeg/raw`` (with their ``StreamInfo``), tracker blocks on ``tracker/raw``,
a model on ``model/announce``; the :class:`Features` that come out, one per sample, are those of the
library's batch stages: ``FeatureExtractor(model).process(X)`` for u_k (eq. 7) and the position
low-pass and eq. (8) for y_k, with the same sample indices.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.preprocessing.__main__ import run as preprocessing_body
from shared import keys, messages
from shared.live.models import announcement
from shared.pipeline import FeatureExtractor, filter_positions
from tests.services.inprocess import Bus, counters, health_after, running, two_models

FIRST = 9_000_000
ACQ_NS = 1_700_000_000_000_000_000
SESSION = "inproc-preprocessing"
BLOCKS = (1, 5, 32, 2, 64, 11)


@pytest.fixture(scope="module")
def fitted():
    from shared.dsp import interpolate_positions
    from tests.recordings import make_recording

    model, other = two_models()
    X, labels, tt, tracked = make_recording(3, seconds=3.0, rate=500)
    Z = interpolate_positions(tt, tracked, X.shape[0])
    assert labels == model.channels == other.channels
    # The stream's columns in an order of their own, and one channel no model reads.
    perm = np.random.default_rng(11).permutation(len(labels))
    stream_labels = [labels[i] for i in perm] + ["EXG1"]
    S = np.column_stack([X[:, perm], np.random.default_rng(12).standard_normal(X.shape[0]) * 50.0])
    return model, other, X, Z, S, stream_labels


def _blocks(lo: int, hi: int):
    i, j = lo, 0
    while i < hi:
        k = min(hi, i + BLOCKS[j % len(BLOCKS)])
        yield i, k
        i, j = k, j + 1


def _eeg(S: np.ndarray, lo: int, hi: int):
    return messages.sample_block(messages.EegBlock, S[lo:hi], sample_index=FIRST + lo,
                                 acq_time_ns=ACQ_NS + lo * 2_000_000, session_id=SESSION)


def _u(features) -> np.ndarray:
    return np.array([list(f.u) for f in features])


class _Stream:
    """The bus side of one test: the publishers preprocessing reads and the features it writes."""

    def __init__(self, bus: Bus) -> None:
        site = bus.site
        self.features = bus.collect(keys.features(site), messages.Features)
        self.info = bus.publisher(keys.stream_info(site, "eeg"), messages.StreamInfo)
        self.announce = bus.publisher(keys.model_announce(site), messages.ModelAnnouncement)
        self.eeg = bus.publisher(keys.eeg_raw(site), messages.EegBlock)
        self.tracker = bus.publisher(keys.tracker_raw(site), messages.TrackerBlock)

    def declare(self, svc, labels) -> None:
        self.info.put(messages.stream_info(messages.EegBlock, labels, sample_rate_hz=500.0, session_id=SESSION))
        svc.log.wait("stream info")

    def use(self, svc, model, count: int = 1) -> str:
        msg, version = announcement(model, subject="B", session_id=SESSION)
        self.announce.put(msg)
        (in_use,) = svc.log.wait("model in use", count=count)[count - 1:count]
        assert in_use.model == version
        return version


def test_raw_eeg_in_gives_the_batch_features_out_one_per_sample(fitted):
    model, _, X, _, S, labels = fitted
    n = X.shape[0]
    want = FeatureExtractor(model).process(X)
    with Bus() as bus:
        io = _Stream(bus)
        with running("preprocessing", preprocessing_body, bus) as svc:
            io.eeg.put(_eeg(S, 0, 5))  # before any model: nothing is computed
            health_after(svc)
            assert io.features.snapshot() == []
            io.declare(svc, labels)
            version = io.use(svc, model)
            io.features.paced(_blocks(0, n), lambda lo, hi: io.eeg.put(_eeg(S, lo, hi)))
            got = io.features.wait_count(n)
            health = health_after(svc)
    assert len(got) == n and all(f.n_inputs == model.pca.n_components for f in got)
    assert [f.header.sample_index for f in got] == list(range(FIRST, FIRST + n))
    np.testing.assert_allclose(_u(got), want, rtol=0, atol=1e-9)
    assert {f.model_version for f in got} == {version}
    assert {f.header.session_id for f in got} == {SESSION}
    assert all(f.n_outputs == 0 and len(f.y) == 0 for f in got)  # no tracker: no y_k
    starts = {FIRST + lo: ACQ_NS + lo * 2_000_000 for lo, _ in _blocks(0, n)}
    stamp, expected = None, []
    for f in got:
        stamp = starts.get(f.header.sample_index, stamp)
        expected.append(stamp)
    assert [f.header.acq_time_ns for f in got] == expected
    assert health.model_version == version
    c = counters(health)
    assert c.get("wrong_channel_count", 0) == 0 and c.get("stream_mismatch", 0) == 0


def test_samples_before_the_stream_is_declared_are_counted_as_waiting_and_not_used(fitted):
    """A model is in use but no StreamInfo has said where its channels are: samples are counted
    (``waiting_for_model``) and dropped; once it comes, features flow from the next sample."""
    model, _, X, _, S, labels = fitted
    n = 400
    want = FeatureExtractor(model).process(X[100:n])
    with Bus() as bus:
        io = _Stream(bus)
        with running("preprocessing", preprocessing_body, bus) as svc:
            io.use(svc, model)
            io.eeg.put(_eeg(S, 0, 60))
            io.eeg.put(_eeg(S, 60, 100))
            early = health_after(svc)
            assert io.features.snapshot() == []
            io.declare(svc, labels)
            io.features.paced(_blocks(100, n), lambda lo, hi: io.eeg.put(_eeg(S, lo, hi)))
            got = io.features.wait_count(n - 100)
    assert counters(early)["waiting_for_model"] == 2  # per message, not per sample
    assert [f.header.sample_index for f in got] == list(range(FIRST + 100, FIRST + n))
    np.testing.assert_allclose(_u(got), want, rtol=0, atol=1e-9)


def test_samples_before_any_model_are_counted_as_waiting_for_model(fitted):
    _, _, _, _, S, labels = fitted
    with Bus() as bus:
        io = _Stream(bus)
        with running("preprocessing", preprocessing_body, bus) as svc:
            io.declare(svc, labels)
            io.eeg.put(_eeg(S, 0, 5))
            health = health_after(svc)
    assert counters(health).get("waiting_for_model", 0) == 1


def test_tracker_samples_give_y_k_for_the_eeg_samples_of_the_same_index(fitted):
    model, _, X, Z, S, labels = fitted
    n, tracked = X.shape[0], 1200  # the last samples come without a tracker sample
    want_u = FeatureExtractor(model).process(X)
    want_y = model.scaler.transform(filter_positions(Z[:tracked], model.config.position_filter))
    with Bus() as bus:
        io = _Stream(bus)
        with running("preprocessing", preprocessing_body, bus) as svc:
            io.declare(svc, labels)
            io.use(svc, model)

            def put(lo: int, hi: int) -> None:
                if lo < tracked:  # the tracker's block of the same samples goes first
                    io.tracker.put(messages.sample_block(messages.TrackerBlock, Z[lo:min(hi, tracked)],
                                                         sample_index=FIRST + lo, acq_time_ns=ACQ_NS))
                io.eeg.put(_eeg(S, lo, hi))

            io.features.paced(_blocks(0, n), put)
            got = io.features.wait_count(n)
    np.testing.assert_allclose(_u(got), want_u, rtol=0, atol=1e-9)
    assert all(f.n_outputs == 3 for f in got[:tracked]) and all(f.n_outputs == 0 for f in got[tracked:])
    np.testing.assert_allclose(np.array([list(f.y) for f in got[:tracked]]), want_y, rtol=0, atol=1e-9)


def test_blocks_of_the_wrong_width_and_non_finite_samples_are_counted_and_skipped(fitted):
    model, _, X, _, S, labels = fitted
    n, bad_row = 600, 250
    keep = np.r_[0:bad_row, bad_row + 1:n]
    want = FeatureExtractor(model).process(X[keep])  # the NaN sample never reaches the filters
    S = S[:n].copy()
    S[bad_row, 3] = np.nan
    with Bus() as bus:
        io = _Stream(bus)
        with running("preprocessing", preprocessing_body, bus) as svc:
            io.declare(svc, labels)
            io.use(svc, model)
            io.eeg.put(_eeg(S, 0, 100))
            narrow = messages.sample_block(messages.EegBlock, S[100:110, :-2], sample_index=FIRST + 100,
                                           acq_time_ns=ACQ_NS)
            io.eeg.put(narrow)
            io.features.paced(_blocks(100, n), lambda lo, hi: io.eeg.put(_eeg(S, lo, hi)))
            got = io.features.wait_count(n - 1)
            health = health_after(svc)
    assert [f.header.sample_index for f in got] == [FIRST + k for k in keep]
    np.testing.assert_allclose(_u(got), want, rtol=0, atol=1e-9)
    c = counters(health)
    assert c["wrong_channel_count"] == 1 and c["non_finite_samples"] == 1


def test_a_new_model_takes_over_between_two_samples_and_the_filters_carry_on(fitted):
    """Same channels and signal filter: eqs. (1)-(3) continue across the swap (no restart), and every
    sample from the first after the announcement carries the new model's u_k and version."""
    a, b, X, _, S, labels = fitted
    n, swap = X.shape[0], 700
    ext_a = FeatureExtractor(a)
    want_a = ext_a.process(X[:swap])
    ext_b = FeatureExtractor(b)
    ext_b.lowpass, ext_b.mean = ext_a.lowpass, ext_a.mean
    want_b = ext_b.process(X[swap:])
    with Bus() as bus:
        io = _Stream(bus)
        with running("preprocessing", preprocessing_body, bus) as svc:
            io.declare(svc, labels)
            v_a = io.use(svc, a)
            io.features.paced(_blocks(0, swap), lambda lo, hi: io.eeg.put(_eeg(S, lo, hi)))
            io.features.wait_count(swap)
            v_b = io.use(svc, b, count=2)
            io.features.paced(_blocks(swap, n), lambda lo, hi: io.eeg.put(_eeg(S, lo, hi)))
            got = io.features.wait_count(n)
    assert [f.model_version for f in got] == [v_a] * swap + [v_b] * (n - swap)
    assert got[swap].n_inputs == b.pca.n_components
    np.testing.assert_allclose(_u(got[:swap]), want_a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(_u(got[swap:]), want_b, rtol=0, atol=1e-9)
