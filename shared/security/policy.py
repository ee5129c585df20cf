"""Who may do what on the bus, and the Zenoh configurations that enforce it.

:data:`ROLES` says, per service role, which streams (keys under ``neurogaze/<site>/``) it publishes
and subscribes to, which queryables it serves and queries, and which liveliness tokens it watches;
every role also holds its own liveliness token (``@svc/<role>/alive``) and serves its own health
(``@svc/<role>/health``).  The table is the least the services' code declares (a role is granted
nothing it does not use): only the controller publishes ``robot/command``; only preprocessing, the
recorder and the session (whose calibration fits the model from it) receive ``eeg/raw``.

Zenoh's access control (``access_control`` in a router's config, enforced in its core) filters each
message by type, direction and key for the *subject* at the other end of a link, told apart by the
common name of its TLS certificate.  What a capability needs at the router (found by experiment
with eclipse-zenoh 1.10, see tests/security):

========================  ================================================  ============================
capability of a subject   messages it may send (ingress)                    it may receive (egress)
========================  ================================================  ============================
publish K                 put, delete                                       declare_subscriber, site-wide (*)
subscribe K               declare_subscriber                                put, delete
serve K (queryable)       declare_queryable, reply                          query
query K                   query                                             reply, declare_queryable (*)
own token K               liveliness_token                                  -
watch K (liveliness)      declare_liveliness_subscriber, liveliness_query   liveliness_token, reply
========================  ================================================  ============================

(*) A client sends a put or a query only when it knows of a matching subscriber or queryable
(write-side filtering), so it must be told of them.  The access control checks a declaration's own
key expression, so a wildcard subscription (the recorder's ``neurogaze/<site>/**``) passes only a
rule whose key expressions include it: a publisher is therefore told of every subscription of the
site (their key expressions, never data); without that, streams only the recorder reads (robot
commands, end-effector state) were never sent to it (found in tests/faults).

Each router's subjects are the roles of its own host, matched by common name *and* by the loopback
interface (a role's certificate is no use from another machine), and the routers it links with,
``router.<host>``: the hub's router sees each other host's router, granted the union of that host's
roles; another host's router sees only the hub's, granted the union of every host's roles but its
own (what the hub may relay).  So a router passes exactly what the hosts behind a link may send and
receive.  Everything else is denied: an unknown certificate does not even complete the TLS
handshake, and a known one may do only what its role does.  Consequences worth stating:
the robot host's router accepts ``robot/command`` from its own controller only, so not even a
compromised compute host can move the arm; ``eeg/raw`` never leaves the amplifier host except
towards the compute host's router, and leaves that only towards the three roles that read it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from shared import keys
from shared.security.layout import HostSpec, Layout, LayoutError

__all__ = [
    "Access",
    "ROLES",
    "EEG_READERS",
    "role_access",
    "host_access",
    "subject_rules",
    "router_acl",
    "router_zid",
    "router_qos",
    "realtime_hosts",
    "render_router_config",
    "render_service_config",
    "render_env",
    "to_json5",
]

_SIGNALS = ("eeg/raw", "emg/raw", "tracker/raw")
_INFOS = ("eeg/info", "emg/info", "tracker/info")


@dataclass(frozen=True)
class Access:
    """What one role does on the bus; keys are relative to ``neurogaze/<site>/`` (wildcards allowed)."""

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()

    def union(self, other: Access) -> Access:
        """Both roles' capabilities."""
        def merged(a: tuple[str, ...], b: tuple[str, ...]) -> tuple[str, ...]:
            return tuple(dict.fromkeys(a + b))
        return Access(*(merged(getattr(self, f), getattr(other, f)) for f in _FIELDS))


_FIELDS = ("publish", "subscribe", "serve", "query", "watch", "tokens")

