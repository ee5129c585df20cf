"""Anchors on the live path without the bus: the decoder's anchor windows and fusion, the session's
drift-check messages and their timing (issue 15)."""

from __future__ import annotations

import argparse
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from shared import messages
from shared.anchors import AnchorNoise, plan_drift_checks
from services.session.__main__ import add_session_arguments
from services.session.conductor import (DRIFT_CHECK_LEAD_S, DRIFT_CHECK_MOVE_S, DRIFT_CHECK_SETTLE_S, DriftChecks,
                                        SessionError, drift_check_errors, run_session)
from shared.live.session import IndexedCollector
from shared.pipeline import OutputDecoder, PipelineConfig, drift_state_for, fit_model
from shared.anchors import ANCHOR_CAPACITY, MAX_ANCHOR_ABS_M, NEVER, AnchorWindows, anchor_problem


@pytest.fixture(scope="module")
def model():
    from shared.dsp import interpolate_positions
    from tests.recordings import make_recording

    recs = []
    for seed in (1, 2):
        X, labels, tt, tracked = make_recording(seed, seconds=12.0, rate=500)
        recs.append((X, interpolate_positions(tt, tracked, X.shape[0])))
    return fit_model(recs, labels, PipelineConfig(order=2))


def _Decoder(model, kalman: bool, noise: AnchorNoise) -> OutputDecoder:
    return OutputDecoder(model, kalman=kalman, anchor_noise=noise)


def _decode(dec: OutputDecoder, anchors: AnchorWindows, first: int, U: np.ndarray) -> np.ndarray:
    """The decoder service's per-row loop (services/decoder: decode and fuse), without the bus."""
    dec.next_k = first
    out = np.empty((U.shape[0], 3))
    for row, u in enumerate(U):
        k = first + row
        y = dec.scaled(u)
        z = dec.position(y)
        if k >= anchors.next_start:
            hit = anchors.at(k)
            if hit is not None:
                z = dec.fuse(k, y, *hit)
        out[row] = z
    return out


def test_no_anchor_pending_is_one_comparison_against_a_sentinel():
    w = AnchorWindows()
    assert w.next_start == NEVER and len(w) == 0
    w.add(1000, 1100, np.array([0.3, 0.0, 0.0]), None)
    assert w.next_start == 1000
    assert w.at(999) is None  # before the window: kept
    assert w.next_start == 1000
    a, sd = w.at(1000)
    assert a.tolist() == [0.3, 0.0, 0.0] and sd is None and w.next_start == 1001
    assert w.at(1099) is not None
    assert w.at(1100) is None and len(w) == 0 and w.next_start == NEVER  # past: forgotten
    assert w.missed == 0


def test_the_newest_covering_anchor_wins_and_late_or_surplus_anchors_are_counted():
    w = AnchorWindows(capacity=3)
    w.add(100, 200, np.zeros(3), None)
    w.add(150, 250, np.ones(3), 0.01)
    assert w.at(120)[0].tolist() == [0, 0, 0]
    assert w.at(160) == (pytest.approx(np.ones(3)), 0.01)
    # An anchor whose window ended before it arrived: dropped at the next sample, counted as missed.
    w.add(10, 20, np.zeros(3), None)
    assert w.next_start == 10
    w.at(161)
    assert w.missed == 1 and len(w) == 2
    for k in range(4):
        w.add(1000 + k, 1010 + k, np.zeros(3), None)
    assert len(w) == 3 and w.dropped == 3  # the ones received first went
    assert ANCHOR_CAPACITY == 64


