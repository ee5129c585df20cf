"""The decoder model file: one self-describing, versioned JSON document.

JSON because a model must outlive the code that wrote it: a lab can read it with any language, diff
two of them, and attach it to an MCAP session as ``application/json``.  Floats are written with
Python's shortest round-trip repr, so loading gives back bit-identical float64 arrays.

Layout (version 2; version 1 files still load, with the paper's eq. (2) as their mean removal)::

    {"format": "neurogaze-model", "version": 2, "software": "neurogaze 0.1.0", "created": ISO-8601,
     "inputs": "eeg" | "emg", "rate_hz": 500.0,
     "channels": [...], "selected": [...indices...], "selected_channels": [...],
     "config": {signal_filter, position_filter, envelope, variance, min_per_coordinate,
                signed_correlation, order, block_rows, warmup_s, focus,
                mean_removal ("cumulative" | "exponential"), mean_time_constant_s,
                targets ("causal" | "zero-phase"), lead ("fixed" | "auto"), lead_ms (ms, or [x, y, z])},
     "selection": {"threshold": .., "correlations": [[[..]]], "per_coordinate": [[..]]} | null,
     "envelope_scale": [...] | null,
     "pca": {"basis": [[..]], "eigenvalues": [..], "explained": ..},
     "scaling": {"min": [x, y, z], "max": [x, y, z]},
     "state_space": {"A", "B", "C", "D", "Q", "R", "S", "singular_values", "block_rows", "order"},
     "cross_validation": {...} | null,
     "provenance": {...}}

Version history: 1, the first; 2 adds ``config.mean_removal`` and ``config.mean_time_constant_s``
(issue 15: version 1 models were fitted with eq. 2 as the paper writes it, and load that way) and
``cross_validation`` (each calibration recording decoded by a model fitted on the other; also kept
in ``provenance``).  Within version 2, files since issue 16 add ``config.targets``, ``config.lead``
and ``config.lead_ms``; a file without them was fitted to the paper's causal targets, unled, and
loads that way.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from shared import __version__
from shared.dsp import MinMaxScaler
from shared.features import PCA, ChannelSelection
from shared.pipeline import DecoderModel, EnvelopeSpec, FilterSpec, PipelineConfig, StateSpaceMatrices

__all__ = ["MODEL_FORMAT", "MODEL_VERSION", "ModelFileError", "model_to_dict", "model_from_dict", "save_model", "load_model", "dumps_model", "loads_model"]

MODEL_FORMAT = "neurogaze-model"
MODEL_VERSION = 2
#: Versions this release reads.
READABLE_VERSIONS = (1, 2)


class ModelFileError(ValueError):
    """A model file that is missing, unreadable, of another format or of an unknown version."""


def _arr(a: np.ndarray | None) -> Any:
    return None if a is None else np.asarray(a, dtype=np.float64).tolist()


def model_to_dict(model: DecoderModel) -> dict[str, Any]:
    s = model.system
    sel = model.selection
    return {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "software": f"neurogaze {__version__}",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "inputs": model.config.inputs,
        "rate_hz": 500.0,
        "channels": list(model.channels),
        "selected": list(model.selected),
        "selected_channels": model.selected_channels,
        "config": asdict(model.config),
        "selection": None if sel is None else {
            "threshold": sel.threshold,
            "correlations": _arr(sel.correlations),
            "per_coordinate": [list(c) for c in sel.per_coordinate],
        },
        "envelope_scale": _arr(model.envelope_scale),
        "pca": {"basis": _arr(model.pca.basis), "eigenvalues": _arr(model.pca.eigenvalues), "explained": model.pca.explained},
        "scaling": {"min": _arr(model.scaler.minimum), "max": _arr(model.scaler.maximum)},
        "state_space": {
            **{k: _arr(getattr(s, k)) for k in ("A", "B", "C", "D", "Q", "R", "S")},
            "singular_values": _arr(s.singular_values),
            "block_rows": s.block_rows,
            "order": s.order,
        },
        "cross_validation": model.provenance.get("cross_validation"),
        "provenance": model.provenance,
    }


def _lead(value: Any) -> float | tuple[float, ...]:
    """``config.lead_ms``: one number for every axis, or one per axis (``lead="auto"`` writes three)."""
    return tuple(float(v) for v in value) if isinstance(value, (list, tuple)) else float(value)


def _matrix(d: dict[str, Any], key: str, shape: tuple[int, int]) -> np.ndarray:
    a = np.asarray(d[key], dtype=np.float64)
    if a.size == 0:
        a = a.reshape(shape)
    if a.shape != shape:
        raise ModelFileError(f"model matrix {key} has shape {a.shape}; expected {shape}")
    return a


def model_from_dict(doc: dict[str, Any]) -> DecoderModel:
    if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ModelFileError(f"not a neurogaze model (format is {got!r}; expected {MODEL_FORMAT!r})")
    version = doc.get("version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise ModelFileError(f"model file version {version!r} is unknown; this neurogaze {__version__} reads versions "
                             f"{', '.join(map(str, READABLE_VERSIONS))}")
    try:
        c = doc["config"]
        config = PipelineConfig(
            inputs=c["inputs"],
            signal_filter=FilterSpec(**c["signal_filter"]),
            position_filter=FilterSpec(**c["position_filter"]),
            envelope=EnvelopeSpec(**c["envelope"]),
            variance=None if c["variance"] is None else float(c["variance"]),
            min_per_coordinate=int(c["min_per_coordinate"]),
            signed_correlation=bool(c["signed_correlation"]),
            order=c["order"],
            min_order=int(c.get("min_order", 2)),
            max_order=int(c.get("max_order", 4)),
            block_rows=int(c["block_rows"]),
            warmup_s=float(c["warmup_s"]),
            focus=str(c.get("focus", "simulation")),
            # Version 1 predates the forgetting factor: its models were fitted with eq. (2) exactly.
            mean_removal=str(c["mean_removal"]) if version >= 2 else "cumulative",
            mean_time_constant_s=float(c["mean_time_constant_s"]) if version >= 2 else 15.0,
            targets=str(c.get("targets", "causal")),
            lead=str(c.get("lead", "fixed")),
            lead_ms=_lead(c.get("lead_ms", 0.0)),
        )
        channels = [str(ch) for ch in doc["channels"]]
        selected = tuple(int(i) for i in doc["selected"])
        if not selected or min(selected) < 0 or max(selected) >= len(channels):
            raise ModelFileError(f"model selects channels {list(selected)} out of {len(channels)}")
        basis = np.asarray(doc["pca"]["basis"], dtype=np.float64)
        if basis.ndim != 2 or basis.shape[0] != len(selected):
            raise ModelFileError(f"PCA basis has shape {basis.shape}; expected ({len(selected)}, m)")
        pca = PCA(basis=basis, eigenvalues=np.asarray(doc["pca"]["eigenvalues"], dtype=np.float64), explained=float(doc["pca"]["explained"]))
        scaler = MinMaxScaler(doc["scaling"]["min"], doc["scaling"]["max"])
        ss = doc["state_space"]
        n, m, l = int(ss["order"]), basis.shape[1], 3
        system = StateSpaceMatrices(
            A=_matrix(ss, "A", (n, n)), B=_matrix(ss, "B", (n, m)), C=_matrix(ss, "C", (l, n)),
            D=_matrix(ss, "D", (l, m)), Q=_matrix(ss, "Q", (n, n)), R=_matrix(ss, "R", (l, l)),
            S=_matrix(ss, "S", (n, l)), singular_values=np.asarray(ss["singular_values"], dtype=np.float64),
            block_rows=int(ss["block_rows"]),
        )
        sel_doc = doc.get("selection")
        selection = None
        if sel_doc is not None:
            selection = ChannelSelection(
                indices=selected, threshold=float(sel_doc["threshold"]),
                correlations=np.asarray(sel_doc["correlations"], dtype=np.float64),
                per_coordinate=tuple(tuple(int(i) for i in c) for c in sel_doc["per_coordinate"]),
            )
        env = doc.get("envelope_scale")
        return DecoderModel(
            config=config, channels=channels, selected=selected, pca=pca, scaler=scaler, system=system,
            envelope_scale=None if env is None else np.asarray(env, dtype=np.float64),
            selection=selection, provenance=dict(doc.get("provenance") or {}),
        )
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"model file is malformed: {type(exc).__name__}: {exc}") from None


def dumps_model(model: DecoderModel) -> str:
    return json.dumps(model_to_dict(model), indent=1, allow_nan=False)


def loads_model(text: str | bytes) -> DecoderModel:
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"model is not valid JSON: {exc}") from None
    return model_from_dict(doc)


def save_model(model: DecoderModel, path: str | os.PathLike) -> None:
    """Write ``model`` atomically (a crash never leaves half a model behind)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(dumps_model(model))
    os.replace(tmp, p)


def load_model(path: str | os.PathLike) -> DecoderModel:
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"model file {str(p)!r} does not exist")
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"cannot read model file {str(p)!r}: {exc}") from None
    try:
        return loads_model(text)
    except ModelFileError as exc:
        raise ModelFileError(f"{str(p)!r}: {exc}") from None
