"""Decoding accuracy of the paper's Section IV: RMSE (eq. 26) and Pearson's CC (eq. 27) per axis."""

from __future__ import annotations

import numpy as np

__all__ = ["rmse", "pearson_cc", "axis_metrics", "window_rmse", "lag_ms", "lag_curve", "peak_lag_ms", "AXES"]

AXES = ("x", "y", "z")


def _pair(actual: np.ndarray, decoded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(actual, dtype=np.float64)
    d = np.asarray(decoded, dtype=np.float64)
    if a.shape != d.shape or a.ndim != 2:
        raise ValueError(f"actual {a.shape} and decoded {d.shape} trajectories must both be (samples, axes)")
    if a.shape[0] < 2:
        raise ValueError("metrics need at least two samples")
    return a, d


def rmse(actual: np.ndarray, decoded: np.ndarray) -> np.ndarray:
    """Eq. (26): root-mean-squared error per axis, in the units of the inputs."""
    a, d = _pair(actual, decoded)
    return np.sqrt(np.mean((a - d) ** 2, axis=0))


def pearson_cc(actual: np.ndarray, decoded: np.ndarray) -> np.ndarray:
    """Eq. (27): Pearson's correlation coefficient per axis (NaN where either trajectory is constant)."""
    a, d = _pair(actual, decoded)
    ac = a - a.mean(axis=0)
    dc = d - d.mean(axis=0)
    den = np.sqrt(np.sum(ac**2, axis=0) * np.sum(dc**2, axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, np.sum(ac * dc, axis=0) / np.where(den > 0, den, 1.0), np.nan)


def axis_metrics(actual_m: np.ndarray, decoded_m: np.ndarray) -> dict[str, dict[str, float]]:
    """Both metrics for positions in metres: ``{"cc": {"x": .., ..}, "rmse_cm": {"x": .., ..}}``."""
    cc = pearson_cc(actual_m, decoded_m)
    err = rmse(actual_m, decoded_m) * 100.0
    return {
        "cc": {ax: float(v) for ax, v in zip(AXES, cc)},
        "rmse_cm": {ax: float(v) for ax, v in zip(AXES, err)},
    }


def window_rmse(actual_m: np.ndarray, decoded_m: np.ndarray, window_s: float = 60.0,
                rate_hz: float = 500.0) -> list[dict]:
    """Eq. (26) over consecutive windows of ``window_s`` seconds (the last one may be shorter).

    Returns one entry per window: ``{"start_s", "end_s", "samples", "rmse_cm": {"x", "y", "z"}}``,
    times in seconds from the first sample.  A last window of fewer than two samples is dropped.
    """
    a, d = _pair(actual_m, decoded_m)
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window must be a positive number of seconds; got {window_s}")
    width = max(2, int(round(window_s * rate_hz)))
    out = []
    for start in range(0, a.shape[0], width):
        stop = min(start + width, a.shape[0])
        if stop - start < 2:
            break
        err = np.sqrt(np.mean((a[start:stop] - d[start:stop]) ** 2, axis=0)) * 100.0
        out.append({"start_s": start / rate_hz, "end_s": stop / rate_hz, "samples": int(stop - start),
                    "rmse_cm": {ax: float(v) for ax, v in zip(AXES, err)}})
    return out


def lag_curve(reference_m: np.ndarray, decoded_m: np.ndarray, rate_hz: float = 500.0,
              min_ms: float = -300.0, max_ms: float = 600.0) -> tuple[np.ndarray, np.ndarray]:
    """Pearson's correlation (eq. 27) of ``decoded[t + k]`` with ``reference[t]`` at every lag k.

    Returns the lags in milliseconds (every sample from ``min_ms`` to ``max_ms``) and the
    correlations, shape (lags, 3), over the samples where both exist (-inf where either is constant
    over that overlap).  The sums of every overlap come from cumulative sums and one FFT
    cross-correlation per axis, so the curve costs about one FFT of the recording.  The mean of
    several recordings' curves gives a pooled lag (:func:`lag_ms` of one recording is its argmax).
    """
    from scipy import signal

    a, d = _pair(reference_m, decoded_m)
    n = a.shape[0]
    lo, hi = int(np.ceil(min_ms * rate_hz / 1000.0)), int(np.floor(max_ms * rate_hz / 1000.0))
    if not lo <= 0 <= hi or max(-lo, hi) >= n - 1:
        raise ValueError(f"lag range {min_ms:g}..{max_ms:g} ms needs to contain 0 and be shorter than the {n} samples")
    lags = np.arange(lo, hi + 1)
    m = (n - np.abs(lags)).astype(np.float64)
    curve = np.empty((lags.size, a.shape[1]))
    for i in range(a.shape[1]):
        x = a[:, i] - a[:, i].mean()  # centred once for precision; Pearson is shift-invariant
        y = d[:, i] - d[:, i].mean()
        full = signal.correlate(y, x, mode="full", method="fft")  # index n - 1 + k: sum_t y[t + k] x[t]
        sxy = full[n - 1 + lags]
        cx, cx2 = np.concatenate([[0.0], np.cumsum(x)]), np.concatenate([[0.0], np.cumsum(x * x)])
        cy, cy2 = np.concatenate([[0.0], np.cumsum(y)]), np.concatenate([[0.0], np.cumsum(y * y)])
        # lag k >= 0 pairs x[0:n-k] with y[k:n]; k < 0 pairs x[-k:n] with y[0:n+k]
        x0, x1 = np.where(lags >= 0, 0, -lags), np.where(lags >= 0, n - lags, n)
        y0, y1 = np.where(lags >= 0, lags, 0), np.where(lags >= 0, n, n + lags)
        sx, sx2 = cx[x1] - cx[x0], cx2[x1] - cx2[x0]
        sy, sy2 = cy[y1] - cy[y0], cy2[y1] - cy2[y0]
        cov = sxy - sx * sy / m
        var = (sx2 - sx * sx / m) * (sy2 - sy * sy / m)
        with np.errstate(invalid="ignore", divide="ignore"):
            curve[:, i] = np.where(var > 0, cov / np.sqrt(np.where(var > 0, var, 1.0)), -np.inf)
    return lags * 1000.0 / rate_hz, curve


def lag_ms(reference_m: np.ndarray, decoded_m: np.ndarray, rate_hz: float = 500.0,
           min_ms: float = -300.0, max_ms: float = 600.0) -> dict[str, float]:
    """How far the decoded trajectory trails the reference, per axis, in milliseconds.

    The lag k (samples) maximises Pearson's correlation (eq. 27) of ``decoded[t + k]`` with
    ``reference[t]`` over the samples where both exist, searched over ``min_ms`` .. ``max_ms``
    (:func:`lag_curve`): positive means the decoded path lags (it reproduces the reference k
    samples late).  NaN for an axis where either is constant.
    """
    lags, curve = lag_curve(reference_m, decoded_m, rate_hz, min_ms, max_ms)
    return {ax: peak_lag_ms(lags, curve[:, i]) for i, ax in enumerate(AXES)}


def peak_lag_ms(lags_ms: np.ndarray, correlation: np.ndarray) -> float:
    """The lag of a correlation curve's maximum (the first, if tied); NaN if it holds no finite value."""
    r = np.asarray(correlation, dtype=np.float64)
    return float("nan") if not np.isfinite(r).any() else float(lags_ms[int(np.argmax(r))])
