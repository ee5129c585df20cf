"""The paper's study (Sections III-IV) as one computation: sessions, fits, Tables I and II, Fig. 3, drift.

Section III: subjects A, B and C each complete a training phase and Experiments I and II three times;
Subject B also completes Experiment I* and, two months later, repeats the testing phases of
Experiment I with the models of the first round, "with no re-training" (Table II).  Two state-space
models are trained per trial: one on EEG and one on the EMG linear envelopes (Experiment I only: in
II the arm does not move).  Section IV scores each test by CC (eq. 27) and RMSE (eq. 26) per axis;
the tables give mean ± standard deviation across trials and subjects.

Here every session comes from the synthetic subject (:mod:`shared.synthetic`), brought to the 500 Hz
processing clock as the acquisition service does (:class:`shared.dsp.Resampler` for EEG and EMG, the
tracker interpolated), as one continuous recording with a calibration phase of two trials of
``train_s / 2`` (the channel selection of Section II-A needs two, as in the live session) and a test
of ``test_s`` (:func:`session_windows`).  Each trial is fitted and scored with the project's own
decoder (:func:`shared.pipeline.fit_model`, :class:`shared.pipeline.PositionDecoder`).  Later months
re-place the cap and the EMG electrodes (the synthetic subject's session change) and are scored with
the first month's models.  The sessions can also be recorded into a lake and read back from it
(:mod:`storage.synthetic_sessions`), which gives the same numbers.

Pure numerics: no files, no bus.  :mod:`shared.report` draws the figures and writes the report.
"""

from __future__ import annotations

import csv
import hashlib
import io
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from shared.dsp import EEG_RATE, Resampler, interpolate_positions
from shared.metrics import AXES
from shared.pipeline import DecoderModel, PipelineConfig, decode_and_score, fit_model, reference_positions
from shared.synthetic import SubjectConfig, SyntheticSubject

__all__ = [
    "EXPERIMENTS",
    "TABLE_COLUMNS",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "StudyPlan",
    "Recording500",
    "score_test_phase",
    "TrialResult",
    "Trace",
    "TableRow",
    "StudyResult",
    "record_500hz",
    "recording_seed",
    "session_windows",
    "session_seconds",
    "StudySession",
    "SessionSamples",
    "study_sessions",
    "session_recording",
    "samples_of",
    "synthetic_source",
    "run_study",
    "summarise",
    "table1",
    "table2",
    "drift_series",
    "table_csv",
]

#: Experiments with ground truth, in the order of Table I.
EXPERIMENTS = ("I", "II", "I*")
#: Columns of ``table1.csv`` and ``table2.csv``.
TABLE_COLUMNS = ("inputs", "experiment") + tuple(
    col for metric in ("cc_{}", "rmse_{}_cm", "lag_{}_ms") for ax in AXES
    for col in (metric.format(ax), metric.format(ax) + "_std")
)
#: The paper's Table I and Table II (mean, s.d.): CC x, y, z then RMSE x, y, z in cm; for reference.
PAPER_TABLE1: dict[tuple[str, str], tuple[tuple[float, float], ...]] = {
    ("EMG", "I"): ((0.79, 0.05), (0.84, 0.04), (0.87, 0.05), (6.0, 1.09), (7.1, 0.53), (7.9, 0.94)),
    ("EEG", "I"): ((0.85, 0.06), (0.93, 0.03), (0.89, 0.05), (3.34, 0.39), (5.49, 1.81), (6.56, 2.2)),
    ("EEG", "II"): ((0.83, 0.07), (0.92, 0.05), (0.90, 0.04), (3.64, 0.45), (6.38, 2.01), (6.32, 2.16)),
    ("EEG", "I*"): ((0.78, 0.04), (0.95, 0.01), (0.79, 0.05), (2.97, 0.31), (5.3, 1.26), (8.02, 1.17)),
}
PAPER_TABLE2: dict[tuple[str, str], tuple[tuple[float, float], ...]] = {
    ("EMG", "I"): ((0.24, 0.22), (0.64, 0.16), (0.77, 0.11), (10.9, 1.33), (11.7, 1.08), (9.3, 1.12)),
    ("EEG", "I"): ((0.81, 0.04), (0.93, 0.08), (0.88, 0.07), (4.9, 0.98), (6.6, 1.24), (5.5, 1.55)),
}
# Table I's rows as the paper lays them out: the EMG baseline first, then EEG per experiment.
_TABLE1_ROWS = (("emg", "I"), ("eeg", "I"), ("eeg", "II"), ("eeg", "I*"))
_TABLE2_ROWS = (("emg", "I"), ("eeg", "I"))


