"""The registry's scores: how models did on recorded sessions (``model_scores``).

One row per model, session, phase, trial, axis and role (``candidate`` and ``current``, scored by a
retraining job on its held-out sessions; ``monitor``, scored by a trainer watching for drift).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from shared.metrics import AXES
from storage.registry.records import SCORE_ROLES, RegistryError, clean, us
from storage.registry.tables import RegistryTables

__all__ = ["ScoreTable"]


class ScoreTable:
    """Store scores of models on sessions."""

    def __init__(self, tables: RegistryTables) -> None:
        self.tables = tables

    def record_scores(self, rows: Sequence[dict[str, Any]], *, role: str, job_id: str | None = None) -> int:
        """Store scores ``{"model_version", "session_id", "phase", "trial", "axis", "cc", "rmse_m"}`` (replacing
        earlier ones of the same model, session, trial, axis and role); returns how many."""
        self.tables.require_writable()
        if role not in SCORE_ROLES:
            raise RegistryError(f"a score's role is one of {', '.join(SCORE_ROLES)}, got {role!r}")
        now = us(self.tables.now_ns())
        with self.tables.lock:
            for r in rows:
                if r.get("axis") not in AXES:
                    raise RegistryError(f"a score's axis is x, y or z, got {r.get('axis')!r}")
                self.tables.execute(
                    "INSERT OR REPLACE INTO model_scores (model_version, session_id, phase, trial, axis, cc, rmse_m, role, "
                    "job_id, scored_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, make_timestamptz(?))",
                    [str(r["model_version"]), str(r["session_id"]), str(r.get("phase", "test")), int(r.get("trial", 0)),
                     r["axis"], clean(r.get("cc")), clean(r.get("rmse_m")), role, job_id, now],
                )
        return len(rows)
