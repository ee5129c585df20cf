"""Hostile clients against real routers running a host's rendered TLS + access-control configuration.

Two routers, each with its own host's configuration from :mod:`shared.security.policy` (the code
that rendered deploy/security): the robot host's and the compute host's, on loopback.  Certificates
come from :func:`shared.security.pki.issue_certificates` for the three-host layout, plus a rogue CA.

What must fail: a client without a certificate, with a rogue CA's certificate or over plain TCP
cannot connect at all; a client of the lab with the wrong role cannot command the robot nor read raw
EEG, and neither can a whole compromised host (its router's certificate).  Each refusal is checked
against a positive control in the same run (the right role gets through), and each "nothing
arrived" is checked only after a marker the attacker was allowed to send has arrived on the same
link (Zenoh delivers a link's messages in order), so no sleep decides it.

Stock clients hold back a put nobody they know of subscribes to (write-side filtering); every
attacker here is told of the subscriptions (publisher roles are, see shared/security/policy.py) and
its own publisher confirms it matched, so its puts were sent and the router's ingress filter stopped
them.  For reading, the ``knowing`` variants also accept the attackers' subscriptions (a declaration
only, never a permission to receive), so the router routes EEG towards them and its egress filter
alone stands in the way.
"""

from __future__ import annotations

import contextlib
import copy
import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from shared.security.layout import HostSpec, Layout
from shared.security.pki import issue_certificates
from shared.security.policy import render_router_config
from tests.security.bus import Inbox, Router, key, message, publisher, role_client, tls_client, wait_matching

HOSTS = (
    HostSpec("amplifier", ("127.0.0.2",), ("acquisition",)),
    HostSpec("compute", ("127.0.0.3",), ("preprocessing", "decoder", "session", "recorder", "catalog", "trainer",
                                         "liveview", "operator")),
    HostSpec("robot", ("127.0.0.4",), ("controller", "simulator")),
)
N = 20  # messages per sender
ALL = key("neurogaze/lab1/**")  # every stream of the site (what the recorder subscribes to)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs")
    issue_certificates(out, HOSTS, days=2)
    issue_certificates(out / "rogue", [HostSpec("robot", ("127.0.0.4",), ("controller",))], days=2,
                       ca_name="rogue CA")
    return out


def _know(config: dict, subject: str, messages_: list[str], flow: str, keys_: list[str]) -> dict:
    """``config`` with one more allow rule for ``subject`` (declarations only, see the module docstring)."""
    config = copy.deepcopy(config)
    acl = config["access_control"]
    rid = f"test-knows-{subject}-{len(acl['rules'])}"
    acl["rules"].append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages_,
                         "key_exprs": [key(k) for k in keys_]})
    for policy in acl["policies"]:
        if policy["subjects"] == [subject]:
            policy["rules"].append(rid)
    return config


def _router(certs: Path, tmp: Path, host: str, knowing: list[tuple] = ()) -> Router:
    port = _port()
    # The layout of deploy/README.md (the compute host is the hub); each router is tested alone, as its
    # host sees the others (the compute router's dialling finds nobody at the other hosts' addresses).
    layout = Layout(HOSTS, port=port, cert_dir=str(certs / "{host}"))
    config = render_router_config(layout, host)
    for args in knowing:
        config = _know(config, *args)
    return Router(f"router-{host}", config, tmp, f"tls/127.0.0.1:{port}")


@contextlib.contextmanager
def _lab(certs: Path, tmp: Path, host: str, knowing: list[tuple] = ()) -> Iterator[Callable[[str, str], zenoh.Session]]:
    """The router of ``host`` and a maker of role clients ``client(host, role)``; every client is
    closed and the router must stop cleanly afterwards."""
    router = _router(certs, tmp, host, knowing)
    sessions: list[zenoh.Session] = []

    def client(client_host: str, name: str) -> zenoh.Session:
        s = role_client(router.endpoint, certs / client_host, name)
        sessions.append(s)
        return s

    try:
        yield client
    finally:
        for s in sessions:
            s.close()
        assert router.stop() == 0