@dataclass(frozen=True)
class StudyPlan:
    """What the study runs.

    Parameters
    ----------
    subjects
        Subject names (the synthetic subject's anatomy follows the name).
    months
        Months of the test rounds; models are trained at the first, later ones are scored with them.
    trials
        Repetitions of each experiment per subject (the paper: three).
    train_s, test_s
        Training phase (two recordings of half each) and test length, seconds (the paper: 60 and 30).
    experiments
        Experiments every subject completes (Table I's rows); Experiment I* only by ``istar_subjects``.
    istar_subjects, table2_subjects
        Who completes Experiment I* (the paper: B) and whose later months make Table II (the paper: B;
        subjects not in the study are ignored, and all subjects are used if none is left).
    eeg_rate
        Rate the synthetic amplifier records at, resampled to 500 Hz (2048: Biosemi; 500: no resampling).
    seed
        Base of every recording's seed (a recording's seed follows from it, the subject, experiment,
        trial and part, so adding a subject leaves the others' recordings unchanged).
    config
        The decoder's configuration (its ``inputs`` is set per model).
    reference
        What the tests are scored against: ``"filtered"``, the tracker low-passed like the training
        targets (the paper's tables), or ``"raw"``, the tracker as measured (what a user feels).
    """

    subjects: tuple[str, ...] = ("A", "B", "C")
    months: tuple[float, ...] = (0.0, 2.0)
    trials: int = 3
    train_s: float = 60.0
    test_s: float = 30.0
    experiments: tuple[str, ...] = ("I", "II")
    istar_subjects: tuple[str, ...] = ("B",)
    table2_subjects: tuple[str, ...] = ("B",)
    eeg_rate: float = 2048.0
    seed: int = 1
    config: PipelineConfig = PipelineConfig()
    reference: str = "filtered"

    def __post_init__(self) -> None:
        if self.reference not in ("raw", "filtered"):
            raise ValueError(f"reference must be 'raw' or 'filtered', got {self.reference!r}")
        if not self.subjects:
            raise ValueError("the study needs at least one subject")
        if len(set(self.subjects)) != len(self.subjects):
            raise ValueError(f"subjects must be distinct, got {list(self.subjects)}")
        if len(self.months) < 2:
            raise ValueError(f"months needs the training month and at least one later one (Table II), got {list(self.months)}")
        if list(self.months) != sorted(set(self.months)) or not all(np.isfinite(m) for m in self.months):
            raise ValueError(f"months must be distinct, finite and increasing, got {list(self.months)}")
        if self.trials < 1:
            raise ValueError(f"trials must be at least 1, got {self.trials}")
        if not self.train_s >= 6.0:
            raise ValueError(f"the training phase must last at least 6 s (two recordings past the 2 s warm-up), got {self.train_s:g}")
        if not self.test_s >= 1.0:
            raise ValueError(f"a test must last at least 1 s, got {self.test_s:g}")
        unknown = [e for e in self.experiments if e not in ("I", "II")]
        if unknown or not self.experiments:
            raise ValueError(f"experiments are I and/or II (I* is completed by istar_subjects), got {list(self.experiments)}")

    @property
    def training_month(self) -> float:
        return float(self.months[0])

    def experiments_of(self, subject: str) -> tuple[str, ...]:
        """The experiments ``subject`` completes, in Table I's order."""
        extra = ("I*",) if subject in self.istar_subjects else ()
        return tuple(e for e in EXPERIMENTS if e in self.experiments or e in extra)

    @property
    def drift_subjects(self) -> tuple[str, ...]:
        chosen = tuple(s for s in self.table2_subjects if s in self.subjects)
        return chosen or self.subjects


@dataclass
class Recording500:
    """One synthetic recording on the 500 Hz processing clock."""

    eeg: np.ndarray                 # (N, 32) uV
    eeg_labels: list[str]
    emg: np.ndarray | None          # (N, 5) uV, or None when the arm does not move
    emg_labels: list[str]
    positions: np.ndarray           # (N, 3) m, the tracker interpolated (unfiltered)

    def signals(self, inputs: str) -> tuple[np.ndarray, list[str]]:
        if inputs == "eeg":
            return self.eeg, self.eeg_labels
        if self.emg is None:
            raise ValueError("this recording has no EMG (the subject's arm did not move)")
        return self.emg, self.emg_labels


def _to_500(data: np.ndarray, rate: float) -> np.ndarray:
    if rate == EEG_RATE:
        return np.asarray(data, dtype=np.float64)
    return Resampler(rate, EEG_RATE, data.shape[1]).process(np.asarray(data, dtype=np.float64))