def test_fusion_equals_the_drift_state_stepping_every_sample(model):
    """The service adds the drift in the inverse of eq. (8) and steps the drift state only on anchor
    samples; its positions are those of DriftState.step on every sample."""
    rng = np.random.default_rng(3)
    n, first = 4000, 10_000_000
    U = rng.standard_normal((n, model.pca.n_components)) * 0.3
    noise = AnchorNoise()
    point = np.array([0.45, 0.10, -0.05])
    windows = [(first + 500, first + 1000), (first + 2500, first + 3100)]
    anchors = AnchorWindows()
    for lo, hi in windows:
        anchors.add(lo, hi, point, None)
    dec = _Decoder(model, False, noise)
    got = _decode(dec, anchors, first, U)

    ref_dec = _Decoder(model, False, noise)
    ref = drift_state_for(model, noise)
    want = np.empty_like(got)
    for row, u in enumerate(U):
        k = first + row
        y = ref_dec.core.step(u)
        a = point if any(lo <= k < hi for lo, hi in windows) else None
        want[row] = ref.step(ref_dec.inverse(y), a)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    dec.drift.advance(first + n - dec.next_k)  # the variance's growth since the last anchor, due at the next one
    assert dec.drift.has_gain and ref.has_gain  # a model's drift state has the hold gain
    for name in ("P", "P_bg", "P_gg", "g", "b"):
        np.testing.assert_allclose(getattr(dec.drift, name), getattr(ref, name), rtol=1e-12, atol=1e-15)
    assert dec.drift.anchors_fused == ref.anchors_fused == 500 + 600


def test_a_10_cm_drift_is_corrected_toward_the_point_without_a_jump(model):
    rng = np.random.default_rng(4)
    n, first = 3000, 0
    U = rng.standard_normal((n, model.pca.n_components)) * 0.3
    plain = _decode(_Decoder(model, False, AnchorNoise()), AnchorWindows(), first, U)
    # The person looks at a point 10 cm off what the model says, for 1 s from sample 1000.
    point = plain[1000:1500].mean(axis=0) + np.array([0.10, 0.0, 0.0])
    anchors = AnchorWindows()
    anchors.add(1000, 1500, point, None)
    fused = _decode(_Decoder(model, False, AnchorNoise()), anchors, first, U)
    b = fused - plain
    assert np.all(b[:1000] == 0)
    step = np.abs(np.diff(b, axis=0)).max()
    assert 0 < step < 1e-3, step  # under 1 mm per sample
    # One 1 s check counts as an eighth of a measurement by default (AnchorNoise.correlation_s 8 s):
    # a part of the 10 cm, toward the point; with 1 s, the setting before, a third or more.
    assert 0.01 < b[1499, 0] < 0.10
    again = AnchorWindows()
    again.add(1000, 1500, point, None)
    quick = _decode(_Decoder(model, False, AnchorNoise(correlation_s=1.0)), again, first, U) - plain
    assert 0.03 < quick[1499, 0] < 0.10
    np.testing.assert_allclose(b[1500:], np.broadcast_to(b[1499], (1500, 3)), rtol=0, atol=1e-12)  # held after
    assert np.abs(b[1499, 1:]).max() < 0.02


@pytest.mark.parametrize("fields, reason", [
    ({"x_m": math.nan}, "not finite"),
    ({"y_m": math.inf}, "not finite"),
    ({"z_m": MAX_ANCHOR_ABS_M * 2}, "beyond"),
    ({"end_index": 100}, "empty"),
    ({"end_index": 90}, "empty"),
    ({"end_index": 100 + 10**9}, "longer"),
    ({"sd_m": -0.01}, "sd_m"),
    ({"sd_m": math.nan}, "sd_m"),
])
def test_malformed_anchors_say_why(fields, reason):
    msg = messages.Anchor(x_m=0.3, y_m=0.0, z_m=0.0, end_index=600, source="drift-check")
    msg.header.sample_index = 100
    assert anchor_problem(msg) is None
    for k, v in fields.items():
        setattr(msg, k, v)
    assert reason in anchor_problem(msg)