#: The services' own use of the bus (see the module docstring); own token and health are added by
#: :func:`role_access`.
ROLES: Mapping[str, Access] = {
    # Anchors: the synthetic subject fixates each drift check's target (a real source ignores them).
    "acquisition": Access(publish=_SIGNALS + _INFOS, subscribe=("session/events", "anchors")),
    "preprocessing": Access(subscribe=_SIGNALS + ("eeg/info", "emg/info", "model/announce"),
                            publish=("features",), query=("model/current",)),
    "decoder": Access(subscribe=("features", "model/announce", "anchors"), publish=("decoder/position",),
                      query=("model/current",)),
    "controller": Access(subscribe=("decoder/position", "robot/joint_state", "robot/info", "session/events"),
                         publish=("robot/target", "robot/command")),
    "simulator": Access(subscribe=("robot/command",), publish=("robot/joint_state", "robot/ee_state", "robot/info")),
    # The operator's session: events, the model (announced and served), drift checks, calibration
    # data, scoring.
    "session": Access(publish=("session/events", "model/announce", "anchors"), serve=("model/current",),
                      subscribe=_SIGNALS + _INFOS + ("decoder/position", "robot/info"),
                      watch=("@svc/*/alive",), query=("@svc/*/health", "@svc/catalog/sql")),
    # Everything of the site goes into the session file; finished files go to the catalog owner.
    "recorder": Access(subscribe=("**",), query=("@svc/catalog/index",), watch=("@svc/catalog/alive",)),
    # The catalog owner also keeps the model registry (services/catalog/registry.py): it serves the
    # registry and the current model, announces promotions, tells job changes and offers jobs to the
    # trainers it sees alive.  It asks model/current once at start (a live session answers while no
    # owner is up, so an owner started mid-session learns the session's model).
    "catalog": Access(serve=("@svc/catalog/sql", "@svc/catalog/index", "@svc/catalog/registry", "model/current"),
                      publish=("model/announce", "@svc/catalog/jobs/*"),
                      subscribe=("session/events", "model/announce"),
                      query=("@svc/*/job", "model/current"), watch=("@svc/*/alive",)),
    # A retraining worker (services/trainer): offered jobs on its own queryable, the registry through
    # the owner, job changes; it reads the session files from the lake folder, not the bus.  In a
    # locked-down deployment it runs under its role's name, ``trainer``.
    "trainer": Access(serve=("@svc/trainer/job",), query=("@svc/catalog/registry", "@svc/catalog/sql"),
                      subscribe=("@svc/catalog/jobs/*",)),
    # A display served unauthenticated over WebSocket: no raw EEG (deploy/SECURITY.md says how to add it).
    "liveview": Access(subscribe=("tracker/raw", "features", "decoder/position", "robot/joint_state",
                                  "robot/ee_state", "robot/target", "robot/info") + _INFOS),
    # A person's tools: lake sql/index through the owner, health and liveliness.
    "operator": Access(query=("@svc/*/health", "@svc/catalog/sql", "@svc/catalog/index", "@svc/catalog/registry"),
                       subscribe=("@svc/catalog/jobs/*",), watch=("@svc/*/alive",)),
}

#: Roles that receive raw EEG.
EEG_READERS = tuple(r for r, a in ROLES.items() if "eeg/raw" in a.subscribe or "**" in a.subscribe)

# Messages per capability and direction, as in the module docstring's table.
_MESSAGES: Mapping[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "publish": (("put", "delete"), ("declare_subscriber",)),
    "subscribe": (("declare_subscriber",), ("put", "delete")),
    "serve": (("declare_queryable", "reply"), ("query",)),
    "query": (("query",), ("reply", "declare_queryable")),
    "tokens": (("liveliness_token",), ()),
    "watch": (("declare_liveliness_subscriber", "liveliness_query"), ("liveliness_token", "reply")),
}


def role_access(role: str, grants: Mapping[str, Access] | None = None) -> Access:
    """:data:`ROLES` ``[role]`` (united with ``grants[role]``) plus its own token and health."""
    if role not in ROLES and not (grants and role in grants):
        raise LayoutError(f"unknown role {role!r}; the roles are {', '.join(ROLES)}")
    own = Access(tokens=(f"@svc/{role}/alive",), serve=(f"@svc/{role}/health",))
    base = ROLES.get(role, Access())
    if grants and role in grants:
        base = base.union(grants[role])
    return base.union(own)


