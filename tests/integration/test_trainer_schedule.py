"""The trainer's schedule and decisions, driven by an injectable clock (no waiting for 03:00).

:class:`services.trainer.core.TrainerCore` runs in-process against the real registry of a real
DuckDB catalog and a lake of synthetic sessions; only time is ours.
"""

from __future__ import annotations

from datetime import datetime, timezone

import pytest

from services.trainer.core import TrainerCore, TrainerOptions
from services.trainer.policy import CronSchedule, DriftPolicy, PromotionPolicy, drift_decision, promotion_decision
from storage.catalog import Catalog
from storage.registry import Registry
from tests.integration.registry_lake import add_session, fit_on, make_lake


class Clock:
    """Seconds since the epoch, moved by the test."""

    def __init__(self, when: datetime) -> None:
        self.now = when.timestamp()

    def __call__(self) -> float:
        return self.now

    def set(self, when: datetime) -> None:
        self.now = when.timestamp()


def utc(*args: int) -> datetime:
    return datetime(*args, tzinfo=timezone.utc)


def test_cron_slots_between_two_instants():
    weekly = CronSchedule("0 3 * * 1")  # Mondays 03:00 UTC
    sunday = utc(2026, 3, 1, 12).timestamp()
    assert weekly.due(sunday, sunday + 3600) == []
    assert weekly.due(sunday, utc(2026, 3, 2, 3).timestamp()) == [utc(2026, 3, 2, 3)]  # the slot itself is due
    assert weekly.due(sunday, utc(2026, 3, 16, 4).timestamp()) == [utc(2026, 3, 2, 3), utc(2026, 3, 9, 3), utc(2026, 3, 16, 3)]
    assert weekly.next_after(sunday) == utc(2026, 3, 2, 3)
    with pytest.raises(ValueError, match="not a cron expression"):
        CronSchedule("every monday")


def test_drift_and_promotion_decisions():
    policy = DriftPolicy(drift_cc=0.6, drift_margin=0.1)
    assert drift_decision(0.55, 0.8, policy).yes                       # below the threshold
    assert drift_decision(0.65, 0.8, policy).yes                       # more than the margin below its validation
    assert not drift_decision(0.75, 0.8, policy).yes
    assert not drift_decision(None, 0.8, policy).yes                   # nothing scored: nothing to say
    promote = PromotionPolicy(min_gain=0.01, min_cc=0.3)
    assert promotion_decision(0.80, 0.70, promote, has_current=True).yes
    assert not promotion_decision(0.705, 0.70, promote, has_current=True).yes   # within the noise
    assert not promotion_decision(0.60, 0.70, promote, has_current=True).yes    # worse
    assert not promotion_decision(float("nan"), 0.70, promote, has_current=True).yes
    assert promotion_decision(0.50, None, promote, has_current=False).yes       # a first model that works
    assert not promotion_decision(0.20, None, promote, has_current=False).yes


@pytest.fixture
def lake_registry(tmp_path):
    lake = make_lake(tmp_path / "lake")
    catalog = Catalog(lake.catalog)
    reg = Registry(catalog, lake)
    entry = reg.register(fit_on(reg, lake, "B", "B-m2"), subject="B", training_sessions=["B-m2"])
    reg.promote(entry.model_version, reason="the lab's first model")
    yield lake, catalog, reg, entry.model_version
    reg.close()
    catalog.close()