def test_drift_check_anchor_indices_follow_the_plan():
    plan = plan_drift_checks(20.0, 8.0, move_s=DRIFT_CHECK_MOVE_S, dwell_s=1.0, settle_s=DRIFT_CHECK_SETTLE_S)
    assert len(plan) == 2
    checks = DriftChecks(None, None, None, plan, session_id="abc")
    msg = checks.anchor(1, plan[0], 5000)
    assert (msg.move_from_index, msg.dwell_from_index, msg.header.sample_index, msg.end_index) == (5000, 5400, 5550, 5900)
    assert (msg.x_m, msg.y_m, msg.z_m) == plan[0].point and msg.check_id == 1 and msg.source == "drift-check"
    assert msg.header.session_id == "abc"
    assert messages.decode(messages.Anchor, messages.encode(msg)) == msg


def test_drift_checks_are_published_as_the_decoded_stream_reaches_them():
    """No clock: a check goes out when the collector's index reaches its time (less the lead)."""
    plan = plan_drift_checks(12.0, 3.0, move_s=DRIFT_CHECK_MOVE_S, dwell_s=1.0, settle_s=DRIFT_CHECK_SETTLE_S)
    decoded = IndexedCollector(3)
    sent: list = []
    published = threading.Condition()

    def publish(msg):
        with published:
            sent.append(msg)
            published.notify_all()

    checks = DriftChecks(publish, decoded, lambda: decoded.latest_index, plan, session_id="s")
    lead = int(round(DRIFT_CHECK_LEAD_S * 500))
    checks.start(1000)
    for k in range(1000, 1000 + 1500 - lead):  # 3 s less the lead: not yet
        decoded.add(k, np.zeros(3))
    with published:
        assert not published.wait_for(lambda: sent, timeout=0.3)
    decoded.add(1000 + 1500 - lead, np.zeros(3))
    with published:
        assert published.wait_for(lambda: len(sent) == 1, timeout=5)
    assert sent[0].move_from_index == 1000 + 1500 and sent[0].check_id == 1
    for k in range(1000 + 1500 - lead + 1, 1000 + 3000):
        decoded.add(k, np.zeros(3))
    with published:
        assert published.wait_for(lambda: len(sent) == 2, timeout=5)
    out = checks.stop()
    assert [c["check_id"] for c in out] == [1, 2] and len(plan) == 3  # the third never came due
    assert out[1]["move_from_index"] == sent[1].move_from_index

    # Their errors over the anchor samples: the tracker at the point, the decoded position 5 cm off.
    tracker = IndexedCollector(3)
    tracker.arm(1000, 6000)
    decoded.arm(1000, 6000)
    for k in range(1000, 6000):
        tracker.add(k, np.asarray(plan[0].point if k < 4000 else plan[1].point))
        decoded.add(k, np.asarray(plan[0].point if k < 4000 else plan[1].point) + [0.05, 0, 0])
    drift_check_errors(out, decoded, tracker)
    assert [c["tracker_error_mm"] for c in out] == [0.0, 0.0]
    assert [c["decoded_error_cm"] for c in out] == [5.0, 5.0]


@pytest.mark.parametrize("flags, expected", [
    (["--drift-check-every", "1.5"], "leaves no time"),
    (["--drift-check-every", "nan"], "leaves no time"),
    (["--drift-check-every", "-3"], "leaves no time"),
    (["--drift-check-dwell", "0"], "must be a positive"),
])
def test_bad_drift_check_flags_are_refused_before_the_session_starts(flags, expected):
    p = argparse.ArgumentParser()
    add_session_arguments(p)
    opts = p.parse_args(flags)
    with pytest.raises(SessionError, match=expected):
        run_session(SimpleNamespace(site="lab1"), opts)  # refused before it touches the bus


def test_drift_checks_are_off_by_default():
    p = argparse.ArgumentParser()
    add_session_arguments(p)
    opts = p.parse_args([])
    assert opts.drift_check_every == 0.0 and opts.drift_check_dwell == 1.0