def host_access(host: HostSpec, grants: Mapping[str, Access] | None = None) -> Access:
    """The union of a host's roles: what its router may send and receive on their behalf."""
    total = Access()
    for role in host.roles:
        total = total.union(role_access(role, grants))
    return total


def _full(site: str, rel: str) -> str:
    return f"{keys.ROOT}/{keys.check_site(site)}/{rel}"


def subject_rules(subject: str, access: Access, site: str) -> list[dict[str, Any]]:
    """Zenoh ACL rules (all ``allow``) for one subject: one rule per direction and key set."""
    grouped: dict[tuple[str, tuple[str, ...]], list[str]] = {}
    for capability in _FIELDS:
        rel_keys = getattr(access, capability)
        if not rel_keys:
            continue
        full = tuple(sorted(_full(site, k) for k in rel_keys))
        ingress, egress = _MESSAGES[capability]
        # A publisher learns of every subscription of the site (see the module docstring).
        told = (_full(site, "**"),) if capability == "publish" else full
        for flow, msgs, key_set in (("ingress", ingress, full), ("egress", egress, told)):
            for m in msgs:
                grouped.setdefault((flow, key_set), [])
                if m not in grouped[(flow, key_set)]:
                    grouped[(flow, key_set)].append(m)
    rules = []
    for n, ((flow, full), msgs) in enumerate(sorted(grouped.items(), key=lambda kv: (kv[0][0], kv[0][1]))):
        rules.append({"id": f"{subject}-{flow}-{n}", "permission": "allow", "flows": [flow],
                      "messages": sorted(msgs), "key_exprs": list(full)})
    return rules


def _linked_routers(layout: Layout, host: str, grants: Mapping[str, Access] | None) -> list[tuple[HostSpec, Access]]:
    """The routers ``host``'s router has a link with, and what each may send and receive over it.

    The hub links with every other host, each speaking for its own roles; another host links with
    the hub only, which speaks for every host but this one (it relays between them).
    """
    if host == layout.hub:
        return [(h, host_access(h, grants)) for h in layout.hosts if h.name != host]
    relayed = Access()
    for h in layout.hosts:
        if h.name != host:
            relayed = relayed.union(host_access(h, grants))
    return [(layout.host(layout.hub), relayed)]