def record_500hz(config: SubjectConfig, seconds: float) -> Recording500:
    """``seconds`` of every stream of the synthetic subject, on the 500 Hz clock (as acquisition delivers it).

    Raises
    ------
    ValueError
        For an experiment without ground truth (III): nothing to train on or score against.
    """
    rec = SyntheticSubject(config).record(seconds)
    if rec.tracker_xyz is None:
        raise ValueError(f"Experiment {config.experiment} has no tracker: nothing to train on or score against")
    eeg = _to_500(rec.eeg, config.eeg_rate)
    emg = None if rec.emg is None else _to_500(rec.emg, config.emg_rate)
    n = eeg.shape[0] if emg is None else min(eeg.shape[0], emg.shape[0])
    positions = interpolate_positions(rec.tracker_t, rec.tracker_xyz, n, EEG_RATE)
    return Recording500(eeg[:n], list(rec.eeg_labels), None if emg is None else emg[:n], list(rec.emg_labels), positions)


def recording_seed(base: int, subject: str, experiment: str, trial: int, part: str) -> int:
    """A recording's seed from the plan's ``base`` and what the recording is (stable across runs)."""
    text = f"{base}/{subject}/{experiment}/{trial}/{part}".encode()
    return int.from_bytes(hashlib.sha256(text).digest()[:6], "little")


#: Seconds between a session's trials (a live session's phase changes take about as long).
GAP_S = 1.0


def session_windows(calibration_s: float, test_s: float, gap_s: float = GAP_S) -> list[tuple[str, int, int, int]]:
    """The trials of a session at 500 Hz sample indices: ``(phase, trial, start, stop)`` for the two
    calibration recordings (half of ``calibration_s`` each) and the test, each after a gap."""
    cal = int(round(calibration_s * EEG_RATE))
    test = int(round(test_s * EEG_RATE))
    gap = int(round(gap_s * EEG_RATE))
    half = cal // 2
    return [("calibration", 1, gap, gap + half), ("calibration", 2, 2 * gap + half, 2 * gap + cal),
            ("test", 1, 3 * gap + cal, 3 * gap + cal + test)]


def session_seconds(calibration_s: float, test_s: float, gap_s: float = GAP_S) -> float:
    """Length of a session's continuous recording: its windows and a gap after the last."""
    return session_windows(calibration_s, test_s, gap_s)[-1][3] / EEG_RATE + gap_s + 0.5


def score_test_phase(model: DecoderModel, rec: Recording500, calibration_s: float, test_s: float,
                      gap_s: float = GAP_S) -> dict:
    """Table I's metrics (and the lag) of ``model`` on the test phase of the session ``rec`` records
    (:func:`session_windows`), decoded from the phase's first sample, as a live session reports them."""
    _, _, start, stop = session_windows(calibration_s, test_s, gap_s)[-1]
    X = rec.signals(model.config.inputs)[0][start:stop]
    _, scores = decode_and_score(model, X, rec.positions[start:stop])
    return scores


@dataclass(frozen=True)
class StudySession:
    """One session of Section III: a subject doing an experiment (a trial) in one month's round.

    Each is one continuous recording with a calibration phase (two trials) and a test phase
    (:func:`session_windows`), as a live session records it.
    """

    subject: str
    experiment: str
    trial: int
    month: float
    seed: int

    @property
    def session_id(self) -> str:
        """A stable id (the lake's file name): ``study-B-Is-t1-m2`` for Experiment I*, trial 1, month 2."""
        return f"study-{self.subject}-{self.experiment.replace('*', 's')}-t{self.trial + 1}-m{self.month:g}"


@dataclass
class SessionSamples:
    """A session's samples for one input kind: the calibration trials and the test, (X, Z) each."""

    calibration: list[tuple[np.ndarray, np.ndarray]]
    test: tuple[np.ndarray, np.ndarray]
    labels: list[str]


def study_sessions(plan: StudyPlan) -> list[StudySession]:
    """Every session of ``plan``: all experiments at the training month, Experiment I at later months."""
    out = []
    for subject in plan.subjects:
        for exp in plan.experiments_of(subject):
            for trial in range(plan.trials):
                for month in plan.months if exp == "I" else plan.months[:1]:
                    out.append(StudySession(subject, exp, trial, float(month),
                                            recording_seed(plan.seed, subject, exp, trial, f"session@{month:g}")))
    return out