def test_no_lab_certificate_no_connection(certs, tmp_path):
    router = _router(certs, tmp_path, "robot")
    try:
        ok = role_client(router.endpoint, certs / "robot", "controller")  # the positive control
        ok.close()
        attempts = {
            "no client certificate": lambda: tls_client(router.endpoint, certs / "robot" / "ca.pem"),
            "a rogue CA's controller certificate": lambda: tls_client(
                router.endpoint, certs / "robot" / "ca.pem", certs / "rogue" / "robot" / "controller.pem",
                certs / "rogue" / "robot" / "controller.key"),
            "plain TCP": lambda: _tcp_client(router.endpoint.replace("tls/", "tcp/")),
        }
        for what, attempt in attempts.items():
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                s = attempt()
                s.close()  # not reached when refused; closes a session that wrongly opened
                pytest.fail(f"{what}: the router accepted the session")
    finally:
        assert router.stop() == 0


def _tcp_client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "3000")
    return zenoh.open(conf)


@pytest.mark.parametrize("knowing", [False, True], ids=["stock", "knowing"])
def test_only_the_controller_commands_the_robot(certs, tmp_path, knowing):
    extra = [("role-simulator", ["declare_subscriber"], "egress", ["robot/command"]),
             ("router-compute", ["declare_subscriber"], "egress", ["robot/command"])] if knowing else []
    with _lab(certs, tmp_path, "robot", extra) as client:
        arm = Inbox(client("robot", "simulator"), {key("robot/command"): None})
        # The compute host as the robot's router sees it: it may read everything the robot host sends.
        observer = Inbox(client("compute", "router"), {ALL: None})
        controller_session = client("robot", "controller")
        controller = publisher(controller_session, "robot/command")
        assert wait_matching(controller), "the controller is told of the arm's subscription"
        wrong_role = client("robot", "simulator")  # right host, wrong role
        compute_host = client("compute", "router")  # a compromised compute host
        attackers = {"simulator": (wrong_role, "robot/joint_state"), "router.compute": (compute_host, "decoder/position")}
        for tag, (session, marker) in attackers.items():
            pub = publisher(session, "robot/command")
            # Both are publishers, told of every subscription of the site: their clients do send.
            assert wait_matching(pub), f"{tag}: the attacker's client knows of the arm and sends"
            for i in range(N):
                pub.put(message("robot/command", f"attack {tag}", i))
            mark = publisher(session, marker)
            assert wait_matching(mark), f"{tag} is told of the observer's subscription to {marker}"
            mark.put(message(marker, f"marker {tag}"))
        for i in range(N):
            controller.put(message("robot/command", "legit", i))
        # Each attacker's marker came through on its own link, after its commands.
        assert observer.wait(lambda got: all((m, f"marker {t}") in got for t, (_, m) in attackers.items())), observer.got
        assert arm.wait(lambda got: sum(1 for g in got if g == ("robot/command", "legit")) == N), arm.got
        controller.put(message("robot/command", "final"))
        assert arm.wait(lambda got: ("robot/command", "final") in got)
        # The observer sees the controller's commands, so it would see an attacker's.
        assert observer.wait(lambda got: sum(1 for g in got if g == ("robot/command", "legit")) == N), observer.got
        for inbox in (arm, observer):
            attacks = {t for t in inbox.tags("robot/command") if t.startswith("attack")}
            assert not attacks, f"commands from {attacks} got through"


