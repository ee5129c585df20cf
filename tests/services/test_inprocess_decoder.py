"""The decoder service's body in this process, on a real Zenoh session over loopback (issue 17, item 3).

Features go in on ``features``, model announcements on ``model/announce``, anchors on ``anchors``; the
decoded positions that come out on ``decoder/position`` are those of the library's batch decoder
(:class:`shared.pipeline.PositionDecoder`), to 1e-9.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.decoder.__main__ import run as decoder_body
from shared import keys, messages
from shared.anchors import AnchorNoise
from shared.live.models import announcement
from shared.pipeline import FeatureExtractor, PositionDecoder
from tests.services.inprocess import Bus, counters, health_after, running, two_models

FIRST = 7_000_000  # sample index of the recording's first sample (the 500 Hz clock's, in a live session)
ACQ_NS = 1_700_000_000_000_000_000
SESSION = "inproc-decoder"
BLOCKS = (1, 7, 50, 3, 120, 19)  # irregular message sizes, as acquisition's blocks make them


@pytest.fixture(scope="module")
def fitted():
    from tests.recordings import make_recording

    model, other = two_models()
    X, _, _, _ = make_recording(3, seconds=4.0, rate=500)
    return model, other, X


def _blocks(n: int, start: int = 0):
    """(start, stop) row ranges of messages covering rows ``start..n`` in the sizes of BLOCKS."""
    i, j = start, 0
    while i < n:
        k = min(n, i + BLOCKS[j % len(BLOCKS)])
        yield i, k
        i, j = k, j + 1


def _features(U: np.ndarray, lo: int, hi: int, version: str):
    f = messages.features_message(U[lo:hi], sample_index=FIRST + lo, acq_time_ns=ACQ_NS + lo * 2_000_000,
                                  session_id=SESSION)
    f.model_version = version
    return f


def _decoded(model, U: np.ndarray) -> np.ndarray:
    """Eq. (9) and the inverse of eq. (8) on ``U`` from the model's zero state: the library's decoder core."""
    return model.scaler.inverse(PositionDecoder(model).decoder.process(U))


def _xyz(positions) -> np.ndarray:
    return np.array([[p.x_m, p.y_m, p.z_m] for p in positions])


def _bus_parts(bus: Bus):
    out = bus.collect(keys.decoder_position(bus.site), messages.DecodedPosition)
    ann = bus.publisher(keys.model_announce(bus.site), messages.ModelAnnouncement)
    feat = bus.publisher(keys.features(bus.site), messages.Features)
    return out, ann, feat


def test_features_streamed_through_the_service_decode_as_the_batch_decoder(fitted):
    model, _, X = fitted
    U = FeatureExtractor(model).process(X)
    want = PositionDecoder(model).process(X)
    msg, version = announcement(model, subject="B", session_id=SESSION)
    n = X.shape[0]
    with Bus() as bus:
        out, ann, feat = _bus_parts(bus)
        with running("decoder", decoder_body, bus) as svc:
            ann.put(msg)
            (loaded,) = svc.log.wait("model loaded")
            assert loaded.model == version and loaded.waiting == 0
            out.paced(_blocks(n), lambda lo, hi: feat.put(_features(U, lo, hi, version)))
            got = out.wait_count(n)
            health = health_after(svc)
    assert len(got) == n
    assert [p.header.sample_index for p in got] == list(range(FIRST, FIRST + n))
    np.testing.assert_allclose(_xyz(got), want, rtol=0, atol=1e-9)
    # y is the model's scaled output, whose inverse of eq. (8) is the position (no anchor: no drift).
    np.testing.assert_allclose(model.scaler.inverse(np.array([list(p.y) for p in got])), want, rtol=0, atol=1e-9)
    assert {p.model_version for p in got} == {version}
    assert {p.header.session_id for p in got} == {SESSION}
    # Each position carries the acquisition stamp of the features message its row came in.
    starts = {FIRST + lo: ACQ_NS + lo * 2_000_000 for lo, _ in _blocks(n)}
    stamp, expected = None, []
    for p in got:
        stamp = starts.get(p.header.sample_index, stamp)
        expected.append(stamp)
    assert [p.header.acq_time_ns for p in got] == expected
    assert health.model_version == version
    assert counters(health).get("wrong_input_count", 0) == 0


def test_features_of_a_model_not_yet_announced_wait_and_the_swap_is_at_their_first_sample(fitted):
    """Model A decodes the first part; the features of model B come before B's announcement, wait
    (nothing is published), and are decoded in order by B, from B's zero state, once it is announced."""
    a, b, X = fitted
    U_a, U_b = FeatureExtractor(a).process(X), FeatureExtractor(b).process(X)
    msg_a, v_a = announcement(a, subject="B", session_id=SESSION)
    msg_b, v_b = announcement(b, subject="B", session_id=SESSION)
    assert v_a != v_b
    n, swap = X.shape[0], 801
    with Bus() as bus:
        out, ann, feat = _bus_parts(bus)
        with running("decoder", decoder_body, bus) as svc:
            ann.put(msg_a)
            svc.log.wait("model loaded")
            out.paced(_blocks(swap), lambda lo, hi: feat.put(_features(U_a, lo, hi, v_a)))
            out.wait_count(swap)
            waiting = list(_blocks(n, swap))
            for lo, hi in waiting:
                feat.put(_features(U_b, lo, hi, v_b))
            # The health reply comes after the service has handled every features message above.
            health = health_after(svc)
            assert len(out.snapshot()) == swap  # B's features were received and are waiting
            assert health.model_version == v_a
            ann.put(msg_b)
            loaded = svc.log.wait("model loaded", count=2)[1]
            got = out.wait_count(n)
            health = health_after(svc)
    assert loaded.model == v_b and loaded.waiting == len(waiting)
    assert len(got) == n
    assert [p.header.sample_index for p in got] == list(range(FIRST, FIRST + n))
    assert [p.model_version for p in got] == [v_a] * swap + [v_b] * (n - swap)
    np.testing.assert_allclose(_xyz(got[:swap]), PositionDecoder(a).process(X)[:swap], rtol=0, atol=1e-9)
    np.testing.assert_allclose(_xyz(got[swap:]), _decoded(b, U_b[swap:]), rtol=0, atol=1e-9)
    assert health.model_version == v_b
    assert counters(health).get("unknown_model_dropped", 0) == 0


