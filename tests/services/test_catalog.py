"""The catalog service's answer to ``model/current``, in-process on a real Zenoh session on loopback.

The registry owner (services.catalog.registry) and a session's fallback queryable
(shared.live.current_model) run in this process, each in its own :class:`shared.service.Service`,
around a Zenoh router listening on a free loopback port (no mock of Zenoh); the registry is a real
DuckDB catalog.  What is checked: ``model/current`` has one answer at a time, the catalog's while it
is up (the live session's announced model, else the registry's current one), the session's while no
catalog is; and a catalog started mid-session takes over with the session's model.
"""

from __future__ import annotations

import time
from typing import Any

import pytest

from services.catalog.registry import RegistryOwner, SiteModelState
from shared import keys, messages
from shared.live.current_model import CurrentModelFallback
from shared.model_file import dumps_model
from shared.service import Service, ZenohSettings, load_config, open_session
from storage.catalog import Catalog
from storage.lake import Lake
from storage.registry import Registry
from tests.helpers import free_port
from tests.storage.lake_helpers import fitted_model

SITE = "cat"
E = messages.EventKind


def announcement(version: str, session_id: str = "", subject: str = "B") -> Any:
    msg = messages.ModelAnnouncement(model_version=version, subject=subject)
    msg.header.session_id = session_id
    return msg


def test_site_state_keeps_the_live_sessions_model_and_decides_what_is_announced():
    state = SiteModelState()
    assert state.session_model is None and state.announces_for("B")  # nothing known yet
    state.on_event(E.SESSION_START, "s1", "A")
    assert state.active_subject == "A" and not state.announces_for("B") and state.announces_for("A")
    assert state.session_model is None  # no model announced yet: the registry's answers
    state.on_announcement(announcement("m1", "s1"), own=False)  # the session announced its own calibrated model
    assert state.session_model.model_version == "m1"
    state.on_announcement(announcement("p1", "s1"), own=True)  # a promotion of ours is not the session's
    assert state.session_model.model_version == "m1"
    state.on_event(E.SESSION_END, "s1", "")
    assert state.session_model is None and state.active_subject == "A"
    # An announcement delivered just before its SESSION_START (two keys, two threads) still counts.
    state.on_announcement(announcement("m2", "s2"), own=False)
    state.on_event(E.SESSION_START, "s2", "B")
    assert state.session_model.model_version == "m2"
    state.on_event(E.SESSION_START, "s3", "B")
    assert state.session_model is None
    # An owner started mid-session adopts the session that answered model/current.
    late = SiteModelState()
    late.on_session_answer(announcement("m4", "s4", subject="C"))
    assert late.live_session == "s4" and late.session_model.model_version == "m4" and late.active_subject == "C"
    late.on_event(E.SESSION_END, "s4", "")
    assert late.session_model is None


@pytest.fixture
def bus():
    """The endpoint of a Zenoh router on loopback, and a config maker for in-process services."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohSettings(mode="router", listen=(endpoint,), multicast_scouting="off"))

    def config() -> Any:
        return load_config(overrides={"site": SITE, "zenoh.mode": "peer", "zenoh.connect": [endpoint],
                                      "zenoh.listen": ["tcp/127.0.0.1:0"], "zenoh.multicast_scouting": "off",
                                      "registry.dispatch": False}, environ={})

    yield config
    router.close()


@pytest.fixture
def registry(tmp_path):
    """A registry whose current model of B is ``current`` (its version is ``registry.promoted``)."""
    lake = Lake(tmp_path / "lake")
    catalog = Catalog(lake.catalog)
    reg = Registry(catalog, lake)
    entry = reg.register(dumps_model(fitted_model()).encode(), subject="B")
    reg.promote(entry.model_version, reason="the lab's first model")
    reg.promoted = entry.model_version
    yield reg
    reg.close()
    catalog.close()


def answers(session: Any, selector: str) -> list[str]:
    """The model versions every reply to ``selector`` names."""
    out = []
    for reply in session.get(selector, timeout=5.0):
        if reply.ok is not None:
            out.append(messages.decode(messages.ModelAnnouncement, reply.ok.payload.to_bytes()).model_version)
    return out


def eventually(fn: Any, expected: Any, timeout: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = fn()
        if got == expected or time.monotonic() > deadline:
            return got
        time.sleep(0.05)


def start_catalog(config: Any, registry: Registry) -> tuple[Service, RegistryOwner]:
    svc = Service(keys.CATALOG_SERVICE, config, handle_signals=False).start()
    owner = RegistryOwner(svc, registry, dispatch=False)
    svc.ready()
    return svc, owner


def stop_catalog(svc: Service, owner: RegistryOwner) -> None:
    owner.close()
    svc.close()


def test_the_catalog_is_the_one_answer_while_it_is_up(bus, registry):
    catalog, owner = start_catalog(bus(), registry)
    with Service("session", bus(), handle_signals=False) as session:
        events = session.publisher(keys.session_events(SITE), messages.SessionEvent)
        announce = session.publisher(keys.model_announce(SITE), messages.ModelAnnouncement)
        fallback = CurrentModelFallback(session.session, SITE)
        try:
            assert eventually(lambda: fallback.catalog_up, True)
            current = keys.model_current(SITE)
            # No live session: the registry's current model of the active subject.
            assert eventually(lambda: answers(session.session, current), [registry.promoted])
            start = messages.SessionEvent(kind=E.SESSION_START, subject="B")
            start.header.session_id = "s1"
            events.put(start)
            msg = announcement("sessionmodel01", "s1")
            fallback.set(msg)
            announce.put(msg)
            # The session's model, answered by the catalog alone (the session's queryable is silent).
            assert eventually(lambda: answers(session.session, current), ["sessionmodel01"])
            # Asked for the subject: the registry's current model, still one answer.
            assert answers(session.session, f"{current}?subject=B") == [registry.promoted]
            end = messages.SessionEvent(kind=E.SESSION_END)
            end.header.session_id = "s1"
            events.put(end)
            assert eventually(lambda: answers(session.session, current), [registry.promoted])
        finally:
            fallback.close()
            stop_catalog(catalog, owner)


def test_without_a_catalog_the_session_answers_and_a_catalog_started_mid_session_takes_over(bus, registry):
    with Service("session", bus(), handle_signals=False) as session:
        fallback = CurrentModelFallback(session.session, SITE)
        current = keys.model_current(SITE)
        try:
            assert answers(session.session, current) == []  # no model yet, no catalog: nobody answers
            fallback.set(announcement("sessionmodel02", "s2"))
            assert answers(session.session, current) == ["sessionmodel02"]  # a restarted decoder gets it
            catalog, owner = start_catalog(bus(), registry)  # it missed the session's start
            try:
                assert owner.state.live_session == "s2"  # asked model/current before its token appeared
                assert eventually(lambda: fallback.catalog_up, True)
                assert answers(session.session, current) == ["sessionmodel02"]  # the catalog's answer only
            finally:
                stop_catalog(catalog, owner)
            assert eventually(lambda: fallback.catalog_up, False) is False
            assert eventually(lambda: answers(session.session, current), ["sessionmodel02"])  # the session again
        finally:
            fallback.close()
