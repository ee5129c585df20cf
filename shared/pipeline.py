"""The paper's decoder end to end, as pure numerics: fitting (Section II) and decoding (Section III).

Signals here are already on the 500 Hz processing clock (see :class:`shared.dsp.Resampler`); files,
resampling from device rates and validation of recordings live in :mod:`shared.io.recording`.

EEG inputs (``inputs="eeg"``)::

    x_k (K raw channels, uV) -> low-pass eq. (1) -> mean removal eqs. (2)-(3) (by default with a
        forgetting factor, see PipelineConfig) -> CAR eq. (4)
        -> selected channels (eq. 5) -> PCA eq. (7) -> u_k -> state space eq. (9) -> y_k
        -> inverse of eq. (8) -> position (m)

EMG inputs (``inputs="emg"``, the baseline of Table I)::

    x_k (5 muscles, uV) -> linear envelope (high-pass, rectify, low-pass, normalise)
        -> PCA -> u_k -> state space -> y_k -> inverse of eq. (8)

Positions for training and for the metrics: the tracker interpolated onto the 500 Hz clock, then
the order-3, 3 Hz Butterworth low-pass of Section II-B (the reference the model is trained to
output and is scored against).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from shared.dsp import (
    EEG_RATE,
    ButterworthLowPass,
    CommonAverageReference,
    LinearEnvelope,
    MinMaxScaler,
    mean_removal as make_mean_removal,
)
from shared.features import PCA, ChannelSelection, fit_pca, select_channels
from shared.anchors import AnchorNoise, DriftState
from shared.decoding import KalmanDecoder, StateSpaceDecoder

#: The largest lead (or, negative, delay) of the training targets, in ms.
MAX_LEAD_MS = 1000.0

__all__ = [
    "FilterSpec",
    "EnvelopeSpec",
    "PipelineConfig",
    "StateSpaceMatrices",
    "DecoderModel",
    "FeatureExtractor",
    "OutputDecoder",
    "PositionDecoder",
    "held_out_rmse_m",
    "drift_state_for",
    "filter_positions",
    "score_positions",
    "reference_positions",
    "decode_and_score",
    "training_targets",
    "zero_phase_positions",
    "shift_positions",
    "lead_axes_ms",
    "filter_delays_ms",
    "fit_model",
    "ModelRefused",
    "AcceptanceRule",
    "cross_validate",
    "drift_response",
]


@dataclass(frozen=True)
class FilterSpec:
    """A causal Butterworth low-pass (eq. 1): order p, cut-off f_c (Hz) at ``rate_hz``."""

    order: int
    cutoff_hz: float
    rate_hz: float = EEG_RATE


@dataclass(frozen=True)
class EnvelopeSpec:
    """The EMG linear envelope's filters (see :class:`shared.dsp.LinearEnvelope`)."""

    highpass_hz: float = 20.0
    lowpass_hz: float = 3.0
    lowpass_order: int = 2


@dataclass(frozen=True)
class PipelineConfig:
    """Every choice of the method, with the paper's values as defaults.

    ``order`` fixes the state dimension n; left ``None``, N4SID picks it from the singular values
    (:func:`shared.sysid.select_order`) among ``min_order``..``max_order``: 2..4 by default, the
    paper's range (Section III-C: "a model of order n in {2, ..., 4}").

    ``focus``: ``"simulation"`` (default) re-fits B and D, with N4SID's A and C, to minimise the
    open-loop decoding error on the training recordings (:func:`shared.sysid.simulation_input_matrices`),
    which is how the decoder uses the model; ``"prediction"`` keeps N4SID's own B and D of
    eqs. (21)-(22), the paper's literal method.  On the synthetic subject the simulation focus
    lifts Experiment I from CC 0.70/0.79/0.74 to 0.83/0.85/0.84 (README).  Q, R, S are those of
    eq. (24) either way.

    ``variance``: PCA keeps the fewest components explaining more than this share; by default 0.95
    for EEG (Section II-A) and 0.999 for the five EMG envelopes, whose co-activation puts more than
    95 % of the variance in one component, which cannot carry three coordinates.

    ``warmup_s`` leaves the first seconds of each *training* recording out of channel selection,
    PCA and identification: there the recursive mean of eq. (2) has seen few samples and is still
    far from the ensemble mean.  Decoding and the metrics always use every sample.

    ``mean_removal``: ``"exponential"`` (default) is eq. (2) with a forgetting factor of time
    constant ``mean_time_constant_s`` (:class:`shared.dsp.ExponentialMeanRemoval`), which follows
    electrode drift over a session of an hour; ``"cumulative"`` is eq. (2) exactly as the paper
    writes it, whose mean runs over every sample since the start (issue 15: on a 10-minute test
    with random-walk electrode drift it lets the drift through as a position bias).  The default
    5 s was chosen by measurement (``benchmarks/bench_drift.py``, README "Decoding over a whole
    session"): over 10 minutes with a walk of 5 uV/sqrt(s) it keeps the whole test's RMSE within
    0.9-1.25x the first two minutes' (15 s: up to 1.6x; eq. 2: up to 5.7x).

    ``targets`` (issue 16): the positions the decoder's output is fitted to.  ``"zero-phase"``
    (default) is the position low-pass run forward and backward, the hand as it was (calibration
    is offline; the decoder stays causal); ``"causal"`` is the paper's, run forward only, which is
    about 106 ms late, so a model fitted to it decodes a delayed hand.  Either way N4SID identifies
    the dynamics (A, C) against the causal targets and, with the simulation focus, B and D are fitted
    to ``targets`` (see :func:`fit_model`).  ``lead="auto"`` (default) leads them per axis by the
    lag the model shows on the held-out calibration recording (:func:`_fit_auto_lead`);
    ``lead="fixed"`` leads them by ``lead_ms``, one value or one per axis (negative: a delay; the
    paper's method is ``targets="causal", lead="fixed", lead_ms=0``).  Measured
    (``benchmarks/bench_lag.py``, README "Lag"): the paper's targets decode 60-100 ms late against
    the raw tracker; the zero-phase ones unled within 30 ms on Experiment I but 37 ms on
    pick-and-place's depth, which the automatic lead brings to 15 ms, at the same CC.
    """

    inputs: str = "eeg"
    signal_filter: FilterSpec = FilterSpec(2, 2.0)
    position_filter: FilterSpec = FilterSpec(3, 3.0)
    envelope: EnvelopeSpec = EnvelopeSpec()
    variance: float | None = None
    min_per_coordinate: int = 2
    signed_correlation: bool = False
    order: int | None = None
    min_order: int = 2
    max_order: int = 4
    block_rows: int = 20
    warmup_s: float = 2.0
    focus: str = "simulation"
    mean_removal: str = "exponential"
    mean_time_constant_s: float = 5.0
    targets: str = "zero-phase"
    lead: str = "auto"
    lead_ms: float | tuple[float, float, float] = 0.0

    def __post_init__(self) -> None:
        if self.targets not in ("causal", "zero-phase"):
            raise ValueError(f"targets must be 'causal' or 'zero-phase'; got {self.targets!r}")
        if self.lead not in ("fixed", "auto"):
            raise ValueError(f"lead must be 'fixed' or 'auto'; got {self.lead!r}")
        lead = self.lead_ms
        if isinstance(lead, (list, tuple, np.ndarray)):
            lead = tuple(float(v) for v in lead)
            if len(lead) != 3:
                raise ValueError(f"lead_ms per axis needs 3 values (x, y, z); got {len(lead)}")
            object.__setattr__(self, "lead_ms", lead)
        else:
            lead = (float(lead),)
        if not all(np.isfinite(v) and -MAX_LEAD_MS <= v <= MAX_LEAD_MS for v in lead):
            raise ValueError(f"lead_ms must lie in -{MAX_LEAD_MS:g}..{MAX_LEAD_MS:g} ms; got {self.lead_ms}")
        if self.mean_removal not in ("cumulative", "exponential"):
            raise ValueError(f"mean_removal must be 'cumulative' or 'exponential'; got {self.mean_removal!r}")
        if not (np.isfinite(self.mean_time_constant_s) and self.mean_time_constant_s > 0):
            raise ValueError(f"mean_time_constant_s must be a positive number of seconds; got {self.mean_time_constant_s}")
        if self.inputs not in ("eeg", "emg"):
            raise ValueError(f"inputs must be 'eeg' or 'emg'; got {self.inputs!r}")
        if self.focus not in ("prediction", "simulation"):
            raise ValueError(f"focus must be 'prediction' or 'simulation'; got {self.focus!r}")