def router_acl(layout: Layout, host: str, grants: Mapping[str, Access] | None = None) -> dict[str, Any]:
    """The ``access_control`` section of ``host``'s router: default deny, its roles on loopback by
    certificate common name, the other hosts' routers by theirs."""
    me = layout.host(host)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in me.roles:
        sid = f"role-{role}"
        role_rules = subject_rules(sid, role_access(role, grants), layout.site)
        rules += role_rules
        # Loopback only: a role's certificate is honoured from this host's own processes.
        subjects.append({"id": sid, "cert_common_names": [role], "interfaces": ["lo"]})
        policies.append({"id": f"policy-{sid}", "subjects": [sid], "rules": [r["id"] for r in role_rules]})
    for other, access in _linked_routers(layout, host, grants):
        sid = f"router-{other.name}"
        other_rules = subject_rules(sid, access, layout.site)
        rules += other_rules
        subjects.append({"id": sid, "cert_common_names": [other.router]})
        policies.append({"id": f"policy-{sid}", "subjects": [sid], "rules": [r["id"] for r in other_rules]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _cert_dir(layout: Layout, host: str) -> str:
    return layout.cert_dir.replace("{host}", host)


def _tls(layout: Layout, host: str, name: str, *, listen: bool) -> dict[str, Any]:
    d = _cert_dir(layout, host).rstrip("/")
    tls: dict[str, Any] = {
        "root_ca_certificate": f"{d}/ca.pem",
        "connect_certificate": f"{d}/{name}.pem",
        "connect_private_key": f"{d}/{name}.key",
        # Mutual authentication: both ends show a certificate of the lab CA, or the link is refused.
        "enable_mtls": True,
        "verify_name_on_connect": True,
        # A link whose certificate expires is closed rather than kept.
        "close_link_on_expiration": True,
    }
    if listen:
        tls["listen_certificate"] = f"{d}/{name}.pem"
        tls["listen_private_key"] = f"{d}/{name}.key"
    return tls


def router_zid(host: str) -> str:
    """A fixed Zenoh id for ``host``'s router (hex, no leading zero), so that other routers' QoS rules
    can name it."""
    digest = hashlib.sha256(f"neurogaze router {host}".encode()).hexdigest()[:32]
    return digest if digest[0] != "0" else "1" + digest[1:]


def realtime_hosts(layout: Layout) -> list[str]:
    """Hosts whose links are fresh-or-nothing: the one running the controller (the arm's loop)."""
    return [h.name for h in layout.hosts if "controller" in h.roles]


def router_qos(layout: Layout, host: str) -> list[dict[str, Any]]:
    """QoS overwrites of ``host``'s router: puts towards or from the robot host drop rather than block.

    The services publish reliably with congestion control BLOCK, which a router honours hop by hop:
    when the cable to the robot host was pulled, the robot host's router blocked on its full queue
    towards the compute host, which blocked the controller's and the simulator's publishers (their
    local loop stalled), and the compute host queued seconds of decoded positions that the arm then
    chased, up to 3 s stale, once the cable was back (tests/faults).  On the links of the robot host
    a put that cannot leave at once is dropped instead (the recorder counts it as a gap): the arm's
    loop never waits on the network and targets are fresh or absent, when the watchdog stops the arm.
    Data from the amplifier stays lossless (BLOCK): nothing safety-critical waits on it.
    """
    fresh = realtime_hosts(layout)
    if host in fresh:
        towards = [h.name for h in layout.hosts if h.name != host]
    else:
        towards = [h for h in fresh if h != host]
    if not towards:
        return []
    return [{
        "id": f"fresh-or-nothing-{host}",
        "zids": [router_zid(h) for h in towards],
        "messages": ["put", "delete"],
        "flows": ["egress"],
        "key_exprs": [_full(layout.site, "**")],
        "overwrite": {"congestion_control": "drop"},
    }]


def render_router_config(layout: Layout, host: str, grants: Mapping[str, Access] | None = None) -> dict[str, Any]:
    """The Zenoh configuration of ``host``'s router: TLS only, mutual authentication, access control,
    and the QoS overwrites of :func:`router_qos`."""
    layout.host(host)
    return {
        "id": router_zid(host),
        "mode": "router",
        "listen": {"endpoints": layout.router_listen(host)},
        "connect": {
            "endpoints": layout.router_connect(host),
            # Start even when a router to dial is down, and keep retrying: hosts boot in any order.
            "exit_on_failure": False,
            "retry": {"period_init_ms": 500, "period_max_ms": 4000, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True, "multihop": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": _tls(layout, host, "router", listen=True)}},
        "access_control": router_acl(layout, host, grants),
        "qos": {"network": router_qos(layout, host)},
    }


def render_service_config(layout: Layout, role: str) -> dict[str, Any]:
    """The Zenoh configuration of a service of ``role``: a TLS client of its host's router."""
    host = layout.host_of(role).name
    return {
        "mode": "client",
        "connect": {"endpoints": [layout.local_endpoint()]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": _tls(layout, host, role, listen=False)}},
    }


def render_env(layout: Layout, host: str) -> dict[str, str]:
    """``NEUROGAZE_*`` variables that put a host's services and router on TLS (over its role file)."""
    local = layout.local_endpoint()
    return {
        "NEUROGAZE_SITE": layout.site,
        "NEUROGAZE_ZENOH_MODE": "client",
        "NEUROGAZE_ZENOH_CONNECT": local,
        "NEUROGAZE_ZENOH_LISTEN": "",
        "NEUROGAZE_ZENOH_MULTICAST_SCOUTING": "off",
        "NEUROGAZE_ROUTER_LISTEN": ",".join(layout.router_listen(host)),
        "NEUROGAZE_ROUTER_CONNECT": ",".join(layout.router_connect(host)),
    }


def to_json5(config: Mapping[str, Any], header: Iterable[str] = ()) -> str:
    """``config`` as a JSON5 file (plain JSON, which JSON5 includes) under ``//`` header lines."""
    lines = [f"// {h}".rstrip() for h in header]
    return "\n".join(lines + [json.dumps(config, indent=2)]) + "\n"
