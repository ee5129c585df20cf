"""Drift correction with known points (issue 15): anchors, drift checks and the drift state.

An *anchor* is a moment when the system knows where the person looks: the target of a drift check
(EyeLink's "drift check": the subject fixates a known point), a pick-and-place target the hand and
the eyes stop at, the robot's gripper.  Anchors are fused as position measurements of a drift (bias)
state added to the decoder's output, so a correction persists between anchors and never makes the
decoded path jump.

Files: a CSV ``t,x,y,z`` (seconds from the recording's first sample, metres in the positions' frame),
optionally with a fifth column ``sd_m`` (that anchor's measurement standard deviation).  Several
rows in a row (no more than :data:`DWELL_GAP_S` apart) make a dwell: every 500 Hz sample between
them is an anchor sample, at the position interpolated between the rows.  A row alone is one sample.

The noise model (:class:`AnchorNoise`), per axis and independent between axes::

    decoded_k = y_k + b_k                 y_k: the model's output (eq. 9, inverse of eq. 8), metres
    b_{k+1}   = b_k + w_k,   w_k ~ N(0, q),      q = walk^2 / f_s     (the drift state's process noise)
    a_k - y_k = b_k + g (a_k - c) + e_k,  e_k ~ N(0, r_k),  r_k = (sd_k^2 + sd_y^2) * f_s * correlation_s

``sd_k`` is the anchor's own s.d. (how well the person fixates the point, the point's accuracy),
``sd_y`` the decoder's momentary error (its RMSE on the held-out calibration recording, from the
model file, else :data:`DEFAULT_OUTPUT_SD_M`).  The decoder's error is correlated over about
``correlation_s``, so the samples of one such interval count as one measurement: r_k is inflated by
the number of samples in it.  That is also what keeps the path smooth: the gain of one sample is
P / (P + r_k), a few thousandths for the defaults however long the drift went unobserved; and the
correction never moves faster than ``max_speed_m_s`` (10 cm/s by default, a fifth of the hand's
typical speed), so even an anchor far from the decoded position never makes the path jump.

``g`` is the *hold gain* (the second state, a constant with prior N(0, gain_sd^2)): the share of
a fixated point's distance from the centre of the calibrated workspace ``c`` (the model's min-max
scaling midpoint) that the decoder's output falls short of.  A decoder fitted by least squares to
moving targets reproduces a held point only part of the way, and drifts back toward the centre
while the point is held (the mean removal forgets it, and the model's dynamics were fitted to
movement): on the synthetic subject, by 30-80 % of the point's distance at a 1 s drift check.
Without ``g`` a check far from the centre reads that shortfall as drift and shifts the whole path
by it; with ``g`` the checks' spread around the centre separates the two.  Only ``b`` is added to
the output; ``g`` explains the anchors.  A drift state made without a centre (no model) has no
``g`` and is the one-state filter.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ANCHOR_CAPACITY",
    "CORRELATION_S",
    "MAX_ANCHOR_ABS_M",
    "MAX_ANCHOR_SAMPLES",
    "AnchorWindows",
    "anchor_problem",
    "NEVER",
    "ANCHOR_HEADER",
    "DWELL_GAP_S",
    "DEFAULT_OUTPUT_SD_M",
    "AnchorFileError",
    "Anchors",
    "read_anchors",
    "write_anchors",
    "anchor_samples",
    "AnchorNoise",
    "DriftState",
    "DriftCheck",
    "plan_drift_checks",
    "drift_check_anchors",
]

ANCHOR_HEADER = ("t", "x", "y", "z")
#: Rows at most this far apart belong to one dwell (every sample between them is an anchor sample).
DWELL_GAP_S = 0.1
#: The decoder's momentary error assumed when a model file holds no held-out score, metres.
DEFAULT_OUTPUT_SD_M = 0.05


class AnchorFileError(ValueError):
    """An anchor CSV that is missing, malformed or not increasing in time."""


@dataclass(frozen=True)
class Anchors:
    """Anchor rows: ``t`` (N,) seconds, ``xyz`` (N, 3) metres, ``sd_m`` (N,) metres or NaN (the default)."""

    t: np.ndarray
    xyz: np.ndarray
    sd_m: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


def read_anchors(path: str | os.PathLike) -> Anchors:
    """Read an anchor CSV (``t,x,y,z`` or ``t,x,y,z,sd_m``); problems are :class:`AnchorFileError`."""
    p = Path(path)
    if not p.is_file():
        raise AnchorFileError(f"anchor file {str(p)!r} does not exist or is not a file")
    try:
        with p.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise AnchorFileError(f"cannot read {str(p)!r}: {exc}") from None
    if not rows:
        raise AnchorFileError(f"{str(p)!r} is empty; expected a header 't,x,y,z' (optionally ',sd_m') and anchors")
    header = tuple(cell.strip().lower() for cell in rows[0])
    if header not in (ANCHOR_HEADER, ANCHOR_HEADER + ("sd_m",)):
        raise AnchorFileError(f"{str(p)!r} line 1 is {','.join(rows[0])!r}; expected the header 't,x,y,z' or 't,x,y,z,sd_m'")
    width = len(header)
    body = [(n + 2, r) for n, r in enumerate(rows[1:]) if any(cell.strip() for cell in r)]
    values = np.full((len(body), 5), np.nan)
    for k, (line, row) in enumerate(body):
        if len(row) != width:
            raise AnchorFileError(f"{str(p)!r} line {line} has {len(row)} fields; expected {width} ({','.join(header)})")
        try:
            values[k, :width] = [float(cell) for cell in row]
        except ValueError:
            raise AnchorFileError(f"{str(p)!r} line {line} is not numeric: {','.join(row)!r}") from None
        if not np.all(np.isfinite(values[k, :width])):
            raise AnchorFileError(f"{str(p)!r} line {line} holds NaN or infinity")
        if width == 5 and not values[k, 4] > 0:
            raise AnchorFileError(f"{str(p)!r} line {line}: sd_m must be positive; got {values[k, 4]}")
        if values[k, 0] < 0:
            raise AnchorFileError(f"{str(p)!r} line {line}: time {values[k, 0]} is before the recording's start")
    t = values[:, 0]
    steps = np.diff(t)
    if np.any(steps <= 0):
        bad = int(np.flatnonzero(steps <= 0)[0])
        raise AnchorFileError(f"{str(p)!r} line {body[bad + 1][0]}: time {t[bad + 1]} does not increase after {t[bad]}")
    return Anchors(t=t.copy(), xyz=values[:, 1:4].copy(), sd_m=values[:, 4].copy())


def write_anchors(path: str | os.PathLike, anchors: Anchors) -> None:
    """Write an anchor CSV that :func:`read_anchors` reads back exactly (``sd_m`` only if any is set)."""
    with_sd = bool(np.any(np.isfinite(anchors.sd_m)))
    with Path(path).open("w", newline="") as fh:
        fh.write("t,x,y,z,sd_m\n" if with_sd else "t,x,y,z\n")
        for k in range(len(anchors)):
            row = [float(anchors.t[k]), *map(float, anchors.xyz[k])]
            if with_sd:
                row.append(float(anchors.sd_m[k]))
            fh.write(",".join(repr(v) for v in row) + "\n")


def anchor_samples(anchors: Anchors, n_samples: int, rate_hz: float = 500.0) -> tuple[np.ndarray, np.ndarray]:
    """Anchors on the sample grid: (N, 3) positions (NaN rows: no anchor) and (N,) s.d. (NaN: default).

    Rows no more than :data:`DWELL_GAP_S` apart form a dwell that covers every sample between them
    (positions interpolated linearly); anchors past the end of the recording are ignored.
    """
    Z = np.full((int(n_samples), 3), np.nan)
    SD = np.full(int(n_samples), np.nan)
    if len(anchors) == 0 or n_samples == 0:
        return Z, SD
    idx = np.rint(anchors.t * rate_hz).astype(np.int64)
    start = 0
    n = len(anchors)
    while start < n:
        stop = start
        while stop + 1 < n and anchors.t[stop + 1] - anchors.t[stop] <= DWELL_GAP_S + 1e-9:
            stop += 1
        lo, hi = int(idx[start]), int(idx[stop])
        lo_c, hi_c = max(lo, 0), min(hi, int(n_samples) - 1)
        if lo_c <= hi_c:
            k = np.arange(lo_c, hi_c + 1)
            seg_t = anchors.t[start:stop + 1]
            for a in range(3):
                Z[k, a] = np.interp(k / rate_hz, seg_t, anchors.xyz[start:stop + 1, a])
            SD[k] = np.interp(k / rate_hz, seg_t, anchors.sd_m[start:stop + 1]) if np.all(np.isfinite(anchors.sd_m[start:stop + 1])) else np.nan
        start = stop + 1
    return Z, SD


@dataclass(frozen=True)
class AnchorNoise:
    """The drift state's noise model (see the module docstring); a decoder setting, not a model's.

    Parameters
    ----------
    sd_m : float
        Default s.d. of an anchor (metres): how far the point the person looks at may be from the
        anchor's coordinates (fixation accuracy of about 1 deg at arm's length, plus the point's own
        accuracy).
    walk_m_per_sqrt_s : float
        The drift state's random walk (metres per sqrt(second)): how fast the output bias that
        electrode drift causes may wander.
    correlation_s : float or None
        How long the decoder's own error stays correlated, as far as the drift state can tell it
        from drift; the samples of one such interval count as one measurement.  None (the default):
        by the mean removal of the model it corrects (:meth:`for_mean_removal`,
        :data:`CORRELATION_S`): 8 s under the forgetting mean, 1 s under eq. (2).  Chosen by
        measurement (``benchmarks/bench_drift.py``, eight test recordings at each of two electrode
        walks, 10 and 60 minutes).  Under the forgetting mean the error's integral correlation time
        is only 0.8-2.8 s per axis, but what a check measures is mostly that error, not drift (the
        decoder falls short of a held point and slides back while it is held), so a drift check of
        0.7 s of anchors must count as a fraction of a measurement and the drift be set by several
        checks: 1 s counted each check as one and left x 2-3 % worse with the checks than without
        them, 8 s makes every axis's mean 0.97-1.00x.  Under eq. (2) the drift dominates what a
        check sees, and 1 s lets the checks cut the error by a quarter to a half where 8 s cuts a
        tenth to a third.
    max_speed_m_s : float
        The fastest the correction may move the decoded path, metres per second per axis.
    gain_sd : float
        Prior s.d. of the hold gain g (a fraction of the fixated point's distance from the
        workspace centre; prior mean 0).  0 turns the hold gain off (the one-state filter).
    """

    sd_m: float = 0.02
    walk_m_per_sqrt_s: float = 0.003
    correlation_s: float | None = None
    max_speed_m_s: float = 0.1
    gain_sd: float = 0.5

    def __post_init__(self) -> None:
        for name in ("sd_m", "walk_m_per_sqrt_s", "correlation_s", "max_speed_m_s"):
            v = getattr(self, name)
            if name == "correlation_s" and v is None:
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"anchor noise {name} must be a positive number; got {v!r}")
        v = self.gain_sd
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"anchor noise gain_sd must be a non-negative number; got {v!r}")

    def for_mean_removal(self, mean_removal: str) -> "AnchorNoise":
        """This noise model with its correlation time set, if it is None, for a model whose inputs
        pass ``mean_removal`` (a :class:`shared.pipeline.PipelineConfig` setting)."""
        if self.correlation_s is not None:
            return self
        return replace(self, correlation_s=CORRELATION_S.get(mean_removal, CORRELATION_S["exponential"]))


#: ``AnchorNoise.correlation_s`` by the model's mean removal, when it is not given (see there).
CORRELATION_S = {"exponential": 8.0, "cumulative": 1.0}


class DriftState:
    """Kalman filter of the output drift b (3,) and the hold gain g (3,) from anchors (module docstring).

    ``step(y, a, sd)`` takes the model's output y (3,) in metres and, optionally, an anchor a (3,)
    with its s.d. (NaN or None: :attr:`AnchorNoise.sd_m`); it returns y + b.  ``process`` is the same
    over a block (NaN rows of A: no anchor) and gives the same numbers.  ``reset`` forgets the drift
    and the gain.  ``centre`` (3,), metres, is the workspace centre c of the hold gain; without it
    (or with ``gain_sd`` 0) there is no gain state.  The covariance per axis is held as its three
    entries: ``P`` (of b), ``P_bg`` and ``P_gg``.
    """

    def __init__(self, noise: AnchorNoise = AnchorNoise(), *, output_sd_m: np.ndarray | float | None = None,
                 rate_hz: float = 500.0, initial_sd_m: float = 0.05, centre: np.ndarray | None = None) -> None:
        noise = noise.for_mean_removal("exponential")  # no model given: the default mean removal's
        self.noise = noise
        self.rate_hz = float(rate_hz)
        sd_y = np.full(3, DEFAULT_OUTPUT_SD_M) if output_sd_m is None else np.broadcast_to(
            np.asarray(output_sd_m, dtype=np.float64), (3,)).copy()
        if not np.all(np.isfinite(sd_y)) or np.any(sd_y < 0):
            raise ValueError(f"decoder output s.d. must be finite and non-negative; got {sd_y}")
        self.output_sd_m = sd_y
        if centre is not None:
            centre = np.asarray(centre, dtype=np.float64)
            if centre.shape != (3,) or not np.all(np.isfinite(centre)):
                raise ValueError(f"drift state: the workspace centre must be 3 finite coordinates; got {centre}")
        self.centre = centre
        self.has_gain = centre is not None and noise.gain_sd > 0
        self.q = noise.walk_m_per_sqrt_s ** 2 / self.rate_hz
        self._inflate = self.rate_hz * noise.correlation_s
        self._max_step = noise.max_speed_m_s / self.rate_hz
        self.initial_var = float(initial_sd_m) ** 2
        self.max_var = 1.0  # (1 m)^2: bounds P over hours without anchors
        self.reset()

    def reset(self) -> None:
        self.b = np.zeros(3)
        self.g = np.zeros(3)
        self.P = np.full(3, self.initial_var)
        self.P_bg = np.zeros(3)
        self.P_gg = np.full(3, self.noise.gain_sd ** 2 if self.has_gain else 0.0)
        self.anchors_fused = 0

    def _r(self, sd: float | None) -> np.ndarray:
        s = self.noise.sd_m if sd is None or not math.isfinite(sd) else float(sd)
        return (s * s + self.output_sd_m ** 2) * self._inflate

    def step(self, y: np.ndarray, a: np.ndarray | None = None, sd: float | None = None) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        if a is not None:
            a = np.asarray(a, dtype=np.float64)
            if a.shape != (3,):
                raise ValueError(f"anchor: got a position of shape {a.shape}; expected (3,)")
            if np.all(np.isfinite(a)):
                r = self._r(sd)
                # the measurement row is [1, d]; without a gain state d = 0 and P_bg = P_gg = 0,
                # which is the one-state filter
                d = a - self.centre if self.has_gain else np.zeros(3)
                ph_b = self.P + self.P_bg * d
                ph_g = self.P_bg + self.P_gg * d
                S = ph_b + ph_g * d + r
                k_b, k_g = ph_b / S, ph_g / S
                innovation = a - y - self.b - self.g * d
                self.b = self.b + np.clip(k_b * innovation, -self._max_step, self._max_step)
                self.g = self.g + k_g * innovation
                self.P = self.P - k_b * ph_b
                self.P_bg = self.P_bg - k_b * ph_g
                self.P_gg = self.P_gg - k_g * ph_g
                self.anchors_fused += 1
        out = y + self.b
        self.P = np.minimum(self.P + self.q, self.max_var)  # b_{k+1} = b_k + w_k
        return out

    def process(self, Y: np.ndarray, A: np.ndarray | None = None, SD: np.ndarray | None = None) -> np.ndarray:
        Y = np.asarray(Y, dtype=np.float64)
        if Y.ndim != 2 or Y.shape[1] != 3:
            raise ValueError(f"drift state: got outputs of shape {Y.shape}; expected (samples, 3)")
        N = Y.shape[0]
        if A is None:
            has = np.zeros(N, dtype=bool)
        else:
            A = np.asarray(A, dtype=np.float64)
            if A.shape != (N, 3):
                raise ValueError(f"drift state: anchors {A.shape} do not match outputs {Y.shape}")
            has = np.all(np.isfinite(A), axis=1)
        if SD is not None and np.shape(SD) != (N,):
            raise ValueError(f"drift state: anchor s.d. {np.shape(SD)} do not match outputs {Y.shape}")
        out = np.empty_like(Y)
        k = 0
        for j in np.flatnonzero(has):
            # Samples k..j-1 carry no anchor: the bias is held and its variance grows (closed form,
            # the same floats as stepping: P + q per sample, capped).
            if j > k:
                out[k:j] = Y[k:j] + self.b
                self.advance(j - k)
            out[j] = self.step(Y[j], A[j], None if SD is None else float(SD[j]))
            k = j + 1
        if k < N:
            out[k:] = Y[k:] + self.b
            self.advance(N - k)
        return out

    def advance(self, n: int) -> None:
        """Account for ``n`` samples without an anchor (the bias is held, its variance grows), as
        ``n`` steps would; a caller that adds the bias itself between anchors uses this."""
        # n steps of P <- min(P + q, max) at once (equal to stepping up to rounding, ~1e-16 relative);
        # the gain is a constant: its variance and covariance with b do not change
        self.P = np.minimum(self.P + n * self.q, self.max_var)


@dataclass(frozen=True)
class DriftCheck:
    """One drift check: the subject moves to ``point`` from ``move_from_s``, fixates it from
    ``dwell_from_s`` to ``dwell_to_s``; anchors are the samples from ``anchor_from_s`` (the eyes
    have settled) to ``dwell_to_s``.  Seconds on the recording's clock, metres in the positions' frame."""

    point: tuple[float, float, float]
    move_from_s: float
    dwell_from_s: float
    dwell_to_s: float
    anchor_from_s: float


#: Where drift-check points lie by default, shoulder frame, metres: inside the workspace of the
#: synthetic subject's movements (the pick-and-place box).
DRIFT_CHECK_BOX = ((0.28, -0.12, -0.22), (0.50, 0.18, 0.10))


def plan_drift_checks(seconds: float, every_s: float, *, first_s: float | None = None, move_s: float = 0.8,
                      dwell_s: float = 1.0, settle_s: float = 0.3, seed: int = 0,
                      box: tuple[tuple[float, ...], tuple[float, ...]] = DRIFT_CHECK_BOX) -> list[DriftCheck]:
    """Drift checks every ``every_s`` seconds over ``seconds`` (the first at ``first_s``, default
    ``every_s``), each at a point drawn uniformly in ``box`` from its own seeded stream."""
    if not (math.isfinite(every_s) and every_s > move_s + dwell_s):
        raise ValueError(f"drift checks every {every_s} s leave no time between them (move {move_s} s + dwell {dwell_s} s)")
    rng = np.random.default_rng([int(seed) & (2**63 - 1), 0x0D21F7])
    lo, hi = np.asarray(box[0], dtype=np.float64), np.asarray(box[1], dtype=np.float64)
    out = []
    t = every_s if first_s is None else float(first_s)
    while t + move_s + dwell_s <= seconds:
        p = rng.uniform(lo, hi)
        out.append(DriftCheck(point=(float(p[0]), float(p[1]), float(p[2])), move_from_s=t, dwell_from_s=t + move_s,
                              dwell_to_s=t + move_s + dwell_s, anchor_from_s=t + move_s + settle_s))
        t += every_s
    return out


def drift_check_anchors(checks: list[DriftCheck], rate_hz: float = 500.0) -> Anchors:
    """The anchor rows of drift checks: one row per sample of each check's settled dwell."""
    ts, ps = [], []
    for c in checks:
        k0 = int(math.ceil(c.anchor_from_s * rate_hz - 1e-9))
        k1 = int(math.floor(c.dwell_to_s * rate_hz + 1e-9))
        k = np.arange(k0, k1)
        ts.append(k / rate_hz)
        ps.append(np.broadcast_to(np.asarray(c.point, dtype=np.float64), (k.size, 3)))
    if not ts:
        return Anchors(np.empty(0), np.empty((0, 3)), np.empty(0))
    t = np.concatenate(ts)
    return Anchors(t=t, xyz=np.vstack(ps), sd_m=np.full(t.shape, np.nan))


