"""The model registry in a real DuckDB catalog: models, promotions, jobs, scores, and the model files."""

from __future__ import annotations

import json
import threading

import pytest

from shared import messages
from shared.live.models import model_from_announcement, model_version
from shared.model_file import dumps_model
from storage.catalog import Catalog, ReadOnlyError
from storage.lake import Lake
from storage.registry import PromotionConflict, Registry, RegistryError, mean_metrics, model_announcement
from tests.storage.lake_helpers import fitted_model



@pytest.fixture
def registry(tmp_path):
    lake = Lake(tmp_path / "lake")
    catalog = Catalog(lake.catalog)
    reg = Registry(catalog, lake)
    yield reg
    reg.close()
    catalog.close()


def model_bytes(seed: int = 0) -> bytes:
    """A real model file; ``seed`` changes its provenance, hence its bytes and version."""
    model = fitted_model()
    model.provenance = {**model.provenance, "variant": seed}
    return dumps_model(model).encode()


VALIDATION = mean_metrics([{"cc": {"x": 0.8, "y": 0.7, "z": 0.6}, "rmse_cm": {"x": 3.0, "y": 4.0, "z": 5.0}},
                           {"cc": {"x": 0.6, "y": 0.5, "z": 0.4}, "rmse_cm": {"x": 5.0, "y": 6.0, "z": 7.0}}])


def test_mean_metrics_averages_trials_then_axes():
    assert VALIDATION["cc"] == pytest.approx({"x": 0.7, "y": 0.6, "z": 0.5})
    assert VALIDATION["cc_mean"] == pytest.approx(0.6) and VALIDATION["rmse_cm_mean"] == pytest.approx(5.0)
    assert VALIDATION["trials"] == 2


def test_a_registered_model_keeps_its_bytes_version_and_provenance(registry):
    payload = model_bytes()
    entry = registry.register(payload, subject="B", training_sessions=["s1", "s2"], validation_sessions=["s3"],
                              validation=VALIDATION, hyperparameters={"order": 3}, source="manual")
    assert entry.model_version == model_version(payload)  # the version the bus uses
    assert entry.inputs == "eeg" and entry.model_order == 3 and entry.channels
    assert entry.training_sessions == ["s1", "s2"] and entry.validation_sessions == ["s3"]
    assert entry.validation_cc == pytest.approx(0.6) and entry.validation_rmse_m == pytest.approx(0.05)
    assert entry.hyperparameters == {"order": 3} and entry.trained_ns is not None
    assert registry.model_bytes(entry.model_version) == payload
    assert (registry.lake.root / entry.file).read_bytes() == payload
    assert registry.model(entry.model_version[:8]).model_version == entry.model_version  # a unique prefix is enough
    again = registry.register(payload, subject="B")  # registering twice is harmless
    assert again.model_version == entry.model_version and len(registry.models()) == 1
    with pytest.raises(RegistryError, match="already registered for subject 'B'"):
        registry.register(payload, subject="C")
    rows = registry.sql("SELECT subject, inputs, training_sessions FROM registry_models").records()
    assert rows == [{"subject": "B", "inputs": "eeg", "training_sessions": ["s1", "s2"]}]


def test_bad_registrations_are_clear_errors(registry):
    with pytest.raises(RegistryError, match="not a neurogaze model"):
        registry.register(json.dumps({"format": "other"}), subject="B")
    with pytest.raises(RegistryError, match="subject must be"):
        registry.register(model_bytes(), subject="../etc")
    with pytest.raises(RegistryError, match="no model 'abcdef12'"):
        registry.model("abcdef12")


def test_promotions_make_the_current_model_with_history_and_compare_and_set(registry):
    a = registry.register(model_bytes(1), subject="B")
    b = registry.register(model_bytes(2), subject="B")
    assert registry.current("B") is None
    p1 = registry.promote(a.model_version, reason="first")
    assert p1.seq == 1 and p1.previous_version is None and registry.current("B").model_version == a.model_version
    assert not registry.promote(a.model_version, reason="again").changed  # already current: nothing written
    with pytest.raises(PromotionConflict, match="is now"):
        registry.promote(b.model_version, reason="job", expected_current=None)  # the job compared with no model
    p2 = registry.promote(b.model_version, reason="better", job_id="j1", expected_current=a.model_version)
    assert p2.seq == 2 and p2.previous_version == a.model_version
    assert registry.current("B").model_version == b.model_version
    assert [p.model_version for p in registry.promotions("B")] == [a.model_version, b.model_version]
    assert registry.current("B", "emg") is None and registry.currents() == [("B", "eeg", b.model_version)]
    lines = (registry.models_root / "promotions.jsonl").read_text().splitlines()
    assert [json.loads(line)["model_version"] for line in lines] == [a.model_version, b.model_version]