@pytest.mark.parametrize("knowing", [False, True], ids=["stock", "knowing"])
def test_raw_eeg_reaches_only_its_readers(certs, tmp_path, knowing):
    # Knowing: the router routes EEG towards the attackers (their subscriptions accepted); only its
    # egress filter stands in the way.
    extra = [("role-liveview", ["declare_subscriber"], "ingress", ["eeg/raw", "**"]),
             ("role-decoder", ["declare_subscriber"], "ingress", ["eeg/raw"]),
             ("router-robot", ["declare_subscriber"], "ingress", ["eeg/raw", "**"]),
             ("role-decoder", ["declare_subscriber"], "egress", ["eeg/raw"])] if knowing else []
    with _lab(certs, tmp_path, "compute", extra) as client:
        reader = Inbox(client("compute", "preprocessing"), {key("eeg/raw"): None})
        recorder = Inbox(client("compute", "recorder"), {ALL: None})
        display = Inbox(client("compute", "liveview"), {key("eeg/raw"): None, key("**"): None, key("**/info"): None,
                                                        key("eeg/info"): None})
        decoder_session = client("compute", "decoder")
        decoder = Inbox(decoder_session, {key("eeg/raw"): None, key("model/announce"): None})
        robot_host = Inbox(client("robot", "router"), {key("eeg/raw"): None, key("**"): None,
                                                       key("session/events"): None})
        # EEG arrives at the compute host from the amplifier host's router.
        amplifier = client("amplifier", "router")
        eeg = publisher(amplifier, "eeg/raw")
        assert wait_matching(eeg)
        for i in range(N):
            eeg.put(message("eeg/raw", "legit", i))
        info = publisher(amplifier, "eeg/info")
        assert wait_matching(info)
        info.put(message("eeg/info", "marker"))
        # A wrong role on the compute host tries to inject EEG too (from a session of its own, so that
        # its own local delivery does not count as receiving).
        injector = client("compute", "decoder")
        fake = publisher(injector, "eeg/raw")
        assert wait_matching(fake), "a publisher is told of the site's subscriptions, so it sends"
        for i in range(N):
            fake.put(message("eeg/raw", "attack decoder", i))
        mark = publisher(injector, "decoder/position")
        assert wait_matching(mark)
        mark.put(message("decoder/position", "marker decoder"))
        assert reader.wait(lambda got: sum(1 for g in got if g == ("eeg/raw", "legit")) == N), reader.got
        assert recorder.wait(lambda got: sum(1 for g in got if g == ("eeg/raw", "legit")) == N
                             and ("decoder/position", "marker decoder") in got), recorder.got
        assert display.wait(lambda got: ("eeg/info", "marker") in got), display.got
        # Markers for readers the amplifier cannot address: the session's events and announcements.
        session = client("compute", "session")
        for stream in ("session/events", "model/announce"):
            pub = publisher(session, stream)
            assert wait_matching(pub)
            pub.put(message(stream, "marker"))
        assert robot_host.wait(lambda got: ("session/events", "marker") in got), robot_host.got
        assert decoder.wait(lambda got: ("model/announce", "marker") in got), decoder.got
        for name, inbox in {"liveview": display, "decoder": decoder, "router.robot": robot_host}.items():
            assert not inbox.tags("eeg/raw"), f"{name} received raw EEG: {inbox.tags('eeg/raw')}"
        for name, inbox in {"preprocessing": reader, "recorder": recorder}.items():
            assert "attack decoder" not in inbox.tags("eeg/raw"), f"{name} received EEG injected by the decoder role"


def _ask(session: zenoh.Session, key_expr: str, timeout: float = 3.0) -> list[bytes]:
    """The replies to one query; the list is complete once Zenoh finalises the query (all replies in,
    or ``timeout`` for a query that the router dropped)."""
    return [r.ok.payload.to_bytes() for r in session.get(key_expr, timeout=timeout) if r.ok is not None]


def test_only_the_trainer_and_the_operator_reach_the_registry(certs, tmp_path):
    with _lab(certs, tmp_path, "compute") as on_compute:
        def client(name: str) -> zenoh.Session:
            return on_compute("compute", name)

        asked: list[str] = []

        def registry(query: Any) -> None:
            asked.append(str(query.key_expr))
            query.reply(str(query.key_expr), b"registry")

        def job_offer(query: Any) -> None:
            query.reply(str(query.key_expr), b"accepted")

        owner = client("catalog")
        served = [owner.declare_queryable(key("@svc/catalog/registry"), registry)]
        trainer = client("trainer")
        served.append(trainer.declare_queryable(key("@svc/trainer/job"), job_offer))
        # Positive controls: the trainer and the operator get the registry's answer; the owner can
        # offer the trainer a job.
        assert _ask(trainer, key("@svc/catalog/registry")) == [b"registry"]
        assert _ask(client("operator"), key("@svc/catalog/registry")) == [b"registry"]
        assert _ask(owner, key("@svc/trainer/job")) == [b"accepted"]
        before = len(asked)
        # Roles without the grant: their queries never reach the owner, and nothing comes back.
        for name in ("liveview", "decoder", "preprocessing"):
            assert _ask(client(name), key("@svc/catalog/registry")) == [], name
        assert _ask(client("liveview"), key("@svc/trainer/job")) == []
        assert len(asked) == before, asked
