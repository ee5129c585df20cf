"""The trainer's job offer/claim protocol (services.trainer.jobs.JobOffers) on a real Zenoh session.

Two Zenoh sessions on loopback inside the test (one listens on a free port, the other connects; no
mock of Zenoh) and the registry in-process over a real DuckDB catalog: the offers are the queries the
catalog owner's dispatcher sends, the claims the registry's compare-and-set.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import pytest

from services.trainer.jobs import OFFER_CAPACITY, JobOffers
from shared import keys
from shared.service import ServiceStats, ZenohSettings, open_session
from storage.catalog import Catalog
from storage.lake import Lake
from storage.registry import Registry
from tests.helpers import free_port

SITE = "jobs"
NAME = "trainer-a"


@pytest.fixture
def bus():
    """(trainer's session, owner's session) on loopback."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    trainer = open_session(ZenohSettings(mode="peer", listen=(endpoint,), multicast_scouting="off"))
    owner = open_session(ZenohSettings(mode="peer", connect=(endpoint,), multicast_scouting="off"))
    yield trainer, owner
    owner.close()
    trainer.close()


@pytest.fixture
def registry(tmp_path):
    lake = Lake(tmp_path / "lake")
    catalog = Catalog(lake.catalog)
    reg = Registry(catalog, lake)
    yield reg
    reg.close()
    catalog.close()


class GatedRun:
    """A job body that holds its slot until released, then ends the job as a trainer does."""

    def __init__(self, registry: Registry) -> None:
        self.registry = registry
        self.gate = threading.Event()
        self.started: list[str] = []

    def __call__(self, job: Any) -> Any:
        self.started.append(job.job_id)
        assert self.gate.wait(30)
        return self.registry.finish(job.job_id, "done", trainer=NAME, outcome="unchanged")


def submit(registry: Registry, subject: str) -> str:
    job, created = registry.submit(subject, "eeg", "request", "a test", requested_by="test")
    assert created
    return job.job_id


def offer(session: Any, payload: bytes, timeout: float = 10.0) -> dict[str, Any] | None:
    """What the trainer answers (None: no answer); retried until its queryable is seen."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.get(keys.trainer_job(SITE, NAME), payload=payload, timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        time.sleep(0.05)
    return None


def job_offer(job_id: str) -> bytes:
    return json.dumps({"job": {"job_id": job_id}}).encode()


def test_an_offer_is_claimed_run_on_a_slot_and_the_slot_freed(bus, registry):
    trainer_session, owner = bus
    run = GatedRun(registry)
    stats = ServiceStats(NAME)
    offers = JobOffers(trainer_session, SITE, NAME, registry, run, slots=1, stats=stats).start()
    try:
        first, second = submit(registry, "A"), submit(registry, "B")
        assert offer(owner, job_offer(first)) == {"accepted": True, "trainer": NAME}
        job = registry.job(first)
        assert job.state == "running" and job.trainer == NAME  # claimed before it said yes
        assert offers.running() == [first]
        # One slot: the second job is refused and stays queued at the owner.
        assert offer(owner, job_offer(second)) == {"accepted": False, "reason": "busy"}
        assert registry.job(second).state == "queued"
        run.gate.set()
        assert offers.wait_idle(30) and registry.job(first).state == "done"
        # The slot is free again: the second job is taken now.
        assert offer(owner, job_offer(second))["accepted"]
        assert offers.wait_idle(30) and registry.job(second).state == "done"
        counters = stats.snapshot()[1]
        assert counters["jobs_accepted"] == 2 and counters["jobs_refused_busy"] == 1 and counters["jobs_done"] == 2
    finally:
        run.gate.set()
        offers.stop()


def test_a_job_claimed_elsewhere_is_taken_and_a_bad_offer_refused(bus, registry):
    trainer_session, owner = bus
    run = GatedRun(registry)
    run.gate.set()
    offers = JobOffers(trainer_session, SITE, NAME, registry, run, slots=2).start()
    try:
        job_id = submit(registry, "A")
        assert registry.claim(job_id, "trainer-b") is not None  # another trainer was faster
        assert offer(owner, job_offer(job_id)) == {"accepted": False, "reason": "taken"}
        assert registry.job(job_id).trainer == "trainer-b" and run.started == []
        assert offer(owner, b"{}") == {"accepted": False, "reason": "no job in the offer"}
        assert offer(owner, b"not json")["reason"].startswith("error: ")
        assert offer(owner, job_offer("nosuchjob"))["reason"].startswith("error: ")  # the registry refused the claim
        # Refusals do not stop the worker: a good offer after them is served.
        good = submit(registry, "B")
        assert offer(owner, job_offer(good))["accepted"]
        assert offers.wait_idle(30) and registry.job(good).state == "done"
    finally:
        offers.stop()


def test_stop_fails_the_running_jobs_and_stops_answering(bus, registry):
    trainer_session, owner = bus
    run = GatedRun(registry)
    offers = JobOffers(trainer_session, SITE, NAME, registry, run).start()
    job_id = submit(registry, "A")
    assert offer(owner, job_offer(job_id))["accepted"]
    assert offers.stop("trainer-a stopped") == [job_id]
    job = registry.job(job_id)
    assert job.state == "failed" and job.error == "trainer-a stopped"
    assert offer(owner, job_offer(submit(registry, "B")), timeout=1.0) is None  # nobody answers now
    run.gate.set()  # the job's own end is refused (already failed), and counted as failed
    assert offers.wait_idle(30)


def test_the_offer_queue_is_bounded_and_names_are_checked(bus, registry):
    trainer_session, _ = bus
    assert 0 < OFFER_CAPACITY <= 1024
    with pytest.raises(ValueError, match="trainer-<suffix>"):
        JobOffers(trainer_session, SITE, "decoder", registry, lambda job: job)
    with pytest.raises(ValueError, match="at least one slot"):
        JobOffers(trainer_session, SITE, NAME, registry, lambda job: job, slots=0)