def test_the_schedule_fires_once_per_slot_however_many_trainers_watch(lake_registry):
    lake, catalog, reg, first = lake_registry
    clock = Clock(utc(2026, 3, 1, 23, 0))  # Sunday night
    # Drift is out of the way here (no CC is below -1): only the schedule submits.
    options = TrainerOptions(schedule="0 3 * * 1", drift=DriftPolicy(drift_cc=-1.0, drift_margin=2.0))
    a = TrainerCore("trainer-a", reg, lake, options, clock=clock)
    b = TrainerCore("trainer-b", reg, lake, options, clock=clock)
    assert a.watched() == [("B", "eeg")]  # every subject with a current model
    assert a.tick() == [] and b.tick() == []
    clock.set(utc(2026, 3, 2, 3, 0, 30))  # Monday, 30 s past the slot
    fired = a.tick()
    assert [(j.trigger_kind, j.subject, j.dedupe_key) for j in fired] == [("schedule", "B", "schedule:B:eeg:2026-03-02T03:00:00+00:00")]
    assert b.tick() == []  # the other trainer saw the same slot: one job between them
    assert a.tick() == []  # and the slot is not seen twice
    job = reg.claim(fired[0].job_id, "trainer-a")
    ended = a.run_job(job)
    # Nothing newer than the current model's training data: the job is done with nothing to do.
    assert ended.state == "done" and ended.outcome == "unchanged" and reg.current("B").model_version == first
    # A week later the lab has recorded a new session: the next slot retrains on it.
    add_session(lake, "B-m3", month=3.0, seed=13, day=91)
    catalog.index(lake)
    clock.set(utc(2026, 3, 9, 3, 1))
    fired = b.tick()
    assert [j.reason.split(" at ")[-1] for j in fired] == ["2026-03-09T03:00:00+00:00"]
    ended = b.run_job(reg.claim(fired[0].job_id, "trainer-b"))
    assert ended.state == "done" and ended.outcome in ("promoted", "refused") and ended.training_sessions == ["B-m3"]
    assert sorted(ended.holdout_sessions) == ["B-m2", "B-m3"]
    assert ended.candidate_cc is not None and ended.current_cc is not None
    expected = first if ended.outcome == "refused" else ended.candidate_version
    assert reg.current("B").model_version == expected
    assert (ended.outcome == "promoted") == (ended.candidate_cc >= ended.current_cc + options.promotion.min_gain)


def test_a_failed_job_leaves_the_current_model_and_says_why(lake_registry):
    lake, _, reg, first = lake_registry
    core = TrainerCore("trainer-a", reg, lake, TrainerOptions(), clock=Clock(utc(2026, 3, 1)))
    job, _ = reg.submit("B", "eeg", "request", "train on a session that is not there", requested_by="test",
                        parameters={"sessions": ["B-m9"]})
    ended = core.run_job(reg.claim(job.job_id, "trainer-a"))
    assert ended.state == "failed" and "B-m9" in ended.error
    assert reg.current("B").model_version == first
    job, _ = reg.submit("B", "eeg", "request", "an impossible fit", requested_by="test",
                        parameters={"hyperparameters": {"block_rows": 100000}})
    ended = core.run_job(reg.claim(job.job_id, "trainer-a"))
    assert ended.state == "failed" and "too short" in ended.error and reg.current("B").model_version == first
    assert len(reg.models("B")) == 1  # nothing was registered by the failed jobs


def test_a_runaway_candidate_is_refused_by_fits_rule_and_the_current_model_stays(lake_registry):
    """Issue 15: the trainer obeys the rule `fit` and `session` obey; a candidate it refuses ends the
    job as refused, not failed.  This lake's sessions decode well, so the rule here asks for more
    than any model of them gives (a held-out CC of 0.99)."""
    from shared.pipeline import AcceptanceRule

    lake, _, reg, first = lake_registry
    core = TrainerCore("trainer-a", reg, lake, TrainerOptions(acceptance=AcceptanceRule(min_cc=0.99)),
                       clock=Clock(utc(2026, 3, 1)))
    job, _ = reg.submit("B", "eeg", "request", "retrain on the newest session", requested_by="test",
                        parameters={"sessions": ["B-m2"]})
    ended = core.run_job(reg.claim(job.job_id, "trainer-a"))
    assert ended.state == "done" and ended.outcome == "refused", ended
    assert "model refused" in ended.detail["decision"] and "calibrate longer" in ended.detail["decision"]
    assert reg.current("B").model_version == first and len(reg.models("B")) == 1  # nothing registered
    assert any("model refused" in line["message"] for line in reg.job_log(job.job_id))


def test_trainer_options_refuse_bad_settings():
    from shared.service.config import load_config

    section = load_config().section("trainer")
    assert TrainerOptions.from_section(section).schedule == "0 3 * * 1"
    with pytest.raises(ValueError, match="not a cron expression"):
        TrainerOptions.from_section({**section, "schedule": "3am"})
    with pytest.raises(ValueError, match="JSON object"):
        TrainerOptions.from_section({**section, "hyperparameters": "order=3"})
    with pytest.raises(ValueError, match="unknown hyper-parameter"):
        TrainerOptions.from_section({**section, "hyperparameters": '{"colour": 3}'})
