"""Trainers and the registry as real processes on real Zenoh.

Every process starts through the real CLI (``python -m services.cli lake serve | trainer | retrain | ...``)
on a lake of synthetic sessions recorded in-process (:mod:`tests.integration.registry_lake`).  The tests
wait on events (log lines, liveliness tokens, announcements, job updates), never on fixed sleeps:

* drift detected by a trainer on its own -> a job -> a better candidate promoted and announced;
* drift -> a job whose candidate is worse -> refused, the current model stays;
* two trainers share jobs handed out by the owner, never running one twice; a failed job leaves the
  current model in place; the same job offered to both trainers at once is taken by exactly one;
* a decoder started later fetches its subject's current model, and hot-swaps on a promotion.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from shared import keys, messages
from shared.service import ZenohSettings, open_session, wait_for_services
from storage.catalog import Catalog
from storage.lake import Lake
from storage.registry import Registry
from storage.registry.client import RegistryClient
from tests.integration.registry_lake import WEAK, fit_on, make_lake
from tests.helpers import LogProc, free_port

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def procs():
    started: list[LogProc] = []

    def start(*args: str) -> LogProc:
        proc = LogProc.neurogaze(*args)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.stop()


@pytest.fixture
def bus():
    """(site, endpoint) and an opener of client sessions, all closed at the end."""
    sessions: list[Any] = []
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def connect() -> Any:
        s = open_session(ZenohSettings(mode="peer", connect=(endpoint,)))
        sessions.append(s)
        return s

    yield f"t{os.getpid()}", endpoint, connect
    for s in sessions:
        s.close()


def start_owner(procs: Any, lake: Path, site: str, endpoint: str, *extra: str) -> LogProc:
    owner = procs("lake", "serve", "--lake", str(lake), "--site", site, "--listen", endpoint, *extra)
    owner.wait_for("ready")
    return owner


def start_trainer(procs: Any, lake: Path, site: str, endpoint: str, name: str, *extra: str) -> LogProc:
    trainer = procs("trainer", "--lake", str(lake), "--site", site, "--connect", endpoint, "--name", name,
                    "--schedule", "", "--check-interval", "0.5", *extra)
    trainer.wait_for("ready")
    return trainer


def prepared_lake(tmp_path: Path, current: dict[str, Any] | None, trained_on: str = "B-m0",
                  subjects: tuple[str, ...] = ("B",)) -> tuple[Path, str | None]:
    """A lake of ``subjects`` (B-m0, B-m2, ...) with, if ``current`` is given, B's model fitted on
    ``trained_on`` with those hyper-parameters registered and promoted; returns (root, its version)."""
    lake = make_lake(tmp_path / "lake", subjects)
    version = None
    if current is not None:
        with Catalog(lake.catalog) as catalog:
            reg = Registry(catalog, lake)
            entry = reg.register(fit_on(reg, lake, "B", trained_on, current), subject="B", training_sessions=[trained_on])
            reg.promote(entry.model_version, reason="the lab's first model")
            version = entry.model_version
            reg.close()
    return lake.root, version


def wait_for_checks(session: Any, site: str, trainer: str, more: int, timeout: float = 60.0) -> None:
    """Wait until ``trainer`` has finished ``more`` further rounds of checks (its health counter)."""
    from shared.service import query_health

    def checks() -> float:
        return {c.name: c.value for c in query_health(session, site, trainer).counters}.get("checks", 0)

    target = checks() + more
    deadline = time.monotonic() + timeout
    while checks() < target:
        assert time.monotonic() < deadline, f"{trainer} did not run {more} more checks in {timeout:g} s"
        time.sleep(0.2)  # polling a counter that moves every 0.5 s: the event itself is the count


def wait_for_owner_to_see(client: RegistryClient, trainers: set[str], timeout: float = 30.0) -> None:
    """Wait until the owner's dispatcher knows these trainers (their liveliness tokens reached it)."""
    deadline = time.monotonic() + timeout
    while not trainers <= set(client.status()["trainers"]):
        assert time.monotonic() < deadline, f"the owner does not see {sorted(trainers)}: {client.status()}"
        time.sleep(0.1)


