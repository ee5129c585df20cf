"""The study through the lake: sessions recorded by storage.synthetic_sessions and read back give the same numbers."""

from __future__ import annotations

import pytest

from shared.study import StudyPlan, run_study
from storage.catalog import Catalog
from storage.lake import Lake
from storage.synthetic_sessions import lake_source, record_study

SMALL = dict(trials=1, train_s=20.0, test_s=10.0, eeg_rate=500.0)


def test_a_lake_round_trip_gives_the_same_numbers(tmp_path):
    plan = StudyPlan(subjects=("B",), experiments=("I",), istar_subjects=(), **{**SMALL, "train_s": 12.0, "test_s": 6.0})
    lake = Lake(tmp_path / "lake")
    assert record_study(lake, plan) == {"recorded": 2, "present": 0}
    assert record_study(lake, plan) == {"recorded": 0, "present": 2}  # taken from the lake the second time
    with Catalog(lake.catalog) as catalog:
        catalog.index(lake)
        from_lake = run_study(plan, source=lake_source(lake, catalog.query, plan))
        starts = catalog.query("SELECT session_id, epoch_ns(started_at) AS ns FROM sessions ORDER BY started_at").rows
    in_memory = run_study(plan)
    assert [(r.inputs, r.month, r.cc, r.rmse_cm) for r in from_lake.results] == \
        [(r.inputs, r.month, r.cc, r.rmse_cm) for r in in_memory.results]
    # The lake holds the rounds two months apart, as the catalog's drift views count months.
    assert [sid for sid, _ in starts] == ["study-B-I-t1-m0", "study-B-I-t1-m2"]
    assert (starts[1][1] - starts[0][1]) / (2_629_746 * 10**9) == pytest.approx(2.0, abs=0.01)
