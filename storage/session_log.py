"""What a session file says about its session: MCAP metadata records and attachments, from its events.

The recorder and :mod:`storage.recover` both feed the session's :class:`SessionEvent` and
:class:`ModelAnnouncement` messages through a :class:`SessionLog`, so a file finished live and a file
recovered after a crash carry the same records, and the catalog (:mod:`storage.facts`) reads them
back without any other source.  Pure bookkeeping: no file, bus or database here.

Metadata records (MCAP ``Metadata``: a name and a string-to-string map; numbers are decimal text,
times are ns since the Unix epoch on the acquisition clock):

``session``
    ``format`` (``neurogaze-session/1``), ``session_id``, ``subject``, ``experiment``, ``site``,
    ``start_ns``, ``arm``; written when the file opens (and again, updated, when the session's
    ``SESSION_START`` event arrives after that, or the robot's arm becomes known: readers take the
    last one).  ``arm`` (since issue 18) is the arm the robot announced on ``robot/info``
    (:meth:`SessionLog.on_robot`), else the ``arm`` of the ``SESSION_START`` detail, else empty (no
    robot announced one); files from before issue 18 have no ``arm`` key at all.
``software``
    ``neurogaze``, ``python``, ``mcap``, ``zenoh``, ``host``, ``pid`` of the recorder.
``configuration``
    ``recorder``: the recorder's resolved configuration (JSON); ``session``: the ``detail_json`` of the
    ``SESSION_START`` event (the session's own configuration, JSON, possibly empty).
``phase``
    ``phase`` (``calibration``/``test``), ``start_ns``, ``end_ns`` (empty while open), one per phase.
``trial``
    ``phase``, ``trial``, ``start_ns``, ``end_ns``, one per trial.
``model``
    ``model_version``, ``sha256``, ``subject``, ``trained_on_session``, ``order``, ``n_inputs``,
    ``n_outputs``, ``media_type``, ``attachment`` (the attachment's name), ``created``,
    ``hyperparameters`` (JSON), one per announced model; the model itself is the attachment.
``evaluation``
    ``phase``, ``trial``, ``model_version``, ``cc_x``, ``cc_y``, ``cc_z``, ``rmse_m_x``, ``rmse_m_y``,
    ``rmse_m_z``: Table I's metrics (eqs. 26-27) of one trial, from the ``TRIAL_END`` (or, for a
    whole phase, ``PHASE_END``, trial 0) event whose ``detail_json`` holds
    ``{"metrics": {"cc": {"x":..}, "rmse_cm": {"x":..}}, "model_version": ..}`` (the shape of
    :func:`shared.metrics.axis_metrics`; ``rmse_m`` is accepted too); since issue 16 also
    ``lag_ms_x``, ``lag_ms_y``, ``lag_ms_z`` (empty: not measurable) and ``reference`` ("raw" or
    "filtered") when the metrics carry ``lag_ms`` and ``reference``.
``stream``
    per channel at the end: ``topic``, ``key``, ``message_type``, ``messages``, ``samples``,
    ``lost``, ``reordered``, ``duplicates``, ``restarts``, ``first_sample_index``,
    ``last_sample_index``, ``skipped_samples``: the gaps counted by sequence number.
``recording``
    at the end: ``end_ns``, ``end_reason``, ``messages``, ``malformed``, ``outside_session``,
    ``other_session``, ``unknown_key``, ``recovered`` (``true`` for a file rebuilt by recovery),
    ``chunk_interval_s``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from shared import messages
from shared.metrics import AXES

__all__ = [
    "FORMAT",
    "MetaRecord",
    "AttachmentRecord",
    "SessionLog",
    "event_time_ns",
    "evaluation_from_detail",
    "lag_from_detail",
]

FORMAT = "neurogaze-session/1"


@dataclass(frozen=True)
class MetaRecord:
    """One MCAP metadata record to write: its name and string map."""

    name: str
    data: dict[str, str]


@dataclass(frozen=True)
class AttachmentRecord:
    """One MCAP attachment to write."""

    name: str
    media_type: str
    data: bytes
    log_time_ns: int
    create_time_ns: int = 0


def event_time_ns(msg: Any, fallback_ns: int = 0) -> int:
    """The time a message is about: its acquisition time, else its send time, else ``fallback_ns``."""
    h = msg.header
    return int(h.acq_time_ns or h.send_time_ns or fallback_ns)


def _num(value: float) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else repr(float(value))


def evaluation_from_detail(detail_json: str) -> tuple[str, dict[str, float], dict[str, float]] | None:
    """(model_version, cc per axis, RMSE in metres per axis) from a ``TRIAL_END`` event's detail.

    Returns None when the detail carries no metrics (Experiment III has no ground truth).

    Raises
    ------
    ValueError
        If the detail is not JSON, or its metrics lack an axis (the text says which).
    """
    if not detail_json:
        return None
    try:
        detail = json.loads(detail_json)
    except json.JSONDecodeError as exc:
        raise ValueError(f"TRIAL_END detail_json is not JSON ({exc.msg}): {detail_json[:80]!r}") from None
    if not isinstance(detail, dict) or not isinstance(detail.get("metrics"), dict):
        return None
    metrics = detail["metrics"]
    cc = metrics.get("cc")
    if "rmse_m" in metrics:
        rmse, scale = metrics["rmse_m"], 1.0
    else:
        rmse, scale = metrics.get("rmse_cm"), 0.01
    if not isinstance(cc, dict) or not isinstance(rmse, dict):
        raise ValueError(
            f"TRIAL_END metrics: expected {{'cc': {{x, y, z}}, 'rmse_cm' or 'rmse_m': {{x, y, z}}}}, got "
            f"keys {sorted(metrics)}"
        )
    missing = [a for a in AXES if a not in cc or a not in rmse]
    if missing:
        raise ValueError(f"TRIAL_END metrics lack axes {missing}; expected {list(AXES)}")
    version = str(detail.get("model_version", ""))
    return (version, {a: float(cc[a]) for a in AXES}, {a: float(rmse[a]) * scale for a in AXES})


def lag_from_detail(detail_json: str) -> tuple[dict[str, float | None] | None, str]:
    """(lag in ms per axis or None, reference) of a ``TRIAL_END`` event's metrics (issue 16).

    ``metrics.lag_ms`` is ``{x, y, z}`` (an axis None where it could not be measured) and
    ``metrics.reference`` "raw" or "filtered"; a detail from before issue 16, or one whose lag is
    not of that shape, gives (None, "") or the reference alone: the evaluation is still recorded.
    """
    try:
        metrics = json.loads(detail_json).get("metrics") if detail_json else None
    except (json.JSONDecodeError, AttributeError):
        return None, ""
    if not isinstance(metrics, dict):
        return None, ""
    reference = metrics.get("reference")
    reference = reference if reference in ("raw", "filtered") else ""
    lag = metrics.get("lag_ms")
    if not isinstance(lag, dict):
        return None, reference
    out: dict[str, float | None] = {}
    for a in AXES:
        v = lag.get(a)
        out[a] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None
    return out, reference


def _detail_arm(detail_json: str) -> str:
    """The ``arm`` of a ``SESSION_START`` detail (``""`` when it names none)."""
    try:
        detail = json.loads(detail_json)
    except json.JSONDecodeError:
        return ""
    arm = detail.get("arm") if isinstance(detail, dict) else None
    return arm if isinstance(arm, str) else ""


@dataclass
class _Span:
    start_ns: int
    end_ns: int | None = None
    written: bool = False


@dataclass
class SessionLog:
    """The facts of one session file, built from its events; emits the metadata records to write.

    Parameters
    ----------
    session_id, subject, experiment, site
        What is known when the file opens (subject and experiment may come later, with
        ``SESSION_START``).
    start_ns
        Time of the first message (or of the open).
    """

    session_id: str
    subject: str = ""
    experiment: str = ""
    site: str = ""
    start_ns: int = 0
    arm: str = ""
    session_config: str = ""
    started: bool = False
    ended: bool = False
    models: dict[str, str] = field(default_factory=dict)  # version -> attachment name
    problems: list[str] = field(default_factory=list)
    _phases: dict[str, _Span] = field(default_factory=dict)
    _trials: dict[tuple[str, int], _Span] = field(default_factory=dict)
    _evaluated: set[tuple[str, int, str]] = field(default_factory=set)

    def session_record(self) -> MetaRecord:
        """The ``session`` record for what is known now."""
        return MetaRecord("session", {
            "format": FORMAT,
            "session_id": self.session_id,
            "subject": self.subject,
            "experiment": self.experiment,
            "site": self.site,
            "start_ns": str(self.start_ns),
            "arm": self.arm,
        })

    def configuration_record(self, recorder_config: dict[str, Any] | None) -> MetaRecord:
        """The ``configuration`` record: the recorder's config and the session's own (JSON)."""
        return MetaRecord("configuration", {
            "recorder": json.dumps(recorder_config or {}, sort_keys=True, default=str),
            "session": self.session_config,
        })

    # --- events -------------------------------------------------------------------------------------

    def on_event(self, msg: Any, time_ns: int) -> list[MetaRecord]:
        """Account for one :class:`SessionEvent`; returns the records it completes."""
        kind = msg.kind
        kinds = messages.EventKind
        out: list[MetaRecord] = []
        if kind == kinds.SESSION_START:
            self.started = True
            changed = False
            for attr in ("subject", "experiment"):
                value = getattr(msg, attr)
                if value and value != getattr(self, attr):
                    setattr(self, attr, value)
                    changed = True
            if msg.detail_json and msg.detail_json != self.session_config:
                self.session_config = msg.detail_json
                changed = True
                if not self.arm:  # the robot's own announcement, when there is one, comes first
                    self.arm = _detail_arm(msg.detail_json)
            if changed:
                out.append(self.session_record())
        else:
            # Every event of a session carries its subject and experiment: a recorder (re)started
            # after SESSION_START learns them from the next phase or trial event.
            learned = False
            for attr in ("subject", "experiment"):
                value = getattr(msg, attr)
                if value and not getattr(self, attr):
                    setattr(self, attr, value)
                    learned = True
            if learned:
                out.append(self.session_record())
        if kind == kinds.SESSION_END:
            self.ended = True
        elif kind == kinds.PHASE_START:
            self._phases[msg.phase] = _Span(time_ns)
        elif kind == kinds.PHASE_END:
            span = self._phases.setdefault(msg.phase, _Span(self.start_ns))
            span.end_ns = time_ns
            out.append(self._phase_record(msg.phase, span))
            out.extend(self._evaluation(msg))  # a phase-level score (trial 0), if the event carries one
        elif kind == kinds.TRIAL_START:
            self._trials[(msg.phase, int(msg.trial))] = _Span(time_ns)
        elif kind == kinds.TRIAL_END:
            key = (msg.phase, int(msg.trial))
            span = self._trials.setdefault(key, _Span(self.start_ns))
            span.end_ns = time_ns
            out.append(self._trial_record(key, span))
            out.extend(self._evaluation(msg))
        return out

    def _phase_record(self, phase: str, span: _Span) -> MetaRecord:
        span.written = True
        return MetaRecord("phase", {
            "phase": phase,
            "start_ns": str(span.start_ns),
            "end_ns": "" if span.end_ns is None else str(span.end_ns),
        })

    def _trial_record(self, key: tuple[str, int], span: _Span) -> MetaRecord:
        span.written = True
        return MetaRecord("trial", {
            "phase": key[0],
            "trial": str(key[1]),
            "start_ns": str(span.start_ns),
            "end_ns": "" if span.end_ns is None else str(span.end_ns),
        })

    def _evaluation(self, msg: Any) -> list[MetaRecord]:
        try:
            found = evaluation_from_detail(msg.detail_json)
        except ValueError as exc:
            self.problems.append(str(exc))
            return []
        if found is None:
            return []
        version, cc, rmse = found
        key = (msg.phase, int(msg.trial), version)
        if key in self._evaluated:
            return []
        self._evaluated.add(key)
        data = {"phase": msg.phase, "trial": str(int(msg.trial)), "model_version": version}
        data.update({f"cc_{a}": _num(cc[a]) for a in AXES})
        data.update({f"rmse_m_{a}": _num(rmse[a]) for a in AXES})
        lag, reference = lag_from_detail(msg.detail_json)
        if lag is not None:
            data.update({f"lag_ms_{a}": _num(lag[a]) if lag[a] is not None else "" for a in AXES})
        if reference:
            data["reference"] = reference
        return [MetaRecord("evaluation", data)]

    # --- the robot ----------------------------------------------------------------------------------

    def on_robot(self, msg: Any) -> list[MetaRecord]:
        """Account for the robot's :class:`RobotInfo`: the session record again when its arm is new."""
        if not msg.arm or msg.arm == self.arm:
            return []
        self.arm = msg.arm
        return [self.session_record()]

    # --- models -------------------------------------------------------------------------------------

    def on_model(self, msg: Any, time_ns: int) -> tuple[list[MetaRecord], list[AttachmentRecord]]:
        """Account for one :class:`ModelAnnouncement`: its ``model`` record and the model attachment
        (once per version)."""
        version = msg.model_version
        if not version or version in self.models:
            return [], []
        created, hyper = "", ""
        media_type = msg.media_type or "application/json"
        if msg.model and media_type == "application/json":
            try:
                doc = json.loads(bytes(msg.model))
                created = str(doc.get("created", ""))
                hyper = json.dumps(doc.get("config", {}), sort_keys=True)
            except (ValueError, AttributeError):
                self.problems.append(f"model {version!r}: the attached model is not a JSON object")
        name = f"model-{version}.json" if media_type == "application/json" else f"model-{version}"
        attachments = []
        if msg.model:
            attachments.append(AttachmentRecord(name, media_type, bytes(msg.model), time_ns))
        self.models[version] = name if msg.model else ""
        record = MetaRecord("model", {
            "model_version": version,
            "sha256": msg.sha256,
            "subject": msg.subject,
            "trained_on_session": msg.trained_on_session,
            "order": str(msg.order),
            "n_inputs": str(msg.n_inputs),
            "n_outputs": str(msg.n_outputs),
            "media_type": media_type,
            "attachment": self.models[version],
            "uri": msg.uri,
            "created": created,
            "hyperparameters": hyper,
        })
        return [record], attachments

    # --- end ----------------------------------------------------------------------------------------

    def closing_records(self) -> list[MetaRecord]:
        """Records of phases and trials still open (``end_ns`` empty) when the file ends."""
        out = [self._phase_record(p, s) for p, s in self._phases.items() if not s.written]
        out += [self._trial_record(k, s) for k, s in self._trials.items() if not s.written]
        return out