class Announcements:
    """Collects model announcements on a site."""

    def __init__(self, session: Any, site: str) -> None:
        self.queue: queue.Queue[Any] = queue.Queue()
        self.sub = session.declare_subscriber(
            keys.model_announce(site), lambda s: self.queue.put(messages.decode(messages.ModelAnnouncement, s.payload.to_bytes())))

    def next(self, timeout: float) -> Any:
        return self.queue.get(timeout=timeout)


def finished_jobs(session: Any, site: str) -> queue.Queue[dict[str, Any]]:
    """A queue of every job update that says the job ended."""
    out: queue.Queue[dict[str, Any]] = queue.Queue()

    def on_update(sample: Any) -> None:
        job = json.loads(sample.payload.to_bytes())
        if job["state"] in ("done", "failed"):
            out.put(job)

    session.declare_subscriber(keys.job_updates(site), on_update)
    return out


def test_drift_triggers_a_job_whose_better_candidate_is_promoted_and_announced(procs, bus, tmp_path):
    site, endpoint, connect = bus
    lake, weak = prepared_lake(tmp_path, WEAK)  # B's current model keeps one component: it scores low on B-m2
    start_owner(procs, lake, site, endpoint)
    session = connect()
    client = RegistryClient(session, site)
    assert client.wait(20)
    announced = Announcements(session, site)
    ended = finished_jobs(session, site)
    wait_for_services(session, site, ["catalog"], 20)
    # The paper's causal targets, unled: on this lake's two 20 s calibrations B's zero-phase candidate fails
    # the acceptance rule, which this test is not about; and a led one decodes ahead of the low-passed
    # reference the trainer scores against, so its CC there may stay under the drift threshold.
    trainer = start_trainer(procs, lake, site, endpoint, "trainer-a", "--subject", "B", "--set", "trainer.drift_cc=0.7",
                            "--set", 'trainer.hyperparameters={"targets": "causal", "lead": "fixed"}')
    job = ended.get(timeout=120)
    assert job["state"] == "done" and job["trigger_kind"] == "drift" and job["trainer"] == "trainer-a", job
    assert job["outcome"] == "promoted", job
    assert job["candidate_cc"] > job["current_cc"] + 0.05  # judged on the same held-out test phases
    assert job["current_version"] == weak and job["training_sessions"] == ["B-m2"]
    assert sorted(job["holdout_sessions"]) == ["B-m0", "B-m2"]
    msg = announced.next(timeout=30)
    assert msg.model_version == job["candidate_version"] and msg.subject == "B"
    current = client.current("B", "eeg")
    assert current is not None and current.model_version == job["candidate_version"]
    assert current.validation_cc == pytest.approx(job["candidate_cc"]) and current.source == "trainer"
    # model/current answers with the new model, asked for the subject or (as a restarted decoder asks) not.
    for selector in (f"{keys.model_current(site)}?subject=B", keys.model_current(site)):
        replies = [r.ok for r in session.get(selector, timeout=10) if r.ok is not None]
        assert [messages.decode(messages.ModelAnnouncement, r.payload.to_bytes()).model_version for r in replies] == \
            [job["candidate_version"]]
    log = client.job_log(job["job_id"])
    assert any("promote" in line["message"] for line in log) and sum("running on" in l["message"] for l in log) == 1
    # The drift the job answered is not answered twice: three more rounds of checks submit nothing.
    assert trainer.wait_for("job ended")["outcome"] == "promoted"
    wait_for_checks(session, site, "trainer-a", 3)
    assert [j.job_id for j in client.jobs("B")] == [job["job_id"]]