@dataclass(frozen=True)
class StateSpaceMatrices:
    """The identified realisation (A, B, C, D, Q, R, S) of eq. (9) and eq. (24)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    singular_values: np.ndarray
    block_rows: int

    @property
    def order(self) -> int:
        return int(self.A.shape[0])


@dataclass
class DecoderModel:
    """Everything decoding needs, fitted from training recordings (saved by :mod:`shared.model_file`).

    Attributes
    ----------
    channels : list of str
        All input channels, in order (the CAR of eq. 4 averages over every one of them).
    selected : tuple of int
        Indices into ``channels`` of the channels passed to PCA (all of them for EMG).
    pca, scaler, system :
        PCA basis (eq. 7), min-max scaling of positions (eq. 8), identified model (eq. 9).
    envelope_scale : ndarray or None
        EMG normalisation factors (EMG models only).
    selection : ChannelSelection or None
        Correlations and threshold of the channel selection (EEG models only).
    provenance : dict
        Training files, their hashes and sizes, software version, fit time.
    """

    config: PipelineConfig
    channels: list[str]
    selected: tuple[int, ...]
    pca: PCA
    scaler: MinMaxScaler
    system: StateSpaceMatrices
    envelope_scale: np.ndarray | None = None
    selection: ChannelSelection | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def selected_channels(self) -> list[str]:
        return [self.channels[i] for i in self.selected]


class FeatureExtractor:
    """Streaming preprocessing of a fitted model: raw 500 Hz sample x_k (K,) -> PCA input u_k (m,).

    ``step`` and ``process`` share state and give the same numbers; ``reset`` starts a new
    recording (filter start-up and the recursive mean begin again).
    """

    def __init__(self, model: DecoderModel) -> None:
        self.model = model
        K = len(model.channels)
        cfg = model.config
        self.n_channels = K
        self._sel = np.asarray(model.selected, dtype=np.intp)
        self._basis = model.pca.basis[:, :]
        if cfg.inputs == "eeg":
            f = cfg.signal_filter
            self.lowpass = ButterworthLowPass(K, f.order, f.cutoff_hz, f.rate_hz)
            self.mean = make_mean_removal(cfg.mean_removal, K, cfg.mean_time_constant_s, f.rate_hz)
            self.car = CommonAverageReference(K)
            self.envelope = None
        else:
            e = cfg.envelope
            self.envelope = LinearEnvelope(K, EEG_RATE, e.highpass_hz, e.lowpass_hz, e.lowpass_order, model.envelope_scale)

    def reset(self) -> None:
        if self.envelope is None:
            self.lowpass.reset()
            self.mean.reset()
        else:
            self.envelope.reset()

    def step(self, x: np.ndarray) -> np.ndarray:
        if self.envelope is None:
            w = self.mean.step(self.lowpass.step(x))
            w = w - w.mean()  # eq. (4), inlined: the hot path of the real-time chain
        else:
            w = self.envelope.step(x)
        return w[self._sel] @ self._basis

    def process(self, X: np.ndarray) -> np.ndarray:
        if self.envelope is None:
            W = self.car.process(self.mean.process(self.lowpass.process(X)))
        else:
            W = self.envelope.process(X)
        return W[:, self._sel] @ self._basis

    def referenced(self, X: np.ndarray) -> np.ndarray:
        """The stage before selection (CAR-referenced channels, or EMG envelopes), for fitting."""
        if self.envelope is None:
            return self.car.process(self.mean.process(self.lowpass.process(X)))
        return self.envelope.process(X)


def held_out_rmse_m(model: DecoderModel) -> np.ndarray | None:
    """The model's RMSE per axis (metres) on the calibration recording it was not fitted on, if
    ``fit`` cross-validated it (``provenance["cross_validation"]``), else None."""
    cv = model.provenance.get("cross_validation") if isinstance(model.provenance, dict) else None
    try:
        v = np.asarray(cv["rmse_m"], dtype=np.float64)
    except (TypeError, KeyError, ValueError):
        return None
    return v if v.shape == (3,) and np.all(np.isfinite(v)) else None


def drift_state_for(model: DecoderModel, noise: AnchorNoise | None = None) -> DriftState:
    """The drift state of :mod:`shared.anchors` for ``model``: its decoder error is the held-out RMSE,
    the centre of its hold gain the midpoint of eq. (8)'s training range, the correlation time of its
    error (when ``noise`` leaves it None) the one for its mean removal (:meth:`AnchorNoise.for_mean_removal`)."""
    centre = (model.scaler.minimum + model.scaler.maximum) / 2.0 if model.scaler.minimum.shape == (3,) else None
    noise = (noise or AnchorNoise()).for_mean_removal(model.config.mean_removal)
    return DriftState(noise, output_sd_m=held_out_rmse_m(model), centre=centre)


class OutputDecoder:
    """The decoder after the features: PCA inputs u_k (eq. 7) -> decoded position in metres.

    Eq. (9) (with ``kalman=True`` the stochastic model as a :class:`shared.decoding.KalmanDecoder`,
    which fuses an optional position measurement ``z``, metres, scaled by eq. 8 here), then eq. (8)
    solved for Z (:meth:`MinMaxScaler.inverse`) and the drift state of :mod:`shared.anchors` added.
    :class:`PositionDecoder` runs it after its :class:`FeatureExtractor`; the decoder service runs it
    on the features preprocessing publishes.

    Two ways to drive the drift state, which give the same numbers: :meth:`step` / :meth:`process`
    step it on every sample; the live decoder, by acquisition sample index, adds the drift ``b`` to
    :meth:`scaled`'s output and steps the state only on anchor samples (:meth:`fuse`), where its
    variance first grows by the samples since its last step in one go
    (:meth:`shared.anchors.DriftState.advance`, the same sum).
    """

    def __init__(self, model: DecoderModel, *, kalman: bool = False, measurement_cov: float = 1e-3,
                 anchor_noise: AnchorNoise | None = None) -> None:
        s = model.system
        self.model = model
        self.kalman = kalman
        self.n_inputs = model.pca.n_components
        if kalman:
            self.core: StateSpaceDecoder | KalmanDecoder = KalmanDecoder(
                s.A, s.B, s.C, s.D, s.Q, s.R, s.S, measurement_cov=measurement_cov
            )
        else:
            self.core = StateSpaceDecoder(s.A, s.B, s.C, s.D)
        self.drift = drift_state_for(model, anchor_noise)
        self.inverse = model.scaler.inverse  # eq. (8) solved for Z
        self.next_k = -1  # by sample index: the sample after the drift state's last step (-1: none yet)

    def reset(self) -> None:
        self.core.reset()
        self.drift.reset()
        self.next_k = -1

    def scaled(self, u: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
        """Eq. (9) for one sample: the scaled output y_k (with ``kalman``, ``z`` in metres fused)."""
        if self.kalman:
            return self.core.step(u, None if z is None else self.model.scaler.transform(z))
        return self.core.step(u)

    def position(self, y: np.ndarray) -> np.ndarray:
        """The position of scaled output ``y`` off anchor samples: eq. (8) inverted, plus the drift."""
        return self.inverse(y) + self.drift.b

    def fuse(self, k: int, y: np.ndarray, anchor: np.ndarray, sd: float | None) -> np.ndarray:
        """The position of sample ``k`` (scaled output ``y``) with ``anchor`` (metres) fused by the drift
        state, as if it had stepped on every sample since its last step."""
        if 0 <= self.next_k < k:
            self.drift.advance(k - self.next_k)
        z = self.drift.step(self.inverse(y), anchor, sd)
        self.next_k = k + 1
        return z

    def step(self, u: np.ndarray, z: np.ndarray | None = None, anchor: np.ndarray | None = None,
             anchor_sd: float | None = None) -> np.ndarray:
        return self.drift.step(self.inverse(self.scaled(u, z)), anchor, anchor_sd)

    def process(self, U: np.ndarray, Z: np.ndarray | None = None, anchors: np.ndarray | None = None,
                anchor_sd: np.ndarray | None = None) -> np.ndarray:
        if self.kalman:
            Y = self.core.process(U, None if Z is None else self.model.scaler.transform(Z))
        else:
            Y = self.core.process(U)
        return self.drift.process(self.inverse(Y), anchors, anchor_sd)


class PositionDecoder:
    """The whole real-time decoder: raw 500 Hz sample -> decoded position in metres (shoulder frame):
    a :class:`FeatureExtractor` then an :class:`OutputDecoder`.

    With ``kalman=True`` the stochastic model runs as a :class:`shared.decoding.KalmanDecoder` and
    ``step(x, z)`` fuses an optional position measurement ``z`` (metres; scaled by eq. 8 here).

    Anchors (``step(x, anchor=a)``, ``process(X, anchors=A)``: positions in metres, NaN rows none)
    are fused by the drift state of :mod:`shared.anchors` (``anchor_noise``), added to the output;
    without anchors it stays zero and the output is the model's.
    """

    def __init__(self, model: DecoderModel, *, kalman: bool = False, measurement_cov: float = 1e-3,
                 anchor_noise: AnchorNoise | None = None) -> None:
        self.model = model
        self.features = FeatureExtractor(model)
        self.output = OutputDecoder(model, kalman=kalman, measurement_cov=measurement_cov, anchor_noise=anchor_noise)
        self.kalman = kalman
        self.decoder = self.output.core
        self.drift = self.output.drift

    def reset(self) -> None:
        self.features.reset()
        self.output.reset()

    def step(self, x: np.ndarray, z: np.ndarray | None = None, anchor: np.ndarray | None = None,
             anchor_sd: float | None = None) -> np.ndarray:
        return self.output.step(self.features.step(x), z, anchor, anchor_sd)

    def process(self, X: np.ndarray, Z: np.ndarray | None = None, anchors: np.ndarray | None = None,
                anchor_sd: np.ndarray | None = None) -> np.ndarray:
        return self.output.process(self.features.process(X), Z, anchors, anchor_sd)


def training_targets(Z: np.ndarray, config: PipelineConfig) -> np.ndarray:
    """The positions a model is identified against (Section II-B), on the 500 Hz clock.

    ``targets="causal"``: the order-3, 3 Hz Butterworth run forward, as the paper does (it delays
    the hand by about 106 ms at DC, and the model learns to reproduce that delay).
    ``"zero-phase"``: the same filter forward and backward (calibration is offline, so the
    targets may look ahead; the decoder stays causal).  ``lead_ms`` then shifts the targets earlier
    by that much, so the model learns to output where the hand will be that much later than its
    inputs (to cancel the EEG low-pass's own delay, eq. 1); the last samples hold the final value.
    """
    Z = np.asarray(Z, dtype=np.float64)
    spec = config.position_filter
    out = filter_positions(Z, spec) if config.targets == "causal" else zero_phase_positions(Z, spec)
    return shift_positions(out, lead_axes_ms(config), spec.rate_hz)


def filter_delays_ms(config: PipelineConfig) -> dict[str, Any]:
    """The filters' own delays at DC, in ms, reported apart from the measured lag (issue 16).

    ``signals``: the input low-pass (eq. 1 for EEG, the envelope's low-pass for EMG), which every
    decoded sample carries; ``targets``: per axis, how late the training targets are against the
    hand (the causal position low-pass's delay, 0 for zero-phase targets, less the lead), which the
    model learns to reproduce.
    """
    from shared.dsp import butterworth_sos, dc_group_delay

    if config.inputs == "emg":
        e = config.envelope
        spec = FilterSpec(e.lowpass_order, e.lowpass_hz)
    else:
        spec = config.signal_filter
    p = config.position_filter
    position = dc_group_delay(butterworth_sos(p.order, p.cutoff_hz, p.rate_hz), p.rate_hz) * 1000.0
    base = position if config.targets == "causal" else 0.0
    return {"signals": dc_group_delay(butterworth_sos(spec.order, spec.cutoff_hz, spec.rate_hz), spec.rate_hz) * 1000.0,
            "targets": [base - lead for lead in lead_axes_ms(config)]}


def lead_axes_ms(config: PipelineConfig) -> tuple[float, float, float]:
    """``config.lead_ms`` per axis (x, y, z): one value for all three, or three."""
    lead = config.lead_ms
    return tuple(lead) if isinstance(lead, tuple) else (float(lead),) * 3  # type: ignore[return-value]


def zero_phase_positions(Z: np.ndarray, spec: FilterSpec = FilterSpec(3, 3.0)) -> np.ndarray:
    """The position low-pass run forward and backward (no phase lag; offline only): the hand as it was."""
    from scipy import signal

    from shared.dsp import butterworth_sos

    return signal.sosfiltfilt(butterworth_sos(spec.order, spec.cutoff_hz, spec.rate_hz), np.asarray(Z, np.float64), axis=0)


def shift_positions(Z: np.ndarray, lead_ms: Sequence[float], rate_hz: float = EEG_RATE) -> np.ndarray:
    """Column i of ``Z`` led by ``lead_ms[i]`` (negative: delayed), in whole samples; the samples
    shifted in hold the last (first) value."""
    Z = np.asarray(Z, dtype=np.float64)
    out = Z.copy()
    n = Z.shape[0]
    for i, ms in enumerate(lead_ms):
        h = min(int(round(ms * rate_hz / 1000.0)), n) if ms >= 0 else -min(int(round(-ms * rate_hz / 1000.0)), n)
        if h > 0:
            out[: n - h, i], out[n - h:, i] = Z[h:, i], Z[-1, i]
        elif h < 0:
            out[-h:, i], out[:-h, i] = Z[: n + h, i], Z[0, i]
    return out


def score_positions(positions: np.ndarray, decoded: np.ndarray, position_filter: FilterSpec = FilterSpec(3, 3.0), *,
                    reference: str = "filtered") -> dict[str, Any]:
    """Eqs. (26)-(27) and the lag of ``decoded`` against the tracker ``positions`` (the same samples).

    The one scoring of a decoded path (offline, live, the study, the trainer, the synthetic
    sessions): ``reference="raw"`` scores against the tracker as measured (what a user feels),
    ``"filtered"`` against it low-passed by ``position_filter``, the paper's comparison.  Returns
    :func:`shared.metrics.axis_metrics` (``cc``, ``rmse_cm``) with ``reference`` and ``lag_ms`` per
    axis (:func:`shared.metrics.lag_ms`; None where it cannot be measured: fewer samples than its
    search range, or a constant path).
    """
    from shared.metrics import axis_metrics, lag_ms

    if reference not in ("raw", "filtered"):
        raise ValueError(f"reference must be 'raw' or 'filtered'; got {reference!r}")
    actual = reference_positions(positions, position_filter, reference)
    out = axis_metrics(actual, decoded)
    out["reference"] = reference
    lags = lag_ms(actual, decoded, position_filter.rate_hz) if np.asarray(decoded).shape[0] > 451 else {}
    out["lag_ms"] = {ax: (float(lags[ax]) if ax in lags and np.isfinite(lags[ax]) else None) for ax in "xyz"}
    return out


def reference_positions(positions: np.ndarray, position_filter: FilterSpec = FilterSpec(3, 3.0),
                        reference: str = "filtered") -> np.ndarray:
    """What a decoded path is scored against: the tracker as measured (``raw``) or low-passed (``filtered``)."""
    return np.asarray(positions, dtype=np.float64) if reference == "raw" else filter_positions(positions, position_filter)


def decode_and_score(model: DecoderModel, signals: np.ndarray, positions: np.ndarray, *,
                     reference: str = "filtered") -> tuple[np.ndarray, dict[str, Any]]:
    """Decode ``signals`` open loop from the first sample (:class:`PositionDecoder`) and score them
    (:func:`score_positions` with the model's position filter)."""
    decoded = PositionDecoder(model).process(signals)
    return decoded, score_positions(positions, decoded, model.config.position_filter, reference=reference)


def filter_positions(Z: np.ndarray, spec: FilterSpec = FilterSpec(3, 3.0)) -> np.ndarray:
    """Section II-B: the order-3, 3 Hz Butterworth low-pass of positions on the 500 Hz clock."""
    Z = np.asarray(Z, dtype=np.float64)
    return ButterworthLowPass(Z.shape[1], spec.order, spec.cutoff_hz, spec.rate_hz).process(Z)


class ModelRefused(ValueError):
    """``fit`` refused a model that would run away (issue 15): the message is one line saying why and what to do."""


@dataclass(frozen=True)
class AcceptanceRule:
    """When ``fit`` refuses a model (issue 15, "no runaway models").

    A model is refused when, decoding the calibration recording it was not fitted on (see
    :func:`cross_validate`), its CC on some axis is below ``min_cc`` or its RMSE on some axis is more
    than ``max_rmse_fraction`` of that axis's range in calibration; or when its open-loop gain makes
    a drift of the size seen in calibration (the inputs' content below ``drift_band_hz`` that the
    positions do not explain) move the output over more than ``max_drift_fraction`` times the
    workspace (eq. 8's [-1, 1]) on some axis (:func:`drift_response`), or when it is unstable.  The
    margin of 3 is there because that residual also holds slow content that is not drift (a pursuit
    lag, a slowly moved object, noise): good 60 s models of Experiment II reach 1.7x, the short
    recordings of the tests (with a random walk of 7 uV/sqrt(s)) 2.4x.  The defaults pass every 60 s calibration of
    the paper's experiments on the synthetic subject and refuse the 20 s calibrations that decode a
    10-minute test with CC near 0.1 (README, "No runaway models").
    """

    min_cc: float = 0.2
    max_rmse_fraction: float = 0.5
    max_drift_fraction: float = 3.0
    drift_band_hz: float = 0.05

    def check(self, cross_validation: dict | None, drift: dict, scaler: MinMaxScaler) -> str | None:
        """The reason to refuse, in one line, or None to accept."""
        axes = ("x", "y", "z")
        if not drift["stable"]:
            return (f"the identified model is unstable (largest pole modulus {drift['max_pole_modulus']:.4f}); "
                    "calibrate longer")
        if cross_validation is not None:
            cc = cross_validation["cc"]
            rmse = cross_validation["rmse_m"]
            span = scaler.maximum - scaler.minimum
            bad_cc = [f"{a} {c:.2f}" for a, c in zip(axes, cc) if not c >= self.min_cc]
            if bad_cc:
                return (f"the model decodes the calibration recording it was not fitted on with CC "
                        f"{', '.join(bad_cc)} (floor {self.min_cc:g}); calibrate longer (the paper: two recordings of 60 s)")
            bad_rmse = [f"{a} {r * 100:.1f} cm of a {w * 100:.1f} cm range" for a, r, w in zip(axes, rmse, span)
                        if not r <= self.max_rmse_fraction * w]
            if bad_rmse:
                return (f"the model decodes the calibration recording it was not fitted on with RMSE {', '.join(bad_rmse)} "
                        f"(more than {self.max_rmse_fraction:g} of the range); calibrate longer (the paper: two recordings of 60 s)")
        swing = drift["output_swing"]
        big = [f"{a} {w:.2f}" for a, w in zip(axes, swing) if not w <= 2.0 * self.max_drift_fraction]
        if big:
            return (f"the model's open-loop gain turns a drift of the size seen in calibration into an output swing of "
                    f"{', '.join(big)} on eq. (8)'s scale (the workspace spans 2); calibrate longer")
        return None


def _axis_scores(actual_m: np.ndarray, decoded_m: np.ndarray) -> tuple[list[float], list[float]]:
    from shared.metrics import pearson_cc, rmse

    return ([float(v) for v in np.nan_to_num(pearson_cc(actual_m, decoded_m), nan=0.0)],
            [float(v) for v in rmse(actual_m, decoded_m)])


def cross_validate(Us: list[np.ndarray], Ys: list[np.ndarray], scaler: MinMaxScaler, config: PipelineConfig,
                   orders: list[int], references: list[np.ndarray] | None = None,
                   dynamics: list[np.ndarray] | None = None, identify: Any = None) -> dict:
    """Each calibration recording decoded by a model identified on the others, for every candidate order.

    The features (channel selection, PCA) are those of the whole calibration, as the paper's channel
    selection uses both recordings; the state-space model (N4SID's A, C and the B, D of the
    configured focus) is what is fitted on the other recording(s).  Scores are eqs. (26)-(27) in
    metres against the low-passed positions (the training targets), averaged over the held-out
    recordings.  ``references`` (scaled like ``Ys``; default ``Ys``): the positions the lag is
    measured against, the hand without the low-pass's phase lag (:func:`zero_phase_positions`),
    so ``lag_ms`` (:func:`shared.metrics.lag_ms`, positive: decoded late) is what a user would feel;
    ``hand_cc`` and ``hand_rmse_m`` score against them too.  ``dynamics`` (scaled; default ``Ys``):
    the positions N4SID identifies A and C against (see :func:`fit_model`); ``identify``: what runs
    N4SID (default :func:`shared.sysid.n4sid`).
    Returns ``{"orders": {n: {"cc": [..], "rmse_m": [..], "lag_ms": [..], "folds": k}}, "recordings": R}``.
    """
    from shared.metrics import lag_ms
    from shared.sysid import n4sid, simulation_input_matrices

    identify = n4sid if identify is None else identify
    refs = Ys if references is None else references
    out: dict[str, dict] = {}
    R = len(Us)
    for n in orders:
        ccs, errs, lags, hand_ccs, hand_errs = [], [], [], [], []
        for r in range(R):
            U_fit = [U for k, U in enumerate(Us) if k != r]
            Y_fit = [Y for k, Y in enumerate(Ys) if k != r]
            Y_dyn = [Y for k, Y in enumerate(dynamics if dynamics is not None else Ys) if k != r]
            try:
                ident = identify(np.vstack(U_fit), np.vstack(Y_dyn), order=n, block_rows=config.block_rows)
            except ValueError:
                continue  # too short for this order on one recording: that candidate has no score
            B, D = ident.B, ident.D
            if config.focus == "simulation":
                B, D = simulation_input_matrices(ident.A, ident.C, U_fit, Y_fit)
            Yh = StateSpaceDecoder(ident.A, B, ident.C, D).process(Us[r])
            cc, err = _axis_scores(scaler.inverse(Ys[r]), scaler.inverse(Yh))
            ccs.append(cc)
            errs.append(err)
            lag = lag_ms(refs[r], Yh, EEG_RATE)
            lags.append([float(np.nan_to_num(lag[ax], nan=0.0)) for ax in "xyz"])
            hand_cc, hand_err = _axis_scores(scaler.inverse(refs[r]), scaler.inverse(Yh))
            hand_ccs.append(hand_cc)
            hand_errs.append(hand_err)
        if ccs:
            out[str(n)] = {"cc": np.mean(ccs, axis=0).tolist(), "rmse_m": np.mean(errs, axis=0).tolist(),
                           "lag_ms": np.mean(lags, axis=0).tolist(), "hand_cc": np.mean(hand_ccs, axis=0).tolist(),
                           "hand_rmse_m": np.mean(hand_errs, axis=0).tolist(), "folds": len(ccs)}
    return {"orders": out, "recordings": R}


def drift_response(system: StateSpaceMatrices, Us: list[np.ndarray], Ys: list[np.ndarray],
                   band_hz: float = 0.05) -> dict:
    """How far a drift of the size seen in calibration moves the output, through the model's dynamics.

    The drift seen in calibration is the inputs' content below ``band_hz`` that the positions'
    content in the same band does not explain (the residual of a least-squares fit of the slow
    inputs on the slow scaled positions, per recording): electrode drift, not slow movement.  It is
    run through the identified system open loop (eq. 9 from zero state, as the decoder runs it); the
    output swing is the peak-to-peak of the response per axis, on eq. (8)'s scale, where the
    workspace spans 2.  The system as a python-control state-space object gives its poles (is it
    stable?) and its DC gain C (I - A)^-1 B + D, reported beside: the DC gain alone would overstate
    the risk of a model whose inputs are high-passed by the forgetting mean (it never sees DC).
    """
    import control

    sys_ = control.ss(system.A, system.B, system.C, system.D, 1.0 / EEG_RATE)
    poles = np.asarray(control.poles(sys_))
    max_pole = float(np.max(np.abs(poles))) if poles.size else 0.0
    stable = bool(max_pole < 1.0)
    l = system.C.shape[0]
    if not stable:
        return {"stable": False, "max_pole_modulus": max_pole, "dc_gain": None, "output_swing": [float("inf")] * l}
    G = np.asarray(control.dcgain(sys_), dtype=np.float64).reshape(system.D.shape)
    swing = np.zeros(l)
    settle = int(2.0 * EEG_RATE)  # the response from zero state takes a moment to start
    for U, Y in zip(Us, Ys):
        u_slow = ButterworthLowPass(U.shape[1], 2, band_hz, EEG_RATE).process(U)
        y_slow = ButterworthLowPass(Y.shape[1], 2, band_hz, EEG_RATE).process(Y)
        regressors = np.column_stack([y_slow, np.ones(Y.shape[0])])
        coef = np.linalg.lstsq(regressors, u_slow, rcond=None)[0]
        out = StateSpaceDecoder(system.A, system.B, system.C, system.D).process(u_slow - regressors @ coef)[settle:]
        if out.shape[0]:
            swing = np.maximum(swing, out.max(axis=0) - out.min(axis=0))
    return {"stable": True, "max_pole_modulus": max_pole, "dc_gain": G.tolist(), "output_swing": swing.tolist()}


def fit_model(
    recordings: list[tuple[np.ndarray, np.ndarray]],
    channels: list[str],
    config: PipelineConfig = PipelineConfig(),
    *,
    provenance: dict[str, Any] | None = None,
    acceptance: AcceptanceRule | None = AcceptanceRule(),
    identify: Any = None,
) -> DecoderModel:
    """Fit the paper's decoder from training recordings on the 500 Hz clock.

    Parameters
    ----------
    recordings : list of (X, Z)
        Per recording, raw signals X (N, K) in uV and tracker positions Z (N, 3) in metres on the
        same 500 Hz clock (unfiltered: the position low-pass is applied here).
    channels : list of str
        Labels of the K columns of every X.
    config : PipelineConfig

    acceptance : AcceptanceRule or None
        The rule that refuses runaway models (None: accept any model, scores still computed).
    identify : callable or None
        What runs N4SID (default :func:`shared.sysid.n4sid`; ``lead="auto"`` passes an
        :class:`IdentificationMemo`, so its passes identify each unchanged system once).

    Raises
    ------
    ModelRefused
        The model fails ``acceptance`` (one line: why, and "calibrate longer").
    ValueError
        With a message naming the problem (too few recordings for channel selection, a recording
        too short for the block rows, degenerate positions, ...).
    """
    if config.lead == "auto":
        return _fit_auto_lead(recordings, channels, config, provenance=provenance, acceptance=acceptance)
    from shared.sysid import n4sid  # the identification is the heavy import; keep it local

    identify = n4sid if identify is None else identify

    t0 = time.perf_counter()
    if not recordings:
        raise ValueError("fitting needs at least one training recording")
    K = len(channels)
    for r, (X, Z) in enumerate(recordings):
        if X.ndim != 2 or X.shape[1] != K:
            raise ValueError(f"training recording {r + 1} has {X.shape[1] if X.ndim == 2 else '?'} channels; expected {K}")
        if Z.shape != (X.shape[0], 3):
            raise ValueError(f"training recording {r + 1}: positions {Z.shape} do not match {X.shape[0]} signal samples")
        bad = ~np.all(np.isfinite(X), axis=0)
        if np.any(bad):
            raise ValueError(f"training recording {r + 1}: channel(s) {', '.join(channels[i] for i in np.flatnonzero(bad))} hold NaN or infinity")
        if not np.all(np.isfinite(Z)):
            raise ValueError(f"training recording {r + 1}: positions hold NaN or infinity")
    warm = int(round(config.warmup_s * EEG_RATE))
    for r, (X, _) in enumerate(recordings):
        if X.shape[0] <= warm + 2 * config.block_rows:
            raise ValueError(
                f"training recording {r + 1} is too short: {X.shape[0] / EEG_RATE:.2f} s on the 500 Hz clock, "
                f"after a {config.warmup_s:g} s warm-up nothing is left for {config.block_rows} block rows"
            )

    # Positions: low-pass (Section II-B), then eq. (8) with min/max over every training recording.
    Zf = [training_targets(Z, config)[warm:] for _, Z in recordings]
    scaler = MinMaxScaler.fit(np.vstack(Zf))
    Ys = [scaler.transform(Z) for Z in Zf]
    hands = [scaler.transform(zero_phase_positions(Z, config.position_filter)[warm:]) for _, Z in recordings]
    # The dynamics (N4SID's A and C) are identified against the paper's causal targets, whatever the
    # targets: N4SID's projections assume outputs that depend on past inputs only, and a target that
    # looks ahead (zero-phase, or led) breaks that (issue 16: on Experiments I and II, A and C from the
    # zero-phase targets cost 0.03-0.05 of CC on one axis).  The simulation focus then fits B and D,
    # which set the output's timing, to the chosen targets.  The prediction focus keeps N4SID's own B
    # and D, so it identifies everything against the chosen targets.
    if config.focus == "simulation" and (config.targets != "causal" or any(lead_axes_ms(config))):
        dynamics = [scaler.transform(filter_positions(Z, config.position_filter)[warm:]) for _, Z in recordings]
    else:
        dynamics = Ys

    # Referenced signals (eqs. 1-4), or EMG envelopes; each recording starts its own filter state.
    shell = DecoderModel(
        config=config, channels=list(channels), selected=tuple(range(K)),
        pca=PCA(np.eye(K), np.ones(K), 1.0), scaler=scaler,
        system=StateSpaceMatrices(*(np.zeros((1, 1)),) * 7, singular_values=np.zeros(1), block_rows=config.block_rows),
    )
    envelope_scale = None
    if config.inputs == "emg":
        raw_env = [FeatureExtractor(shell).referenced(X)[warm:] for X, _ in recordings]
        envelope_scale = np.max(np.vstack(raw_env), axis=0)
        if np.any(envelope_scale <= 0):
            flat = [channels[i] for i in np.flatnonzero(envelope_scale <= 0)]
            raise ValueError(f"EMG channel(s) {', '.join(flat)} carry no activity in the training data")
        Ws = [E / envelope_scale for E in raw_env]
        selection = None
        selected = tuple(range(K))
    else:
        Ws = [FeatureExtractor(shell).referenced(X)[warm:] for X, _ in recordings]
        if len(Ws) < 2:
            raise ValueError(
                "EEG channel selection (Section II-A) needs at least two training recordings; give --train twice"
            )
        selection = select_channels(
            list(zip(Ws, Ys)), min_per_coordinate=config.min_per_coordinate, signed=config.signed_correlation
        )
        selected = selection.indices

    sel = np.asarray(selected, dtype=np.intp)
    variance = config.variance if config.variance is not None else (0.95 if config.inputs == "eeg" else 0.999)
    pca = fit_pca(np.vstack([W[:, sel] for W in Ws]), variance)
    U = np.vstack([W[:, sel] @ pca.basis for W in Ws])
    Y = np.vstack(Ys)
    cap = min(config.max_order, (config.block_rows - 1) * Y.shape[1])
    bounds = {} if config.order else {"max_order": cap, "min_order": min(config.min_order, cap)}
    ident = identify(U, np.vstack(dynamics), order=config.order, block_rows=config.block_rows, **bounds)
    B, D = ident.B, ident.D
    if config.focus == "simulation":
        from shared.sysid import simulation_input_matrices

        B, D = simulation_input_matrices(ident.A, ident.C, [W[:, sel] @ pca.basis for W in Ws], Ys)
    system = StateSpaceMatrices(
        A=ident.A, B=B, C=ident.C, D=D, Q=ident.Q, R=ident.R, S=ident.S,
        singular_values=np.asarray(ident.singular_values), block_rows=config.block_rows,
    )
    prov = dict(provenance or {})
    # No runaway models (issue 15): every candidate order scored on the recording it was not fitted on.
    Us = [W[:, sel] @ pca.basis for W in Ws]
    cv = None
    if len(Us) >= 2:
        candidates = [system.order] if config.order else list(range(min(config.min_order, cap), cap + 1))
        scores = cross_validate(Us, Ys, scaler, config, candidates, references=hands, dynamics=dynamics,
                                identify=identify)
        chosen = scores["orders"].get(str(system.order))
        if chosen is not None:
            cv = {"order": system.order, "cc": chosen["cc"], "rmse_m": chosen["rmse_m"], "lag_ms": chosen["lag_ms"],
                  "hand_cc": chosen["hand_cc"], "hand_rmse_m": chosen["hand_rmse_m"],
                  "candidates": scores["orders"], "recordings": scores["recordings"]}
    drift = drift_response(system, Us, Ys, acceptance.drift_band_hz if acceptance else 0.05)
    prov["cross_validation"] = cv
    prov["drift_response"] = drift
    if acceptance is not None:
        reason = acceptance.check(cv, drift, scaler)
        if reason is not None:
            raise ModelRefused(f"model refused: {reason}")
    prov["fit_seconds"] = time.perf_counter() - t0
    prov["training_samples"] = int(U.shape[0])
    return DecoderModel(
        config=replace(config), channels=list(channels), selected=tuple(int(i) for i in selected), pca=pca,
        scaler=scaler, system=system, envelope_scale=envelope_scale, selection=selection, provenance=prov,
    )


def _fit_auto_lead(recordings: list[tuple[np.ndarray, np.ndarray]], channels: list[str], config: PipelineConfig, *,
                   provenance: dict[str, Any] | None, acceptance: AcceptanceRule | None) -> DecoderModel:
    """``lead="auto"`` (issue 16): lead each axis's targets by the lag its model shows on held-out data.

    A model is identified with the configured targets unshifted; cross-validation measures, per axis,
    how late each calibration recording decoded by a model fitted on the other trails the hand (the
    zero-phase low-passed tracker).  The targets are then led by that lag (a negative lag, a decoded
    path that runs ahead of the hand, delays them) and the model identified again, ``AUTO_LEAD_PASSES``
    times in all, each pass adding the residual lag it measures.  One recording (no cross-validation):
    no lead.  The model's config keeps ``lead="auto"`` with the leads it settled on in ``lead_ms``.
    """
    leads = np.zeros(3)
    passes = []
    model = None
    memo = IdentificationMemo()
    for k in range(AUTO_LEAD_PASSES + 1):
        last = k == AUTO_LEAD_PASSES
        fixed = replace(config, lead="fixed", lead_ms=tuple(float(v) for v in leads))
        model = fit_model(recordings, channels, fixed, provenance=provenance, acceptance=acceptance if last else None,
                          identify=memo)
        cv = model.provenance.get("cross_validation")
        lag = np.asarray(cv["lag_ms"], dtype=np.float64) if cv and "lag_ms" in cv else None
        passes.append({"lead_ms": leads.tolist(), "held_out_lag_ms": None if lag is None else lag.tolist()})
        if lag is None:
            break
        if not last:
            leads = np.clip(leads + lag, -AUTO_LEAD_LIMIT_MS, AUTO_LEAD_LIMIT_MS)
    assert model is not None
    model.provenance["lead"] = {"rule": "auto", "passes": passes,
                                "identifications": {"run": memo.runs, "reused": memo.reused}}
    return replace(model, config=replace(model.config, lead="auto"))


class IdentificationMemo:
    """:func:`shared.sysid.n4sid`, each result kept under a digest of its inputs and settings.

    The lead moves only the targets that B and D are fitted to: N4SID's A and C come from the
    features and the causal targets (:func:`fit_model`), so the passes of ``lead="auto"`` hand N4SID
    the same arrays again unless the lead changed the channel selection or the positions' scaling.
    Those calls return the kept result (the same object: callers must not modify it); any other
    input is identified afresh.  ``runs`` and ``reused`` count the two.
    """

    def __init__(self) -> None:
        self._results: dict[tuple, Any] = {}
        self.runs = 0
        self.reused = 0

    @staticmethod
    def _digest(a: np.ndarray) -> tuple:
        import hashlib

        arr = np.ascontiguousarray(a, dtype=np.float64)
        return arr.shape, hashlib.blake2b(arr.tobytes(), digest_size=16).hexdigest()

    def __call__(self, u: np.ndarray, y: np.ndarray, **settings: Any) -> Any:
        from shared.sysid import n4sid

        key = (self._digest(u), self._digest(y), tuple(sorted(settings.items())))
        if key in self._results:
            self.reused += 1
            return self._results[key]
        result = n4sid(u, y, **settings)
        self.runs += 1
        self._results[key] = result
        return result


#: Identifications after the first in ``lead="auto"`` (each adds the residual held-out lag).
AUTO_LEAD_PASSES = 1
#: The largest lead or delay ``lead="auto"`` applies, in ms (the lag search spans -300..600 ms).
AUTO_LEAD_LIMIT_MS = 300.0

