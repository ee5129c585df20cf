"""Metrics of shared.metrics beyond eqs. (26)-(27): the lag of the decoded path, RMSE per window."""

from __future__ import annotations

import numpy as np
import pytest

from shared.metrics import lag_curve, lag_ms, peak_lag_ms, rmse, window_rmse


def test_lag_is_the_peak_of_pearsons_correlation_over_the_overlap():
    rng = np.random.default_rng(16)
    x = np.cumsum(rng.standard_normal((3000, 3)), axis=0)
    for true in (37, -20, 0):
        y = np.roll(x, true, axis=0) + rng.standard_normal((3000, 3)) * 3.0
        brute = []
        for i in range(3):
            def r(k):
                a = x[max(-k, 0):3000 - max(k, 0), i]
                b = y[max(k, 0):3000 + min(k, 0), i]
                return np.corrcoef(a, b)[0, 1]
            brute.append(max(range(-150, 301), key=r) * 2.0)
        got = lag_ms(x, y)
        assert [got[a] for a in "xyz"] == brute
        assert all(abs(v - 2.0 * true) <= 4.0 for v in brute)
    flat = lag_ms(np.ones((1000, 3)), x[:1000])
    assert all(np.isnan(v) for v in flat.values())
    with pytest.raises(ValueError, match="lag range"):
        lag_ms(x[:100], x[:100])


def test_the_lag_curve_is_pearsons_correlation_at_each_lag_and_pools_recordings():
    rng = np.random.default_rng(17)
    x = np.cumsum(rng.standard_normal((2000, 3)), axis=0)
    y = np.roll(x, 25, axis=0) + rng.standard_normal((2000, 3)) * 2.0
    lags, curve = lag_curve(x, y, min_ms=-40.0, max_ms=100.0)
    assert lags[0] == -40.0 and lags[-1] == 100.0 and curve.shape == (71, 3)
    for j in (0, 20, 45, 70):
        k = int(lags[j] / 2.0)
        a, b = x[max(-k, 0):2000 - max(k, 0)], y[max(k, 0):2000 + min(k, 0)]
        assert curve[j] == pytest.approx([np.corrcoef(a[:, i], b[:, i])[0, 1] for i in range(3)], abs=1e-9)
    assert [peak_lag_ms(lags, curve[:, i]) for i in range(3)] == list(lag_ms(x, y, min_ms=-40.0, max_ms=100.0).values())
    # pooling: the mean of two recordings' curves peaks between their own peaks
    y2 = np.roll(x, 35, axis=0) + rng.standard_normal((2000, 3)) * 2.0
    pooled = (curve + lag_curve(x, y2, min_ms=-40.0, max_ms=100.0)[1]) / 2
    assert all(50.0 <= peak_lag_ms(lags, pooled[:, i]) <= 70.0 for i in range(3))
    assert np.isnan(peak_lag_ms(lags, np.full(71, -np.inf)))


def test_window_rmse_covers_the_recording_in_windows():
    a = np.zeros((1250, 3))
    d = np.ones((1250, 3)) * 0.02
    w = window_rmse(a, d, 1.0)
    assert [x["samples"] for x in w] == [500, 500, 250]
    assert w[0]["rmse_cm"]["x"] == pytest.approx(rmse(a, d)[0] * 100)
    with pytest.raises(ValueError, match="positive"):
        window_rmse(a, d, 0.0)