def test_a_rebuilt_catalog_gets_models_and_promotions_back_from_the_files(tmp_path):
    lake = Lake(tmp_path / "lake")
    with Catalog(lake.catalog) as catalog:
        reg = Registry(catalog, lake)
        a = reg.register(model_bytes(1), subject="B", validation=VALIDATION)
        reg.promote(a.model_version, reason="first")
        reg.close()
        catalog.index(lake, rebuild=True)  # `lake index --rebuild` leaves the registry alone
        assert Registry(catalog, lake).current("B").model_version == a.model_version
    lake.catalog.unlink()  # the catalog is derived data
    with Catalog(lake.catalog) as catalog:
        reg = Registry(catalog, lake)
        assert reg.current("B") is None
        assert reg.sync_from_files() == {"models": 1, "promotions": 1}
        assert reg.current("B").model_version == a.model_version
        assert reg.model(a.model_version).validation_cc == pytest.approx(0.6)
        assert reg.sync_from_files() == {"models": 0, "promotions": 0}
        reg.close()


def test_a_read_only_catalog_lists_but_does_not_write(tmp_path):
    lake = Lake(tmp_path / "lake")
    with Catalog(lake.catalog) as catalog:
        Registry(catalog, lake).register(model_bytes(), subject="B")
    with Catalog(lake.catalog, read_only=True) as catalog:
        reg = Registry(catalog, lake)
        assert len(reg.models("B")) == 1
        with pytest.raises(ReadOnlyError, match="through the catalog owner"):
            reg.register(model_bytes(5), subject="B")
        reg.close()


def test_jobs_go_queued_running_done_once_each_with_their_log(registry):
    job, created = registry.submit("B", "eeg", "request", "by hand", requested_by="me", parameters={"force": True})
    assert created and job.state == "queued" and job.parameters == {"force": True}
    same, created = registry.submit("B", "eeg", "drift", "drifted", requested_by="trainer-a", dedupe_key="drift:x")
    assert not created and same.job_id == job.job_id  # one active job per subject and inputs
    other, created = registry.submit("B", "emg", "schedule", "slot", requested_by="trainer-a", dedupe_key="schedule:1")
    assert created
    # Many trainers claiming one job at once: exactly one gets it.
    winners = []
    barrier = threading.Barrier(8)

    def claim(name: str) -> None:
        barrier.wait()
        got = registry.claim(job.job_id, name)
        if got is not None:
            winners.append(got.trainer)

    threads = [threading.Thread(target=claim, args=(f"trainer-{i}",)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(winners) == 1
    running = registry.job(job.job_id)
    assert running.state == "running" and running.trainer == winners[0] and running.started_ns is not None
    with pytest.raises(RegistryError, match="runs on"):
        registry.finish(job.job_id, "done", trainer="someone-else", outcome="refused")
    with pytest.raises(RegistryError, match="outcome is one of"):
        registry.finish(job.job_id, "done", trainer=winners[0], outcome="great")
    done = registry.finish(job.job_id, "done", trainer=winners[0], outcome="refused", current_cc=0.7, candidate_cc=0.6,
                           training_sessions=["s2"], holdout_sessions=["s1", "s2"], detail={"decision": "worse"})
    assert done.state == "done" and done.seconds is not None and done.seconds >= 0 and done.holdout_sessions == ["s1", "s2"]
    with pytest.raises(RegistryError, match="already ended"):
        registry.finish(job.job_id, "failed", error="late")
    assert registry.claim(job.job_id, "trainer-late") is None
    log = [line["message"] for line in registry.job_log(job.job_id)]
    assert log[0].startswith("queued (request)") and log[1] == f"running on {winners[0]}" and log[-1] == "done: refused"
    # A dedupe key is honoured after the job ended too: one job per schedule slot, ever.
    registry.claim(other.job_id, "trainer-a")
    registry.finish(other.job_id, "failed", trainer="trainer-a", error="no data")
    again, created = registry.submit("B", "emg", "schedule", "slot", requested_by="trainer-b", dedupe_key="schedule:1")
    assert not created and again.job_id == other.job_id and again.state == "failed"
    assert [j.job_id for j in registry.jobs(state="failed")] == [other.job_id]
    with pytest.raises(RegistryError, match="trigger must be"):
        registry.submit("B", "eeg", "whim", "x", requested_by="me")


def test_a_lost_trainer_fails_its_running_jobs(registry):
    job, _ = registry.submit("B", "eeg", "request", "x", requested_by="me")
    registry.claim(job.job_id, "trainer-a")
    assert registry.fail_running("trainer-a", "trainer-a went away") == [job.job_id]
    failed = registry.job(job.job_id)
    assert failed.state == "failed" and failed.error == "trainer-a went away"


def test_scores_are_stored_and_read_with_live_evaluations(registry):
    n = registry.record_scores([{"model_version": "v1", "session_id": "s1", "phase": "test", "trial": 1, "axis": ax,
                                 "cc": 0.5, "rmse_m": 0.05} for ax in "xyz"], role="monitor")
    assert n == 3
    rows = registry.sql("SELECT model_version, role, count(*) AS n FROM model_scores GROUP BY ALL").records()
    assert rows == [{"model_version": "v1", "role": "monitor", "n": 3}]
    with pytest.raises(RegistryError, match="role is one of"):
        registry.record_scores([], role="guess")


def test_an_announcement_carries_the_registered_bytes_unchanged(registry):
    payload = model_bytes()
    entry = registry.register(payload, subject="B")
    msg = model_announcement(registry.model_bytes(entry.model_version), subject="B", trained_on_session="s1")
    model, version = model_from_announcement(messages.decode(messages.ModelAnnouncement, messages.encode(msg)))
    assert version == entry.model_version and bytes(msg.model) == payload and model.system.order == entry.model_order
