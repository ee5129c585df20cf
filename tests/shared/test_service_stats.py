"""Gap, reordering, duplicate and restart counting; latency windows; JSON logs."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from shared.service import LatencyWindow, SequenceTracker, StreamStats, service_logger


def test_in_order_stream_has_no_gaps():
    t = SequenceTracker()
    for seq in range(1000):
        assert t.observe(1, seq) == 0
    assert (t.received, t.lost, t.reordered, t.duplicates, t.restarts) == (1000, 0, 0, 0, 0)


def test_gap_then_late_arrival_then_duplicate():
    t = SequenceTracker()
    for seq in (0, 1, 4, 5):  # 2 and 3 missing
        t.observe(9, seq)
    assert t.lost == 2
    t.observe(9, 3)  # late: was counted lost, now reordered
    assert (t.lost, t.reordered) == (1, 1)
    t.observe(9, 3)  # again: a duplicate
    t.observe(9, 5)
    assert (t.lost, t.reordered, t.duplicates) == (1, 1, 2)


def test_late_joiner_and_restart():
    t = SequenceTracker()
    t.observe(1, 500)  # joined late: what came before is not a loss of ours
    t.observe(1, 501)
    assert t.lost == 0
    t.observe(2, 0)  # the publisher restarted: new id, sequence from 0
    t.observe(2, 2)
    assert (t.restarts, t.lost) == (1, 1)
    t.observe(1, 502)  # the old instance again (two publishers on one key): no new restart
    assert t.restarts == 1 and t.lost == 1


def test_wide_gap_is_counted_without_remembering_every_number():
    t = SequenceTracker(max_missing=10)
    t.observe(1, 0)
    t.observe(1, 1_000_001)
    assert t.lost == 1_000_000
    t.observe(1, 5)
    assert t.duplicates == 1 and t.lost == 1_000_000


def test_random_drops_and_swaps_count_exactly():
    rng = np.random.default_rng(3)
    dropped = set(rng.choice(np.arange(1, 1999), size=50, replace=False).tolist())  # not the ends
    kept = [s for s in range(2000) if s not in dropped]
    swaps = 0
    for i in range(1, len(kept) - 1, 37):  # neighbours swapped now and then: late arrivals
        kept[i], kept[i + 1] = kept[i + 1], kept[i]
        swaps += 1
    t = SequenceTracker()
    for s in kept:
        t.observe(7, s)
    assert (t.lost, t.reordered, t.duplicates) == (len(dropped), swaps, 0)
    assert t.received == 2000 - len(dropped)


def test_latency_window_percentiles_and_rate():
    w = LatencyWindow(capacity=100)
    assert np.isnan(w.percentiles_ms()[0]) and w.rate_hz() == 0.0
    for i in range(150):  # the first 50 fall out of the window
        w.add(time_ns=i * 2_000_000, latency_ns=(i % 100) * 1_000_000 if i >= 50 else 10**12)
    p50, p99, pmax = w.percentiles_ms()
    assert len(w) == 100 and pmax == 99.0 and 49 <= p50 <= 50
    assert w.rate_hz() == pytest.approx(500.0)  # one event every 2 ms


def test_stream_stats_counts_and_skipped_samples():
    s = StreamStats("k", "neurogaze.v1.EegBlock", "subscribed", "fifo", window=64)
    now = 10_000_000_000
    for seq, sample_index in enumerate([0, 1, 2, 5, 6]):  # acquisition skipped samples 3 and 4
        s.on_received(1, seq, sample_index, now - 2_000_000, now - 1_000_000, now, 1)
    s.on_malformed()
    snap = s.snapshot()
    assert (snap.messages, snap.lost, snap.skipped_samples, snap.malformed) == (5, 0, 2, 1)
    assert snap.latency_p50_ms == pytest.approx(1.0) and snap.acq_latency_p50_ms == pytest.approx(2.0)
    assert np.isnan(snap.handler_p50_ms)  # no handler time recorded yet
    for k in range(50):  # handler times 0.01 ... 0.50 ms
        s.on_handled(now + k, (k + 1) * 10_000)
    snap = s.snapshot()
    assert snap.handler_p50_ms == pytest.approx(0.255) and snap.handler_p99_ms == pytest.approx(0.4951)
    with pytest.raises(ValueError, match="direction must be"):
        StreamStats("k", "t", "sideways", "fifo")


def test_json_log_lines():
    out = io.StringIO()
    log = service_logger("decoder", "info", stream=out)
    log.info("model swapped", extra={"model_version": "v2", "at_sample": 12})
    log.debug("hidden")
    line = json.loads(out.getvalue().strip())
    assert line["service"] == "decoder" and line["event"] == "model swapped"
    assert line["model_version"] == "v2" and line["at_sample"] == 12 and line["level"] == "info"
    with pytest.raises(ValueError, match="log level must be"):
        service_logger("x", "loud")