def test_drift_job_with_a_worse_candidate_is_refused_and_the_current_model_stays(procs, bus, tmp_path):
    site, endpoint, connect = bus
    lake, good = prepared_lake(tmp_path, {}, trained_on="B-m2")  # the paper's defaults, on the newest session
    start_owner(procs, lake, site, endpoint)
    session = connect()
    client = RegistryClient(session, site)
    assert client.wait(20)
    ended = finished_jobs(session, site)
    wait_for_services(session, site, ["catalog"], 20)
    # A drift threshold no model reaches, and a trainer whose fit keeps one component: its candidate is worse.
    start_trainer(procs, lake, site, endpoint, "trainer-a", "--subject", "B", "--set", "trainer.drift_cc=0.99",
                  "--set", f"trainer.hyperparameters={json.dumps(WEAK)}")
    job = ended.get(timeout=120)
    assert job["state"] == "done" and job["trigger_kind"] == "drift" and job["outcome"] == "refused", job
    assert job["candidate_cc"] < job["current_cc"]
    current = client.current("B", "eeg")
    assert current is not None and current.model_version == good
    candidate = client.model(job["candidate_version"])  # registered all the same, with its validation
    assert candidate.source == "trainer" and candidate.job_id == job["job_id"]
    assert candidate.hyperparameters["variance"] == WEAK["variance"]
    assert [p.model_version for p in client.promotions("B")] == [good]


