"""The synthetic subject: EEG (32 channels + Status), EMG (five muscles) and tracker streams.

Three levels of randomness, each from its own seeded stream (:mod:`shared.synthetic._random`):

* **subject** (``subject`` name): anatomy that never changes -- head size and eye placement, EOG
  strength, the brain generators of the background EEG and alpha, alpha frequency, arm lengths
  and masses, EMG amplitude at maximal contraction.
* **session** (``subject`` and ``month``): what changes each time the subject comes back and the
  cap and EMG electrodes are put on again -- cap placement on the head, electrode gains and DC
  offsets, the day's corneo-retinal potential, line-noise pick-up, EMG electrode gains and
  crosstalk.  Two recordings of one session (different seeds, same month) share all of it, like
  the paper's training and testing trials of one day.
* **recording** (``seed``, ``experiment``, ``subject``): the motions and every noise realisation.
  The same seed at another month replays the same motions and noise, so the difference between
  months isolates the session change.

Constants and where they come from are documented where they are defined (this module, and
:mod:`~shared.synthetic.eyes`, :mod:`~shared.synthetic.arm`, :mod:`~shared.synthetic.motion`,
:mod:`~shared.synthetic.forward`, :mod:`~shared.synthetic.montage`).  Values marked *assumed*
are plausible orders of magnitude chosen for this model, not measurements from a reference.

Electrode drift has two parts, both under the electrode (before its gain) and independent per
electrode: an Ornstein-Uhlenbeck wander that stays within tens of microvolts (:data:`DRIFT_SD_UV`,
:data:`DRIFT_TAU_S`), and a random walk of :data:`ELECTRODE_WALK_UV_PER_SQRT_S` that does not come
back (``SubjectConfig.electrode_walk_uv_per_sqrt_s``, 0 turns it off), from its own random stream so
that turning it on or off changes no other number.

Real EEG as background (issue 16): ``SubjectConfig.real_background`` replaces the background (the
1/f generators and alpha) on the 14 channels of spkit's EEG sample by that real recording, looped,
resampled and scaled to the synthetic background's variance on each channel
(:mod:`~shared.synthetic.real_background`); its start offset comes from its own random stream, so
every other number stays the same, and off (the default) nothing changes.

Drift checks (issue 15): ``SubjectConfig.drift_checks`` (:class:`shared.anchors.DriftCheck`) make
the subject fixate known points (:meth:`~shared.synthetic.motion.MotionProfile.insert_fixation`: the
hand, the moved object or the intention and the eyes go there and dwell), in every experiment;
:meth:`SyntheticSubject.fixate` adds one later, for times no stream has generated yet.

Everything is generated in chunks that equal one batch (``read(n1)`` then ``read(n2)`` is
``read(n1 + n2)``), so the same streams serve a real-time source and a file writer.  No I/O here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from shared.anchors import DriftCheck
from shared.io.edf import BIOSEMI_32
from shared.synthetic import _random
from shared.synthetic.arm import ELECTROMECHANICAL_DELAY_S, EMG_MUSCLES, ArmModel, arm_model
from shared.synthetic import eyes as _eyes
from shared.synthetic.eyes import (
    GAZE_ERROR_DEG,
    GAZE_ERROR_TAU_S,
    HEAD_LAG_S,
    HEAD_PITCH_GAIN,
    HEAD_YAW_GAIN,
    PURSUIT_LAG_EXTERNAL_S,
    PURSUIT_LAG_SELF_S,
    VERGENCE_ERROR_DEG,
    VERGENCE_LAG_S,
    HeadGeometry,
    eye_angles,
    eye_lead_fields,
    gaze_vectors,
    head_geometry,
    target_in_head,
)
from shared.synthetic.forward import sphere_lead_field
from shared.synthetic.montage import HEAD_RADIUS_M, cap_rotation, electrode_positions
from shared.synthetic.motion import Experiment, MotionProfile
from shared.synthetic.noise import (
    ColouredNoise,
    FirstOrderLag,
    PulseTrain,
    RandomWalk,
    SlowRandomWalk,
    bandpass_sos,
    power_law_sos,
    resonator_sos,
    sos_noise_gain,
)

__all__ = [
    "SubjectConfig",
    "Anatomy",
    "Session",
    "SyntheticSubject",
    "SyntheticRecording",
    "EEGStream",
    "EMGStream",
    "TrackerStream",
    "anatomy_for",
    "session_for",
    "STATUS_CMS_IN_RANGE",
    "ELECTRODE_WALK_UV_PER_SQRT_S",
    "EEG_LABELS",
    "EMG_LABELS",
]

EEG_LABELS: tuple[str, ...] = BIOSEMI_32
EMG_LABELS: tuple[str, ...] = EMG_MUSCLES

#: Biosemi Status bit 20: "CMS within range" (set while the electrodes are connected).
STATUS_CMS_IN_RANGE = 1 << 20
_TRIGGER_PULSE_S = 0.01  # a trigger code is held for 10 ms
_PIECE = 8192  # samples generated per internal step (see EEGStream.read)
_ACTIVATION_GRID_S = 0.005  # muscle activations are evaluated on this grid (see EMGStream)

# ---- EEG constants ---------------------------------------------------------------------------
#: Aperiodic ("1/f") background: power falls as 1/f^beta with beta = 1.5, inside the range of
#: roughly 1-2 commonly reported for scalp EEG's aperiodic exponent; flat below 0.05 Hz.
BACKGROUND_BETA = 1.5
BACKGROUND_F_LOW_HZ = 0.05
#: Background PSD at 1 Hz at the median electrode, uV^2/Hz (assumed, the order of resting scalp
#: EEG spectra near 1 Hz, a few to a few tens of uV^2/Hz).
BACKGROUND_PSD_1HZ = 10.0
#: Number of independent brain generators of the background; 16 deep dipoles (3-6 cm from the
#: centre, which mimics the skull's spatial blurring in a homogeneous sphere) give broad,
#: realistic spatial correlations.
BACKGROUND_SOURCES = 16
#: Occipital alpha: individual alpha frequency 10 +- 0.8 Hz (Klimesch 1999, Brain Res Rev 29:169),
#: 2 Hz wide, RMS 8 uV at O1/O2 with the eyes open and busy (assumed; alpha is attenuated by
#: visual attention).
ALPHA_RMS_UV = 8.0
ALPHA_BANDWIDTH_HZ = 2.0
#: Amplifier and electrode noise density, uV/sqrt(Hz): 0.07 gives ~0.7 uV RMS over 0.1-100 Hz,
#: the order of the ActiveTwo's specified input noise (assumed).
AMPLIFIER_NOISE_UV_PER_RTHZ = 0.07
#: Raw electrode offsets against CMS: Gaussian, s.d. 15 mV, clipped to +-45 mV ("tens of mV", the
#: range ActiveTwo users see; Biosemi's own guidance keeps offsets within +-40-50 mV).
OFFSET_SD_UV = 15_000.0
OFFSET_LIMIT_UV = 45_000.0
#: Electrode drift: Ornstein-Uhlenbeck, s.d. 15 uV, correlation time 300 s (tens of uV per minute,
#: assumed for gelled Ag/AgCl electrodes in DC recordings), independent per electrode; plus a
#: common CMS/DRL drift of 500 uV (removed by the common average reference, except for the small
#: gain mismatches).
DRIFT_SD_UV = 15.0
DRIFT_TAU_S = 300.0
COMMON_DRIFT_SD_UV = 500.0
#: Electrode random walk, uV per sqrt(second), independent per electrode, from 0 at the first sample
#: (assumed: s.d. 5 uV x 60 = 300 uV of wander after an hour, the wander the Ornstein-Uhlenbeck drift
#: above never reaches).  Issue 15 measured with 25 uV/sqrt(s) (1.5 mV an hour, a pessimistic
#: figure for DC-coupled gel electrodes); on this subject, whose referenced EEG has an s.d. of 20-50 uV
#: on the channels the decoder selects, that is as large as the eye signals, so two 60 s calibrations
#: are refused and two of 240 s pass (README, "Decoding over a whole session").  ``--electrode-walk 25``
#: has it.
ELECTRODE_WALK_UV_PER_SQRT_S = 5.0
#: Electrode gain mismatch, s.d. 1.5 % (assumed: contact impedance against the active electrode's
#: input impedance, and cable/ADC tolerances), redrawn every session.
GAIN_SD = 0.015
#: Cap placement error between sessions: rotations of the cap on the head with s.d. 2.5 deg
#: forward/backward (4 mm of scalp), 1.5 deg sideways and 2 deg twist (assumed, re-placement
#: errors of a few millimetres when the cap is aligned on nasion, inion and preauricular points).
CAP_PITCH_SD_DEG = 2.5
CAP_ROLL_SD_DEG = 1.5
CAP_YAW_SD_DEG = 2.0
#: Day-to-day corneo-retinal potential, s.d. 5 % (assumed: the standing potential depends on the
#: retina's light adaptation; the lab's lighting is the same, the subject's day is not).
CRP_SESSION_SD = 0.05
#: Blinks: 12 per minute (a refractory 1 s plus an exponential of mean 4 s; spontaneous blink rates
#: are ~15-20/min at rest and lower during visual tracking, Bentivoglio et al. 1997, Mov Disord
#: 12:1028), peak 150 uV at Fp1/Fp2 (log-normal s.d. 0.25), rise in 100 ms, gone in ~400 ms.
BLINK_MIN_INTERVAL_S = 1.0
BLINK_MEAN_EXTRA_S = 4.0
BLINK_PEAK_UV = 150.0
BLINK_AMPLITUDE_SD = 0.25
BLINK_PEAK_S = 0.1
#: Head-movement artefact: each electrode couples to the head's angular velocity with s.d.
#: 15 uV per rad/s (assumed; cable sway and skin stretch under the electrodes give slow potentials
#: of this order during moderate head turns).
HEAD_ARTEFACT_UV_PER_RAD_S = 15.0
#: Mains pick-up: a common-mode 30 uV (suppressed by CMS/DRL and CAR) plus differential
#: |N(0, 1.5)| uV per electrode, third harmonic at 30 % (assumed; a few uV of differential line
#: noise is typical with active electrodes).
LINE_COMMON_UV = 30.0
LINE_DIFF_SD_UV = 1.5
LINE_THIRD_HARMONIC = 0.3

# ---- EMG constants ---------------------------------------------------------------------------
#: Surface-EMG carrier: noise band-passed 20-250 Hz, where surface EMG holds most of its power
#: (the Bagnoli amplifier's band is 20-450 Hz).
EMG_BAND_HZ = (20.0, 250.0)
#: RMS at maximal voluntary contraction, uV: deltoid heads 400, pectoralis 300, biceps 600
#: (assumed, inside the 0.1-2 mV of surface EMG at MVC), times a subject factor (log-normal 0.2).
EMG_MVC_UV = np.array([400.0, 400.0, 400.0, 300.0, 600.0])
#: Activation fluctuation: multiplicative slow noise per muscle, s.d. 25 %, correlation 0.3 s, and a
#: common co-contraction level wandering by 3 % MVC over seconds (assumed: the surface-EMG amplitude
#: of a repeated movement varies by tens of percent with recruitment and with how stiffly the arm
#: is held).
EMG_ACTIVATION_SD = 0.25
EMG_COCONTRACTION_SD = 0.03
EMG_COCONTRACTION_TAU_S = 2.0
#: Crosstalk between neighbouring muscles (channel <- muscle), nominal: deltoid heads 15 % to their
#: neighbours, anterior deltoid and pectoralis 10 %, the rest 2-5 % (surface-EMG crosstalk of
#: 5-20 % between adjacent muscles, De Luca 1997, J Appl Biomech 13:135).
EMG_CROSSTALK = np.array([
    [1.00, 0.05, 0.15, 0.10, 0.05],
    [0.05, 1.00, 0.15, 0.02, 0.02],
    [0.15, 0.15, 1.00, 0.03, 0.03],
    [0.10, 0.02, 0.03, 1.00, 0.02],
    [0.05, 0.02, 0.03, 0.02, 1.00],
])
#: Re-placing the EMG electrodes: a channel's gain changes log-normally with s.d. 0.35 (non-
#: normalised surface-EMG amplitude varies between days by tens of percent with electrode position
#: relative to the innervation zone and skin preparation; assumed value) and each crosstalk term by
#: a factor 0.3-2.5.
EMG_SESSION_GAIN_SD = 0.35
EMG_SESSION_CROSSTALK = (0.3, 2.5)
#: Neighbours an electrode can slide towards when re-placed (deltoid heads side by side, anterior
#: deltoid next to the clavicular pectoralis): each session adds up to 40 % of the neighbour
#: (assumed; a 1-2 cm shift over adjacent heads of one muscle moves the pick-up that far).
EMG_NEIGHBOURS = ((0, 2), (2, 0), (1, 2), (2, 1), (0, 3), (3, 0))
EMG_NEIGHBOUR_SLIP = 0.4
#: Amplifier noise 1.5 uV RMS (assumed, the Bagnoli's order), mains 2 uV.
EMG_NOISE_UV = 1.5
EMG_LINE_UV = 2.0
#: ECG on the chest: heartbeats at 70 +- 5 /min (RR 0.857 s +- 0.04), a biphasic QRS after the
#: 20 Hz high-pass of peak 40 uV on the pectoralis channel and 10 uV on the anterior deltoid
#: (assumed; ECG contamination is a known problem of trunk EMG).
ECG_RR_S = 0.857
ECG_RR_SD_S = 0.04
ECG_COUPLING_UV = np.array([10.0, 0.0, 0.0, 40.0, 0.0])

# ---- tracker ---------------------------------------------------------------------------------
#: Polhemus Liberty: 240 Hz, static accuracy 0.76 mm RMS (the manufacturer's 0.03 in); modelled as
#: white noise of 0.5 mm per axis.
TRACKER_NOISE_M = 0.0005


@dataclass(frozen=True)
class SubjectConfig:
    """What a synthetic recording is.

    Parameters
    ----------
    seed : int
        The recording's realisation (motions and noise).
    experiment : str
        ``"I"``, ``"I*"``, ``"II"`` or ``"III"`` (the paper's Section III).
    month : float
        When the session takes place, in months from the first; any change re-places the cap.
    subject : str
        The subject's name: its anatomy.
    eeg_rate, emg_rate, tracker_rate : float
        Sampling rates in Hz: Biosemi 2048 (or 4096 ... 16384), or 500 directly; EMG 1000 or
        2048; tracker 240 (Polhemus Liberty).
    line_hz : float
        Mains frequency, 50 (the paper's lab, in Europe) or 60.
    electrode_walk_uv_per_sqrt_s : float
        The electrodes' random-walk drift, uV per sqrt(second) (default
        :data:`ELECTRODE_WALK_UV_PER_SQRT_S`); 0 turns it off.
    drift_checks : tuple of shared.anchors.DriftCheck
        Known points the subject fixates (in time order, each starting after the previous dwell);
        applied when the subject is constructed, so every stream and ``record()`` include them.
    real_background : bool
        Real human EEG (spkit's 14-channel sample) instead of the synthetic background on the
        channels it covers (:mod:`~shared.synthetic.real_background`); needs the spkit package.
    """

    seed: int = 0
    experiment: str = "I"
    month: float = 0.0
    subject: str = "S1"
    eeg_rate: float = 2048.0
    emg_rate: float = 1000.0
    tracker_rate: float = 240.0
    line_hz: float = 50.0
    electrode_walk_uv_per_sqrt_s: float = ELECTRODE_WALK_UV_PER_SQRT_S
    drift_checks: tuple[DriftCheck, ...] = ()
    real_background: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.real_background, bool):
            raise ValueError(f"real_background must be True or False; got {self.real_background!r}")
        object.__setattr__(self, "experiment", Experiment.parse(self.experiment).value)
        walk = self.electrode_walk_uv_per_sqrt_s
        if isinstance(walk, bool) or not isinstance(walk, (int, float)) or not (math.isfinite(walk) and walk >= 0):
            raise ValueError(f"electrode_walk_uv_per_sqrt_s must be a non-negative number of uV per sqrt(s) "
                             f"(0 turns the walk off); got {walk!r}")
        object.__setattr__(self, "drift_checks", tuple(self.drift_checks))
        previous_end = -math.inf
        for k, c in enumerate(self.drift_checks):
            if not isinstance(c, DriftCheck):
                raise ValueError(f"drift_checks[{k}] must be a shared.anchors.DriftCheck; got {type(c).__name__}")
            times = (c.move_from_s, c.dwell_from_s, c.dwell_to_s, c.anchor_from_s)
            if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in times):
                raise ValueError(f"drift_checks[{k}] times must be finite seconds; got {times}")
            ordered = 0.0 <= c.move_from_s < c.dwell_from_s <= c.anchor_from_s <= c.dwell_to_s
            if not (ordered and c.dwell_from_s < c.dwell_to_s):
                raise ValueError(f"drift_checks[{k}] times must satisfy 0 <= move_from_s < dwell_from_s <= anchor_from_s "
                                 f"<= dwell_to_s (dwell_from_s < dwell_to_s); got move {c.move_from_s} s, dwell "
                                 f"{c.dwell_from_s}-{c.dwell_to_s} s, anchors from {c.anchor_from_s} s")
            if c.move_from_s < previous_end:
                raise ValueError(f"drift_checks[{k}] moves from {c.move_from_s} s, before drift_checks[{k - 1}]'s dwell "
                                 f"ends at {previous_end} s; drift checks must be in time order and not overlap")
            try:
                point = np.asarray(c.point, dtype=np.float64)
            except (TypeError, ValueError):
                point = np.empty(0)
            if point.shape != (3,) or not np.all(np.isfinite(point)):
                raise ValueError(f"drift_checks[{k}] point must be 3 finite coordinates in metres; got {c.point!r}")
            previous_end = c.dwell_to_s
        for name in ("eeg_rate", "emg_rate", "tracker_rate"):
            rate = float(getattr(self, name))
            if not np.isfinite(rate) or rate <= 0:
                raise ValueError(f"{name} must be a positive rate in Hz; got {rate}")
        if float(self.eeg_rate) < 500.0:
            raise ValueError(f"eeg_rate must be at least 500 Hz (the paper's processing rate); got {self.eeg_rate}")
        if float(self.emg_rate) < 500.0:
            raise ValueError(f"emg_rate must be at least 500 Hz; got {self.emg_rate}")
        if self.line_hz not in (50.0, 60.0, 50, 60):
            raise ValueError(f"line_hz must be 50 or 60; got {self.line_hz}")
        if 3 * self.line_hz >= self.eeg_rate / 2:
            raise ValueError(f"eeg_rate {self.eeg_rate} Hz is too low for the line noise's third harmonic")
        if not np.isfinite(self.month):
            raise ValueError(f"month must be a finite number; got {self.month}")

    @property
    def exp(self) -> Experiment:
        return Experiment.parse(self.experiment)


@dataclass(frozen=True)
class Anatomy:
    """Subject-level constants (see :func:`anatomy_for`)."""

    geometry: HeadGeometry
    arm: ArmModel
    background_dipoles: np.ndarray  # (S, 3) head frame, m
    background_orientations: np.ndarray  # (S, 3) unit
    alpha_dipoles: np.ndarray  # (2, 3)
    alpha_orientations: np.ndarray  # (2, 3)
    alpha_hz: float
    emg_mvc_uv: np.ndarray  # (5,)


def anatomy_for(subject: str) -> Anatomy:
    """The anatomy of the subject called ``subject`` (deterministic)."""
    rng = _random.stream(_random.text_entropy("subject", subject), "anatomy")
    ipd = float(np.clip(rng.normal(0.063, 0.0035), 0.054, 0.072))
    eog = float(np.clip(rng.normal(16.0, 3.0), 8.0, 24.0))
    radius = HEAD_RADIUS_M * float(np.clip(rng.normal(1.0, 0.03), 0.92, 1.08))
    geometry = head_geometry(radius, ipd, eog)
    height = float(np.clip(rng.normal(1.75, 0.07), 1.6, 1.9))
    mass = float(np.clip(rng.normal(75.0, 9.0), 55.0, 100.0))
    # background generators: 3-6 cm from the centre, above the eyes' level, near-radial orientation
    n = BACKGROUND_SOURCES
    d = rng.standard_normal((n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.2
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos = d * rng.uniform(0.03, 0.06, (n, 1)) * (radius / HEAD_RADIUS_M)
    ori = d + 0.7 * rng.standard_normal((n, 3))
    ori /= np.linalg.norm(ori, axis=1, keepdims=True)
    # alpha: left and right occipital generators, pointing mostly backwards and up
    a_pos = np.array([[-0.05, 0.02, 0.01], [-0.05, -0.02, 0.01]]) * (radius / HEAD_RADIUS_M)
    a_ori = np.array([[-1.0, 0.1, 0.5], [-1.0, -0.1, 0.5]]) + 0.2 * rng.standard_normal((2, 3))
    a_ori /= np.linalg.norm(a_ori, axis=1, keepdims=True)
    return Anatomy(
        geometry=geometry,
        arm=arm_model(height, mass),
        background_dipoles=pos,
        background_orientations=ori,
        alpha_dipoles=a_pos,
        alpha_orientations=a_ori,
        alpha_hz=float(np.clip(rng.normal(10.0, 0.8), 8.0, 12.5)),
        emg_mvc_uv=EMG_MVC_UV * np.exp(rng.normal(0.0, 0.2, 5)),
    )


@dataclass(frozen=True)
class Session:
    """Session-level state: one application of the cap and the EMG electrodes (see :func:`session_for`)."""

    cap_angles_deg: np.ndarray  # pitch, roll, yaw
    electrodes: np.ndarray  # (32, 3) head frame
    eeg_gains: np.ndarray  # (32,)
    eeg_offsets_uv: np.ndarray  # (32,)
    crp_factor: float
    line_phase: float
    line_diff_uv: np.ndarray  # (32,)
    head_artefact: np.ndarray  # (2, 32) uV per rad/s of yaw, pitch
    emg_gains: np.ndarray  # (5,)
    emg_crosstalk: np.ndarray  # (5, 5)


def _session_entropy(subject: str, month: float) -> int:
    return _random.text_entropy("session", subject, float(month))


def session_for(subject: str, month: float, anatomy: Anatomy | None = None) -> Session:
    """The session of ``subject`` at ``month`` (deterministic in both)."""
    anatomy = anatomy_for(subject) if anatomy is None else anatomy
    rng = _random.stream(_session_entropy(subject, month), "session")
    angles = rng.normal(0.0, [CAP_PITCH_SD_DEG, CAP_ROLL_SD_DEG, CAP_YAW_SD_DEG])
    rot = cap_rotation(*np.radians(angles))
    electrodes = electrode_positions(EEG_LABELS, anatomy.geometry.radius, rot)
    k = len(EEG_LABELS)
    gains = 1.0 + GAIN_SD * rng.standard_normal(k)
    offsets = np.clip(rng.normal(0.0, OFFSET_SD_UV, k), -OFFSET_LIMIT_UV, OFFSET_LIMIT_UV)
    crp = float(np.exp(rng.normal(0.0, CRP_SESSION_SD)))
    line_phase = float(rng.uniform(0, 2 * np.pi))
    line_diff = np.abs(rng.normal(0.0, LINE_DIFF_SD_UV, k))
    art = rng.normal(0.0, HEAD_ARTEFACT_UV_PER_RAD_S, (2, k))
    emg_gains = np.exp(rng.normal(0.0, EMG_SESSION_GAIN_SD, 5))
    factors = rng.uniform(*EMG_SESSION_CROSSTALK, (5, 5))
    np.fill_diagonal(factors, 1.0)
    slip = np.zeros((5, 5))
    for c, m in EMG_NEIGHBOURS:
        slip[c, m] = rng.uniform(0.0, EMG_NEIGHBOUR_SLIP)
    return Session(
        cap_angles_deg=angles,
        electrodes=electrodes,
        eeg_gains=gains,
        eeg_offsets_uv=offsets,
        crp_factor=crp,
        line_phase=line_phase,
        line_diff_uv=line_diff,
        head_artefact=art,
        emg_gains=emg_gains,
        emg_crosstalk=EMG_CROSSTALK * factors + slip,
    )


@dataclass
class SyntheticRecording:
    """One batch-generated recording (arrays only; writing files is the caller's business).

    ``eeg`` (N, 32) uV and ``status`` (N,) at ``config.eeg_rate``; ``emg`` (M, 5) uV at
    ``config.emg_rate`` or None (II, III); ``tracker_t`` / ``tracker_xyz`` at 240 Hz (the hand in
    I/I*, the object in II) or None (III); ``intended_t`` / ``intended_xyz`` for III only: where
    the subject wanted the robot to go, not a measurement.
    """

    config: SubjectConfig
    eeg: np.ndarray
    status: np.ndarray
    emg: np.ndarray | None
    tracker_t: np.ndarray | None
    tracker_xyz: np.ndarray | None
    intended_t: np.ndarray | None = None
    intended_xyz: np.ndarray | None = None
    eeg_labels: tuple[str, ...] = EEG_LABELS
    emg_labels: tuple[str, ...] = EMG_LABELS


class SyntheticSubject:
    """A subject recorded in one experiment of one session (see the module docstring).

    Examples
    --------
    >>> s = SyntheticSubject(SubjectConfig(seed=1, experiment="I"))
    >>> rec = s.record(10.0)           # batch
    >>> eeg = s.eeg_stream()           # or stream: eeg.read(n) ... equals the batch

    Attributes
    ----------
    drift_checks : list of shared.anchors.DriftCheck
        The fixations applied so far (the configuration's, then those of :meth:`fixate`).
    """

    def __init__(self, config: SubjectConfig | None = None, **kwargs) -> None:
        if config is None:
            config = SubjectConfig(**kwargs)
        elif kwargs:
            raise TypeError(f"pass either a SubjectConfig or keyword arguments, not both ({', '.join(kwargs)})")
        self.config = config
        self.experiment = config.exp
        self.anatomy = anatomy_for(config.subject)
        self.session = session_for(config.subject, config.month, self.anatomy)
        self._rec_entropy = (_random.text_entropy("recording", config.subject, self.experiment.value), int(config.seed) & (2**63 - 1))
        self.profile = MotionProfile(self.experiment, self.rng("motion"))
        self._generated_until = 0.0  # see generated_until_s; raised by every stream as it generates
        self.drift_checks: list[DriftCheck] = []
        for check in config.drift_checks:
            self.fixate(check)

    @property
    def generated_until_s(self) -> float:
        """The latest time (seconds) that any stream of this subject has generated samples for.

        Every stream made by :meth:`eeg_stream`, :meth:`emg_stream` or :meth:`tracker_stream` raises
        it as it generates (streams read ahead of what they deliver; EMG leads the motion by the
        electromechanical delay, so it counts that far); it stays when a stream is dropped, since
        its samples are out.  0.0 before any stream has generated.  A fixation may not move
        earlier than this (:meth:`fixate`).
        """
        return self._generated_until

    def _note_generated(self, t: float) -> None:
        if t > self._generated_until:
            self._generated_until = float(t)
            self.profile.commit(self._generated_until)

    def fixate(self, check: DriftCheck) -> None:
        """Make the subject carry out a drift check: move to ``check.point`` from
        ``check.move_from_s``, fixate it from ``check.dwell_from_s`` to ``check.dwell_to_s``
        (:meth:`~shared.synthetic.motion.MotionProfile.insert_fixation`, in every experiment).

        Raises
        ------
        ValueError
            When ``check.move_from_s`` is earlier than :attr:`generated_until_s` (samples already
            generated would no longer match the motion), or the check's times or point are invalid,
            or it starts before the previous fixation's dwell ends.
        """
        if not isinstance(check, DriftCheck):
            raise TypeError(f"fixate needs a shared.anchors.DriftCheck; got {type(check).__name__}")
        until = self._generated_until
        if check.move_from_s < until:
            raise ValueError(f"drift check moving from {check.move_from_s:.4f} s (dwell {check.dwell_from_s:.4f}-"
                             f"{check.dwell_to_s:.4f} s) is in the past: this subject's streams have already generated "
                             f"up to {until:.4f} s; a fixation must move from then or later")
        if not (check.dwell_from_s <= check.anchor_from_s <= check.dwell_to_s):
            raise ValueError(f"drift check anchors from {check.anchor_from_s} s, outside its dwell "
                             f"{check.dwell_from_s}-{check.dwell_to_s} s")
        self.profile.insert_fixation(check.point, check.move_from_s, check.dwell_from_s, check.dwell_to_s)
        self.drift_checks.append(check)

    def rng(self, key: str) -> np.random.Generator:
        """The recording-level random stream named ``key``."""
        return _random.stream(self._rec_entropy, key)

    def eeg_stream(self) -> "EEGStream":
        """A fresh EEG stream from the recording's first sample."""
        return EEGStream(self)

    def emg_stream(self) -> "EMGStream":
        """A fresh EMG stream; Experiments II and III have none (the arm does not move)."""
        if not self.experiment.arm_moves:
            raise ValueError(f"Experiment {self.experiment.value} records no EMG: the subject's arm does not move")
        return EMGStream(self)

    def tracker_stream(self) -> "TrackerStream":
        """A fresh tracker stream; Experiment III has no ground truth to track."""
        if not self.experiment.has_ground_truth:
            raise ValueError("Experiment III has no tracker: nothing measures where the subject wants the robot to go")
        return TrackerStream(self)

    def intended_target(self, t: np.ndarray) -> np.ndarray:
        """Experiment III: the place (n, 3) the subject intends at times ``t`` (not a measurement)."""
        t = np.asarray(t, dtype=np.float64)
        if t.size:
            self.profile.extend_to(float(t.max()))
        return self.profile.target.evaluate(t)

    def record(self, seconds: float) -> SyntheticRecording:
        """Generate ``seconds`` of every stream in one batch."""
        if not seconds > 0:
            raise ValueError(f"seconds must be positive; got {seconds}")
        c = self.config
        n_eeg = int(round(seconds * c.eeg_rate))
        eeg = self.eeg_stream()
        data = eeg.read(n_eeg)
        status = eeg.status(0, n_eeg)
        emg = self.emg_stream().read(int(round(seconds * c.emg_rate))) if self.experiment.arm_moves else None
        n_trk = int(round(seconds * c.tracker_rate))
        t_trk = np.arange(n_trk) / c.tracker_rate
        if self.experiment.has_ground_truth:
            trk = self.tracker_stream().read(n_trk)
            return SyntheticRecording(c, data, status, emg, t_trk, trk)
        return SyntheticRecording(c, data, status, emg, None, None, t_trk, self.intended_target(t_trk))


def _lid_source_topography(geometry: HeadGeometry, electrodes: np.ndarray) -> np.ndarray:
    """Unnormalised topography (K,) of the lid/blink source: a vertical dipole before each cornea."""
    cornea = geometry.eye_centres + np.array([0.012, 0.0, 0.0])
    return sum(sphere_lead_field(electrodes, p, geometry.radius) @ np.array([0.0, 0.0, 1.0]) for p in cornea)


def _lid_uv_per_rad(geometry: HeadGeometry) -> float:
    """Lid potential at mean(Fp1, Fp2) per radian of elevation (see :mod:`shared.synthetic.eyes`).

    The vertical sensitivity at Fp1/Fp2 of the nominal cap, eyes plus lid, is calibrated to
    ``FP_VERTICAL_PROPAGATION`` x the canthus EOG per degree; the lid supplies what the eyes'
    dipoles do not (never a negative share).
    """
    el = electrode_positions(("Fp1", "Fp2"), geometry.radius)
    lead = eye_lead_fields(geometry, el)  # (2, 2, 3)
    d = np.radians(1.0)
    eye_part = float(np.mean(sum(lead[e] @ np.array([0.0, 0.0, d]) for e in range(2))))  # uV per degree
    target = _eyes.FP_VERTICAL_PROPAGATION * geometry.eog_uv_per_deg
    return max(target - eye_part, 0.0) / d


def _stationary_variance(noise: ColouredNoise, n: int) -> np.ndarray:
    """Variance of each source of ``noise`` in its stationary regime: scale^2 times the energy of its
    filter's impulse response over ``n`` samples (long enough for the slowest pole to die out)."""
    impulse = np.zeros(n)
    impulse[0] = 1.0
    energy = float(np.sum(signal.sosfilt(noise.sos, impulse) ** 2))
    return np.broadcast_to(noise.scale**2 * energy, (noise.n_sources,)).astype(np.float64)


def _blink_waveform(tau: np.ndarray) -> np.ndarray:
    u = tau / BLINK_PEAK_S
    return u * u * np.exp(2.0 * (1.0 - u))


def _qrs_waveform(tau: np.ndarray) -> np.ndarray:
    s = 0.008
    u = (tau - 0.03) / s
    return -u * np.exp(0.5 - 0.5 * u * u)


class _ReadAhead:
    """Serves ``read(n)`` from samples generated ahead, ``READ_AHEAD_S`` at a time.

    Generation is chunk-invariant, so reading ahead changes no number; it only makes many small
    reads (a real-time source's 2 ms blocks) cost about what one large read does.  ``position``
    counts samples delivered.
    """

    rate: float
    subject: "SyntheticSubject"
    READ_AHEAD_S = 0.1
    #: How far past its last generated sample a stream has used the motion (EMG leads it).
    motion_lead_s = 0.0

    def _init_read_ahead(self, n_channels: int) -> None:
        self.position = 0
        self._gen_pos = 0
        self._buf = np.empty((0, n_channels))

    @property
    def generated_until_s(self) -> float:
        """The latest motion time this stream's generated samples depend on (0.0 before any)."""
        return (self._gen_pos - 1) / self.rate + self.motion_lead_s if self._gen_pos else 0.0

    def read(self, n: int) -> np.ndarray:
        """The next ``n`` samples, shape (n, channels)."""
        n = int(n)
        if n < 0:
            raise ValueError(f"cannot read {n} samples")
        have = self._buf.shape[0]
        if have < n:
            new = self._generate(max(n - have, int(self.READ_AHEAD_S * self.rate)))
            self._buf = np.concatenate([self._buf, new]) if have else new
            self.subject._note_generated(self.generated_until_s)
        out, self._buf = self._buf[:n], self._buf[n:]
        self.position += n
        return out

    def _generate(self, n: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class EEGStream(_ReadAhead):
    """32-channel raw EEG in uV, as a Biosemi ActiveTwo would deliver it (offsets included)."""

    def __init__(self, subject: SyntheticSubject) -> None:
        self.subject = subject
        c = subject.config
        self.rate = float(c.eeg_rate)
        self.labels = EEG_LABELS
        self.units = ("uV",) * len(EEG_LABELS)
        self._init_read_ahead(len(EEG_LABELS))
        an, se = subject.anatomy, subject.session
        k = len(EEG_LABELS)
        el = se.electrodes
        radius = an.geometry.radius
        self._eyes = eye_lead_fields(an.geometry, el) * se.crp_factor  # (2, K, 3)
        # blinks: the lid sliding over the cornea, a vertical source in front of each eye, scaled
        # so that the mean of Fp1 and Fp2 peaks at 1
        topo = _lid_source_topography(an.geometry, el)
        fp = [EEG_LABELS.index("Fp1"), EEG_LABELS.index("Fp2")]
        lid_unit = topo / np.mean(topo[fp])
        self._blink_topo = lid_unit * BLINK_PEAK_UV
        self._lid_topo = lid_unit * _lid_uv_per_rad(an.geometry)
        # background: unit-moment lead fields, normalised so the median electrode has unit gain
        bg = np.stack([sphere_lead_field(el, p, radius) @ o
                       for p, o in zip(an.background_dipoles, an.background_orientations)])  # (S, K)
        bg /= np.median(np.sqrt((bg**2).sum(axis=0)))
        self._bg_lead = bg
        rate = self.rate
        sos_bg = power_law_sos(rate, BACKGROUND_BETA, BACKGROUND_F_LOW_HZ, min(150.0, 0.4 * rate))
        # unit gain at 1 Hz: output PSD at 1 Hz is 2 sigma^2 / rate for white input of variance sigma^2
        sigma_bg = np.sqrt(BACKGROUND_PSD_1HZ * rate / 2.0)
        self._bg = ColouredNoise(sos_bg, bg.shape[0], subject.rng("background"), scale=sigma_bg,
                                 warm_up=int(8 * rate))  # 2.5 time constants of the slowest pole
        al = np.stack([sphere_lead_field(el, p, radius) @ o
                       for p, o in zip(an.alpha_dipoles, an.alpha_orientations)])  # (2, K)
        occ = [EEG_LABELS.index("O1"), EEG_LABELS.index("O2")]
        sos_a = resonator_sos(rate, an.alpha_hz, ALPHA_BANDWIDTH_HZ)
        g_a = sos_noise_gain(sos_a, rate)
        al_rms = np.sqrt((al[:, occ] ** 2).sum(axis=0)).mean()
        self._alpha_lead = al / al_rms
        self._alpha = ColouredNoise(sos_a, 2, subject.rng("alpha"), scale=ALPHA_RMS_UV / g_a, warm_up=int(2 * rate))
        self._blinks = PulseTrain(_blink_waveform, 4.5 * BLINK_PEAK_S, rate, subject.rng("blinks"),
                                  BLINK_MIN_INTERVAL_S, BLINK_MEAN_EXTRA_S, BLINK_AMPLITUDE_SD)
        # drift lives under the electrode, before its gain: the gains scale the random walk's s.d.
        self._drift = SlowRandomWalk(k, DRIFT_SD_UV * se.eeg_gains, DRIFT_TAU_S, rate, subject.rng("drift"))
        self._common_drift = SlowRandomWalk(1, COMMON_DRIFT_SD_UV, DRIFT_TAU_S, rate, subject.rng("common-drift"))
        # the random walk too, from its own stream (turning it on or off changes no other number)
        walk = float(c.electrode_walk_uv_per_sqrt_s)
        self._walk = RandomWalk(k, walk * se.eeg_gains, rate, subject.rng("electrode-walk")) if walk > 0 else None
        self._gaze_err = SlowRandomWalk(3, np.radians([GAZE_ERROR_DEG, GAZE_ERROR_DEG, VERGENCE_ERROR_DEG]),
                                        GAZE_ERROR_TAU_S, rate, subject.rng("gaze-error"), knot_s=0.05)
        self._noise_rng = subject.rng("amplifier")
        self._noise_sd = AMPLIFIER_NOISE_UV_PER_RTHZ * np.sqrt(rate / 2.0)
        self._head = FirstOrderLag(2, HEAD_LAG_S, rate)
        self._verg = FirstOrderLag(1, VERGENCE_LAG_S, rate)
        exp = subject.experiment
        self._lag = {Experiment.I: PURSUIT_LAG_SELF_S, Experiment.I_STAR: PURSUIT_LAG_SELF_S,
                     Experiment.II: PURSUIT_LAG_EXTERNAL_S}.get(exp, 0.0)
        self._gains = se.eeg_gains
        self._offsets = se.eeg_offsets_uv
        self._line_w = 2.0 * np.pi * c.line_hz
        # Every source but drift, offsets and amplifier noise has a fixed topography, so the scalp
        # signal is one product S @ M of the source time courses S (n, r) with their topographies
        # M (r, K), electrode gains folded in: rows 0-5 the two eyes' gaze components, 6 blinks,
        # 7 the lid's following of vertical gaze, then background generators, alpha, head yaw/pitch
        # velocity, mains, common mode.
        rows = [self._eyes[0].T, self._eyes[1].T, self._blink_topo[None, :], self._lid_topo[None, :], self._bg_lead,
                self._alpha_lead, se.head_artefact, se.line_diff_uv[None, :], np.ones((1, k))]
        self._mix = np.vstack(rows) * self._gains[None, :]
        self._n_bg = self._bg_lead.shape[0]
        self.real_background = None
        if c.real_background:
            self._use_real_background(subject)

    def _use_real_background(self, subject: "SyntheticSubject") -> None:
        """Replace the background (1/f generators and alpha) on the sample's channels by the real one,
        scaled to the variance the synthetic background has there (both before the electrode gain)."""
        from shared.synthetic.real_background import RealBackground

        var_bg = _stationary_variance(self._bg, int(60 * self.rate))  # per generator
        var_alpha = _stationary_variance(self._alpha, int(10 * self.rate))
        variance = var_bg @ self._bg_lead**2 + var_alpha @ self._alpha_lead**2  # (K,)
        self.real_background = RealBackground(self.labels, self.rate, np.sqrt(variance), subject.rng("real-background"))
        rows = slice(8, 8 + self._n_bg + 2)  # the background generators and alpha (see the rows above)
        self._mix[rows, self.real_background.channels] = 0.0
        self._real_gains = self._gains[self.real_background.channels]

    def gaze(self, t: np.ndarray) -> np.ndarray:
        """Where the eyes are directed at times ``t`` (shoulder frame), before dynamics and errors."""
        profile = self.subject.profile
        profile.extend_to(float(t[-1]) + 1.0)
        return profile.gaze_path().evaluate(np.maximum(t - self._lag, 0.0))

    def _generate(self, n: int) -> np.ndarray:
        """The next ``n`` generated samples (n, 32), microvolts."""
        out = np.empty((n, len(EEG_LABELS)))
        # Work in pieces that stay in cache: the same numbers (every stage is chunk-invariant),
        # several times faster than one pass over a long array.
        for a in range(0, n, _PIECE):
            self._read_into(out[a:a + _PIECE])
        return out

    def _read_into(self, out: np.ndarray) -> None:
        n, k = out.shape
        idx = self._gen_pos + np.arange(n)
        self._gen_pos += n
        t = idx / self.rate
        geo = self.subject.anatomy.geometry
        target = self.gaze(t)
        # head: turns part of the way towards the target (yaw left positive, pitch down positive)
        v = target - geo.head_centre
        demand = np.column_stack([
            HEAD_YAW_GAIN * np.arctan2(v[:, 1], v[:, 0]),
            -HEAD_PITCH_GAIN * np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1])),
        ])
        head, head_vel = self._head.process(demand)
        th = target_in_head(target, geo.head_centre, head[:, 0], head[:, 1])
        az, el = eye_angles(th, geo.eye_centres)
        err = self._gaze_err.read(n)
        version = 0.5 * (az[:, 0] + az[:, 1]) + err[:, 0]
        verg, _ = self._verg.process((az[:, 1] - az[:, 0])[:, None])
        verg = verg[:, 0] + err[:, 2]
        az2 = np.column_stack([version - 0.5 * verg, version + 0.5 * verg])
        el2 = el + err[:, 1:2]
        g = gaze_vectors(az2, el2)
        S = np.empty((n, self._mix.shape[0]))
        S[:, 0:3] = g[:, 0, :]
        S[:, 3:6] = g[:, 1, :]
        S[:, 6] = self._blinks.read(n)
        S[:, 7] = 0.5 * (el2[:, 0] + el2[:, 1])
        j = 8 + self._n_bg
        S[:, 8:j] = self._bg.read(n)
        S[:, j:j + 2] = self._alpha.read(n)
        S[:, j + 2:j + 4] = head_vel
        phase = self._line_w * t + self.subject.session.line_phase
        line1 = np.sin(phase)
        S[:, j + 4] = line1 + LINE_THIRD_HARMONIC * np.sin(3.0 * phase + 0.5)
        S[:, j + 5] = self._common_drift.read(n)[:, 0] + LINE_COMMON_UV * line1
        X = np.matmul(S, self._mix, out=out)
        if self.real_background is not None:
            X[:, self.real_background.channels] += self.real_background.read(n) * self._real_gains
        X += self._drift.read(n)
        if self._walk is not None:
            X += self._walk.read(n)
        X += self._offsets
        X += self._noise_rng.standard_normal((n, k), dtype=np.float32) * np.float32(self._noise_sd)

    def status(self, first: int, n: int) -> np.ndarray:
        """Biosemi Status words (n,) for samples ``first`` .. ``first + n - 1``: CMS-in-range bit
        plus trigger codes (:data:`~shared.synthetic.motion.TRIGGER_START` ...) held for 10 ms."""
        out = np.full(int(n), STATUS_CMS_IN_RANGE, dtype=np.int64)
        if n <= 0:
            return out
        profile = self.subject.profile
        profile.extend_to((first + n) / self.rate)
        width = max(1, int(round(_TRIGGER_PULSE_S * self.rate)))
        lo_t = (first - width) / self.rate
        for te, code in profile.events_between(lo_t - 1.0 / self.rate, (first + n) / self.rate + 1.0 / self.rate):
            i0 = int(round(te * self.rate))
            lo, hi = max(i0, first), min(i0 + width, first + n)
            if hi > lo:
                out[lo - first:hi - first] |= code
        return out


class EMGStream(_ReadAhead):
    """Five surface-EMG channels in uV (the paper's muscles, :data:`EMG_LABELS`)."""

    #: EMG leads the motion by the electromechanical delay, on a 5 ms activation grid.
    motion_lead_s = ELECTROMECHANICAL_DELAY_S + _ACTIVATION_GRID_S

    def __init__(self, subject: SyntheticSubject) -> None:
        self.subject = subject
        c = subject.config
        self.rate = float(c.emg_rate)
        self.labels = EMG_LABELS
        self.units = ("uV",) * len(EMG_LABELS)
        self._init_read_ahead(len(EMG_LABELS))
        sos = bandpass_sos(self.rate, *EMG_BAND_HZ)
        self._carrier = ColouredNoise(sos, 5, subject.rng("emg-carrier"), scale=1.0 / sos_noise_gain(sos, self.rate),
                                      warm_up=int(0.5 * self.rate))
        self._act_noise = SlowRandomWalk(5, EMG_ACTIVATION_SD, 0.3, self.rate, subject.rng("emg-activation"), knot_s=0.05)
        self._cocontraction = SlowRandomWalk(1, EMG_COCONTRACTION_SD, EMG_COCONTRACTION_TAU_S, self.rate,
                                             subject.rng("emg-cocontraction"), knot_s=0.1)
        self._heart = PulseTrain(_qrs_waveform, 0.06, self.rate, subject.rng("ecg"), 0.3, ECG_RR_S, 0.1, ECG_RR_SD_S)
        self._noise_rng = subject.rng("emg-noise")
        se = subject.session
        self._mix = (se.emg_crosstalk * se.emg_gains[:, None]).T  # applied as s @ mix: channel c = g_c sum_m X_cm s_m
        self._mvc = subject.anatomy.emg_mvc_uv
        self._line_w = 2.0 * np.pi * c.line_hz

    def _generate(self, n: int) -> np.ndarray:
        """The next ``n`` generated samples (n, 5), microvolts."""
        if n == 0:
            return np.empty((0, 5))
        idx = self._gen_pos + np.arange(n)
        self._gen_pos += n
        t = idx / self.rate
        act = self._activations(t + ELECTROMECHANICAL_DELAY_S)  # EMG leads the motion it causes
        act *= np.maximum(1.0 + self._act_noise.read(n), 0.0)
        act += np.abs(self._cocontraction.read(n))
        s = act * self._mvc * self._carrier.read(n)
        X = s @ self._mix
        X += np.outer(self._heart.read(n), ECG_COUPLING_UV)
        X += EMG_LINE_UV * np.sin(self._line_w * t + self.subject.session.line_phase)[:, None]
        X += self._noise_rng.standard_normal((n, 5)) * EMG_NOISE_UV
        return X


    def _activations(self, te: np.ndarray) -> np.ndarray:
        """Muscle activations at times ``te``, computed on a fixed 5 ms grid and interpolated.

        Activations follow the kinematics, whose band is a few hertz, so a 200 Hz grid loses
        nothing; the grid is anchored at t = 0, so chunks see the same grid values as one batch.
        """
        g = te / _ACTIVATION_GRID_S
        j = np.floor(g).astype(np.int64)
        grid = np.arange(j[0], j[-1] + 2) * _ACTIVATION_GRID_S
        profile = self.subject.profile
        profile.extend_to(float(grid[-1]))
        p, _, acc = profile.target.evaluate(grid, derivatives=True)
        a = self.subject.anatomy.arm.activations(p, acc)
        w = (g - j)[:, None]
        jj = j - j[0]
        return a[jj] * (1.0 - w) + a[jj + 1] * w


class TrackerStream(_ReadAhead):
    """The position tracker (Polhemus Liberty), metres in the shoulder frame at 240 Hz."""

    def __init__(self, subject: SyntheticSubject) -> None:
        self.subject = subject
        self.rate = float(subject.config.tracker_rate)
        self.labels = ("x", "y", "z")
        self.units = ("m", "m", "m")
        self._init_read_ahead(3)
        self._rng = subject.rng("tracker")

    def _generate(self, n: int) -> np.ndarray:
        """The next ``n`` generated positions (n, 3), metres."""
        t = (self._gen_pos + np.arange(n)) / self.rate
        self._gen_pos += n
        if n == 0:
            return np.empty((0, 3))
        self.subject.profile.extend_to(float(t[-1]))
        return self.subject.profile.target.evaluate(t) + self._rng.standard_normal((n, 3)) * TRACKER_NOISE_M