# ------------------------------------------------------------------ anchors on the bus (the decoder)

#: Anchors kept waiting for (or inside) their window; beyond, the one received first is dropped (counted).
ANCHOR_CAPACITY = 64
#: Anchor coordinates beyond this (metres, any axis) are refused: no point the person looks at is that far.
MAX_ANCHOR_ABS_M = 10.0
#: An anchor window longer than this (samples: 60 s at 500 Hz) is refused: nobody fixates a point that long.
MAX_ANCHOR_SAMPLES = 30_000
NEVER = 1 << 63  # beyond any acquisition index


class AnchorWindows:
    """Anchors whose window is not past, by acquisition sample index.

    ``next_start`` is the first index that may be an anchor sample (:data:`NEVER` with none
    pending), so the hot path tests ``k >= next_start`` and nothing else.  :meth:`at` is called
    with increasing indices; it drops the anchors whose window is past (``missed`` counts those no
    sample fell in: they came too late) and returns the newest anchor covering ``k``.
    """

    def __init__(self, capacity: int = ANCHOR_CAPACITY) -> None:
        self.capacity = int(capacity)
        self._items: list[list[Any]] = []  # [start, end, xyz (3,), sd or None, samples fused], in arrival order
        self.next_start = NEVER
        self.missed = 0
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._items)

    def add(self, start: int, end: int, xyz: np.ndarray, sd: float | None) -> None:
        self._items.append([int(start), int(end), np.asarray(xyz, dtype=np.float64), sd, 0])
        if len(self._items) > self.capacity:
            self._items.pop(0)
            self.dropped += 1
        self.next_start = min(self.next_start, int(start))

    def at(self, k: int) -> tuple[np.ndarray, float | None] | None:
        """The anchor (position, s.d.) covering sample ``k``, if any; forgets windows ending at or before ``k``."""
        keep, cover = [], None
        for item in self._items:
            if item[1] <= k:
                self.missed += item[4] == 0
                continue
            keep.append(item)
            if item[0] <= k:
                cover = item  # the newest covering anchor wins: it is the latest instruction
        self._items = keep
        self.next_start = min((max(item[0], k + 1) for item in keep), default=NEVER)
        if cover is None:
            return None
        cover[4] += 1
        return cover[2], cover[3]


def anchor_problem(msg: Any) -> str | None:
    """Why an :class:`Anchor` message cannot be fused, or None if it can."""
    xyz = (msg.x_m, msg.y_m, msg.z_m)
    if not all(math.isfinite(v) for v in xyz):
        return f"the point {xyz} is not finite"
    if max(abs(v) for v in xyz) > MAX_ANCHOR_ABS_M:
        return f"the point {xyz} lies beyond {MAX_ANCHOR_ABS_M:g} m"
    start, end = msg.header.sample_index, msg.end_index
    if end <= start:
        return f"the window [{start}, {end}) is empty"
    if end - start > MAX_ANCHOR_SAMPLES:
        return f"the window [{start}, {end}) is longer than {MAX_ANCHOR_SAMPLES} samples"
    if not (math.isfinite(msg.sd_m) and msg.sd_m >= 0):
        return f"sd_m {msg.sd_m} is not a non-negative number"
    return None