def test_two_trainers_share_jobs_and_never_run_one_twice(procs, bus, tmp_path):
    site, endpoint, connect = bus
    lake, _ = prepared_lake(tmp_path, None, subjects=("B", "C"))
    start_owner(procs, lake, site, endpoint)
    session = connect()
    client = RegistryClient(session, site)
    assert client.wait(20)
    # They watch no subject of this lake: every job here is a request.
    trainers = [start_trainer(procs, lake, site, endpoint, name, "--subject", "Q") for name in ("trainer-a", "trainer-b")]
    wait_for_services(session, site, ["catalog", "trainer-a", "trainer-b"], 30)
    wait_for_owner_to_see(client, {"trainer-a", "trainer-b"})
    # Requests at once: two subjects with sessions (real fits, one asked for from the CLI), one without any
    # session; then one asking to train on a session that does not exist.  The last two fail, cleanly.
    # (B's job with the paper's causal targets, a hyper-parameter from the CLI: fitted on this lake's two
    # 20 s calibrations, its zero-phase candidate fails the acceptance rule, which this test is not about)
    retrain_cli = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "retrain", "--subject", "B", "--site", site, "--connect", endpoint, "--json",
         "--set-hyper", "targets=causal"],
        cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env={k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")})
    ids = {}
    for name, subject, params in (("C", "C", {}), ("Z", "Z", {}), ("C-bad", "C", {"sessions": ["nope"]})):
        if name == "C-bad":  # one job per subject at a time: C's second job once its first has ended
            client.wait_job(ids["C"], 120)
        out = client.call("retrain", subject=subject, inputs="eeg", reason="test", requested_by="test", parameters=params)
        assert out["created"], out
        ids[name] = out["job"]["job_id"]
    out, err = retrain_cli.communicate(timeout=180)
    assert retrain_cli.returncode == 0, err
    cli_job = json.loads(out.strip().splitlines()[-1])
    ids["B"] = cli_job["job_id"]
    jobs = {name: client.wait_job(job_id, 120) for name, job_id in ids.items()}
    assert cli_job["state"] == "done" and cli_job["outcome"] == "promoted"
    assert jobs["C"].state == "done" and jobs["C"].outcome == "promoted"
    assert jobs["Z"].state == "failed" and "subject Z" in jobs["Z"].error
    assert jobs["C-bad"].state == "failed" and "nope" in jobs["C-bad"].error
    assert client.current("C", "eeg").model_version == jobs["C"].candidate_version  # the failed job changed nothing
    assert client.current("Z", "eeg") is None
    for name, job in jobs.items():
        log = client.job_log(job.job_id)
        runs = [line["message"] for line in log if line["message"].startswith("running on")]
        assert runs == [f"running on {job.trainer}"], (name, log)
    assert {j.trainer for j in jobs.values()} == {"trainer-a", "trainer-b"}  # the work was shared
    # Each trainer's health counts exactly the jobs the registry says it ran.
    from shared.service import query_health

    accepted = {}
    for name in ("trainer-a", "trainer-b"):
        counters = {c.name: c.value for c in query_health(session, site, name).counters}
        accepted[name] = counters.get("jobs_accepted", 0)
    assert accepted == {n: sum(j.trainer == n for j in jobs.values()) for n in accepted}
    for t in trainers:
        assert t.stop() == 0


def test_one_job_offered_to_both_trainers_at_once_is_taken_by_exactly_one(procs, bus, tmp_path):
    site, endpoint, connect = bus
    lake, _ = prepared_lake(tmp_path, None)
    # No dispatcher: the test offers jobs itself, to both trainers at the same moment.
    start_owner(procs, lake, site, endpoint, "--set", "registry.dispatch=false")
    session = connect()
    client = RegistryClient(session, site)
    assert client.wait(20)
    for name in ("trainer-a", "trainer-b"):
        start_trainer(procs, lake, site, endpoint, name)
    wait_for_services(session, site, ["trainer-a", "trainer-b"], 30)
    for subject in ("Y1", "Y2", "Y3"):  # subjects without sessions: each job fails at once, freeing its trainer
        job, created = client.submit(subject, "eeg", "request", "race", requested_by="test")
        assert created
        answers: dict[str, Any] = {}
        go = threading.Barrier(2)

        def offer(name: str) -> None:
            go.wait()
            payload = json.dumps({"job": job.to_dict()}).encode()
            for reply in session.get(keys.trainer_job(site, name), payload=payload, timeout=30):
                if reply.ok is not None:
                    answers[name] = json.loads(reply.ok.payload.to_bytes())

        threads = [threading.Thread(target=offer, args=(n,)) for n in ("trainer-a", "trainer-b")]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert sorted(a["accepted"] for a in answers.values()) == [False, True], answers
        refused = next(a for a in answers.values() if not a["accepted"])
        assert refused["reason"] in ("taken", "busy")
        ended = client.wait_job(job.job_id, 60)
        winner = next(n for n, a in answers.items() if a["accepted"])
        assert ended.state == "failed" and ended.trainer == winner
        assert [l["message"] for l in client.job_log(job.job_id) if l["message"].startswith("running on")] == \
            [f"running on {winner}"]


def test_a_decoder_started_later_fetches_its_subjects_model_and_hot_swaps_on_promotion(procs, bus, tmp_path):
    site, endpoint, connect = bus
    lake, first = prepared_lake(tmp_path, {}, trained_on="B-m0")
    view = Lake(lake)
    with Catalog(view.catalog) as catalog:
        reg = Registry(catalog, view)
        second = reg.register(fit_on(reg, view, "B", "B-m2", {}), subject="B", training_sessions=["B-m2"]).model_version
        reg.close()
    start_owner(procs, lake, site, endpoint)
    session = connect()
    client = RegistryClient(session, site)
    assert client.wait(20)
    common = ("--site", site, "--connect", endpoint)
    procs("acquisition", *common, "--set", "acquisition.subject=B", "--set", "acquisition.experiment=I")
    procs("preprocessing", *common)
    procs("decoder", *common)
    positions: queue.Queue[str] = queue.Queue()
    session.declare_subscriber(keys.decoder_position(site),
                               lambda s: positions.put(messages.decode(messages.DecodedPosition, s.payload.to_bytes()).model_version))
    wait_for_services(session, site, ["acquisition", "preprocessing", "decoder"], 60)

    def decoded_with(version: str, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            try:
                v = positions.get(timeout=1.0)
            except queue.Empty:
                continue
            if v == version:
                seen += 1
                if seen >= 250:  # half a second of samples decoded with it
                    return seen
        raise AssertionError(f"no positions decoded with {version} within {timeout:g} s")

    # Nobody announced anything: the services asked model/current at start and got B's current model.
    decoded_with(first, 90)
    promotion = client.call("promote", version=second, reason="test: hot swap")
    assert promotion["announced"] and promotion["previous_version"] == first
    decoded_with(second, 60)