def test_features_with_the_wrong_component_count_are_counted_and_not_published(fitted):
    model, _, X = fitted
    U = FeatureExtractor(model).process(X[:300])
    m = model.pca.n_components
    msg, version = announcement(model, subject="B", session_id=SESSION)
    wrong = messages.features_message(np.random.default_rng(5).standard_normal((10, m + 1)),
                                      sample_index=FIRST + 100, acq_time_ns=ACQ_NS, session_id=SESSION)
    wrong.model_version = version
    with Bus() as bus:
        out, ann, feat = _bus_parts(bus)
        with running("decoder", decoder_body, bus) as svc:
            ann.put(msg)
            svc.log.wait("model loaded")
            feat.put(_features(U, 0, 100, version))
            feat.put(wrong)
            feat.put(_features(U, 110, 300, version))
            got = out.wait_count(290)
            health = health_after(svc)
            local = svc.svc.stats.snapshot()[1]
    indices = [p.header.sample_index for p in got]
    assert indices == list(range(FIRST, FIRST + 100)) + list(range(FIRST + 110, FIRST + 300))
    assert counters(health)["wrong_input_count"] == 1 and local["wrong_input_count"] == 1
    # The refused message left the model's state alone: the rest decode as if it never came.
    good = np.r_[0:100, 110:300]
    np.testing.assert_allclose(_xyz(got), _decoded(model, U[good]), rtol=0, atol=1e-9)


def test_anchors_are_fused_as_the_batch_decoder_fuses_them(fitted):
    model, _, X = fitted
    n = 1500
    U = FeatureExtractor(model).process(X[:n])
    plain = PositionDecoder(model).process(X[:n])
    lo, hi = 400, 900
    point = plain[lo:hi].mean(axis=0) + np.array([0.05, -0.02, 0.01])
    anchors = np.full((n, 3), np.nan)
    anchors[lo:hi] = point
    # The decoder's [decoder] anchor_* defaults.
    noise = AnchorNoise(sd_m=0.02, walk_m_per_sqrt_s=0.003, correlation_s=None, gain_sd=0.5)
    want = PositionDecoder(model, anchor_noise=noise).process(X[:n], anchors=anchors)
    msg, version = announcement(model, subject="B", session_id=SESSION)
    anchor = messages.Anchor(x_m=float(point[0]), y_m=float(point[1]), z_m=float(point[2]),
                             end_index=FIRST + hi, check_id=1, source="drift-check")
    anchor.header.sample_index = FIRST + lo
    anchor.header.session_id = SESSION
    with Bus() as bus:
        out, ann, feat = _bus_parts(bus)
        anc = bus.publisher(keys.anchors(bus.site), messages.Anchor)
        with running("decoder", decoder_body, bus) as svc:
            ann.put(msg)
            svc.log.wait("model loaded")
            anc.put(anchor)
            svc.log.wait("anchor")
            out.paced(_blocks(n), lambda lo, hi: feat.put(_features(U, lo, hi, version)))
            got = out.wait_count(n)
            health = health_after(svc)
    np.testing.assert_allclose(_xyz(got), want, rtol=0, atol=1e-9)
    assert np.abs(_xyz(got)[hi:] - plain[hi:]).max() > 1e-4  # the fused drift stays after the window
    c = counters(health)
    assert c["anchors_received"] == 1 and c["anchor_samples_fused"] == hi - lo
    assert c["anchors_malformed"] == 0 and c["anchors_missed"] == 0


def test_a_decoder_started_mid_session_fetches_the_current_model(fitted):
    """No announcement comes; the decoder asks ``model/current`` and decodes with the model it gets."""
    model, _, X = fitted
    n = 200
    U = FeatureExtractor(model).process(X[:n])
    msg, version = announcement(model, subject="B", session_id=SESSION)
    payload = messages.encode(msg)
    with Bus() as bus:
        out, _ann, feat = _bus_parts(bus)
        bus.answer(keys.model_current(bus.site), lambda: payload, messages.ModelAnnouncement)
        with running("decoder", decoder_body, bus) as svc:
            (fetched,) = svc.log.wait("fetched the current model")
            out.paced(_blocks(n), lambda lo, hi: feat.put(_features(U, lo, hi, version)))
            got = out.wait_count(n)
    assert fetched.model == version
    np.testing.assert_allclose(_xyz(got), PositionDecoder(model).process(X[:n]), rtol=0, atol=1e-9)