def session_recording(plan: StudyPlan, session: StudySession) -> Recording500:
    """The synthetic subject's continuous recording of ``session``."""
    cfg = SubjectConfig(seed=session.seed, experiment=session.experiment, month=session.month,
                        subject=session.subject, eeg_rate=plan.eeg_rate)
    return record_500hz(cfg, session_seconds(plan.train_s, plan.test_s))


def samples_of(plan: StudyPlan, rec: Recording500, inputs: str) -> SessionSamples:
    """Cut a session's recording into its calibration trials and test (:func:`session_windows`)."""
    X, labels = rec.signals(inputs)
    windows = session_windows(plan.train_s, plan.test_s)
    cut = [(X[a:b], rec.positions[a:b]) for _, _, a, b in windows]
    return SessionSamples(cut[:2], cut[2], labels)


SessionSource = Callable[[StudySession, str], SessionSamples]


def synthetic_source(plan: StudyPlan) -> SessionSource:
    """Sessions generated on the fly (one recording per session, reused for both input kinds)."""
    cache: dict[StudySession, Recording500] = {}

    def get(session: StudySession, inputs: str) -> SessionSamples:
        if session not in cache:
            cache.clear()  # sessions are visited one at a time: keep one recording in memory
            cache[session] = session_recording(plan, session)
        return samples_of(plan, cache[session], inputs)

    return get


@dataclass
class Trace:
    """Actual (low-passed, eq. 26's Z) and decoded positions of one test, for Fig. 3."""

    subject: str
    experiment: str
    trial: int
    inputs: str
    t_s: np.ndarray
    actual_m: np.ndarray
    decoded_m: np.ndarray


@dataclass
class TrialResult:
    """CC and RMSE (cm) per axis of one test, with what was tested."""

    subject: str
    experiment: str
    inputs: str
    trial: int
    month: float
    trained_month: float
    cc: dict[str, float]
    rmse_cm: dict[str, float]
    order: int
    n_components: int
    lag_ms: dict[str, float] = field(default_factory=dict)  # shared.metrics.lag_ms against the same reference

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class TableRow:
    """One row of Table I or II: mean and s.d. of each metric over ``n`` tests."""

    inputs: str        # "EEG" or "EMG"
    experiment: str    # "I", "II", "I*"
    n: int
    mean: dict[str, float]
    std: dict[str, float]

    def csv_row(self) -> dict[str, object]:
        row: dict[str, object] = {"inputs": self.inputs, "experiment": self.experiment}
        for col in TABLE_COLUMNS[2:]:
            if col.endswith("_std"):
                row[col] = round(self.std[col[:-4]], 4)
            else:
                row[col] = round(self.mean[col], 4)
        return row


@dataclass
class StudyResult:
    """Every test's scores, the Fig. 3 traces and how long it took."""

    plan: StudyPlan
    results: list[TrialResult] = field(default_factory=list)
    traces: list[Trace] = field(default_factory=list)
    seconds: float = 0.0
    fits: int = 0


def run_study(plan: StudyPlan, *, source: SessionSource | None = None,
              progress: Callable[[str], None] | None = None) -> StudyResult:
    """Fit and score every trial of ``plan`` (see the module docstring).

    Each trial's models (EEG; EMG too in Experiment I) are fitted on the calibration of its session at
    the training month and scored on that session's test (Table I) and on the tests of the same trial's
    later sessions (Table II), with no re-training.  ``source`` gives a session's samples (default:
    :func:`synthetic_source`; :mod:`storage.synthetic_sessions` reads them back from a lake).
    Fig. 3's trial (Subject B's, else the first subject's) is drawn from the plan's seed.
    """
    t0 = time.perf_counter()
    get = source or synthetic_source(plan)
    out = StudyResult(plan)
    fig_subject = "B" if "B" in plan.subjects else plan.subjects[0]
    fig_trial = int(np.random.default_rng(plan.seed).integers(plan.trials))
    sessions = study_sessions(plan)
    for subject in plan.subjects:
        for exp in plan.experiments_of(subject):
            for trial in range(plan.trials):
                mine = [s for s in sessions if (s.subject, s.experiment, s.trial) == (subject, exp, trial)]
                first = next(s for s in mine if s.month == plan.training_month)
                for inputs in ("eeg", "emg") if exp == "I" else ("eeg",):
                    calibration = get(first, inputs)
                    # The study reports what every model does, so it fits without the acceptance rule
                    # (a refused model would leave a hole in Table I); the held-out score is still in
                    # each model's provenance.
                    model = fit_model(calibration.calibration, calibration.labels, replace(plan.config, inputs=inputs),
                                      provenance={"subject": subject, "experiment": exp, "trial": trial,
                                                  "session": first.session_id}, acceptance=None)
                    out.fits += 1
                    for session in mine:
                        samples = calibration if session is first else get(session, inputs)
                        X, Z = samples.test
                        decoded, metrics = decode_and_score(model, X, Z, reference=plan.reference)
                        actual = reference_positions(Z, model.config.position_filter, plan.reference)
                        lags = {ax: (float("nan") if v is None else v) for ax, v in metrics["lag_ms"].items()}
                        out.results.append(TrialResult(subject, exp, inputs, trial, session.month, plan.training_month,
                                                       metrics["cc"], metrics["rmse_cm"], model.system.order,
                                                       model.pca.n_components, lags))
                        if (subject == fig_subject and trial == fig_trial and inputs == "eeg"
                                and session is first and exp in ("I", "I*")):
                            t = np.arange(actual.shape[0]) / EEG_RATE
                            out.traces.append(Trace(subject, exp, trial, inputs, t, actual, decoded))
                if progress is not None:
                    progress(f"subject {subject}, Experiment {exp}, trial {trial + 1}/{plan.trials}")
    out.seconds = time.perf_counter() - t0
    return out


def summarise(results: Sequence[TrialResult], inputs: str, experiment: str) -> TableRow | None:
    """Mean and s.d. (sample s.d., 0 for a single test) of each metric over ``results``; None if empty."""
    if not results:
        return None
    mean: dict[str, float] = {}
    std: dict[str, float] = {}
    for ax in AXES:
        for key, values in ((f"cc_{ax}", [r.cc[ax] for r in results]), (f"rmse_{ax}_cm", [r.rmse_cm[ax] for r in results]),
                            (f"lag_{ax}_ms", [r.lag_ms.get(ax, float("nan")) for r in results])):
            v = np.asarray(values, dtype=np.float64)
            mean[key] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
            std[key] = float(np.nanstd(v, ddof=1)) if np.isfinite(v).sum() > 1 else 0.0
    return TableRow(inputs.upper(), experiment, len(results), mean, std)


def table1(result: StudyResult) -> list[TableRow]:
    """Table I: every subject's and trial's test at the training month, per input and experiment."""
    month = result.plan.training_month
    rows = []
    for inputs, exp in _TABLE1_ROWS:
        row = summarise([r for r in result.results if r.inputs == inputs and r.experiment == exp and r.month == month],
                        inputs, exp)
        if row is not None:
            rows.append(row)
    return rows


def table2(result: StudyResult) -> list[TableRow]:
    """Table II: Experiment I at the last month with the first month's models, for the drift subjects."""
    month = result.plan.months[-1]
    who = set(result.plan.drift_subjects)
    rows = []
    for inputs, exp in _TABLE2_ROWS:
        row = summarise([r for r in result.results if r.inputs == inputs and r.experiment == exp and r.month == month
                         and r.subject in who], inputs, exp)
        if row is not None:
            rows.append(row)
    return rows


def drift_series(result: StudyResult, experiment: str = "I") -> dict[str, dict[str, np.ndarray]]:
    """Per inputs: months, and mean and s.d. over subjects and trials of the axis-mean CC and RMSE (cm).

    ``{"EEG": {"months": .., "cc": .., "cc_std": .., "rmse_cm": .., "rmse_cm_std": ..}, "EMG": ...}``
    """
    series: dict[str, dict[str, np.ndarray]] = {}
    months = list(result.plan.months)
    for inputs in ("eeg", "emg"):
        cc, cc_sd, err, err_sd, have = [], [], [], [], []
        for m in months:
            rows = [r for r in result.results if r.inputs == inputs and r.experiment == experiment and r.month == m]
            if not rows:
                continue
            c = np.array([np.nanmean([r.cc[a] for a in AXES]) for r in rows])
            e = np.array([np.mean([r.rmse_cm[a] for a in AXES]) for r in rows])
            have.append(m)
            cc.append(c.mean())
            cc_sd.append(c.std(ddof=1) if c.size > 1 else 0.0)
            err.append(e.mean())
            err_sd.append(e.std(ddof=1) if e.size > 1 else 0.0)
        if have:
            series[inputs.upper()] = {"months": np.array(have), "cc": np.array(cc), "cc_std": np.array(cc_sd),
                                      "rmse_cm": np.array(err), "rmse_cm_std": np.array(err_sd)}
    return series


def table_csv(rows: Sequence[TableRow]) -> str:
    """The rows as CSV with exactly :data:`TABLE_COLUMNS`."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(TABLE_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row.csv_row())
    return buf.getvalue()
