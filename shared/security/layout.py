"""The hosts of a deployment, their addresses and the service roles each runs.

A *role* is what a certificate's common name says a process is (``controller``, ``recorder``...);
a *host* runs one Zenoh router (common name ``router.<host>``) and the services of its roles, which
reach that router on loopback.  The three-host layout of deploy/README.md is the default:

============  ==========================================================================
host          roles
============  ==========================================================================
amplifier     acquisition
compute       preprocessing, decoder, session, recorder, catalog, liveview, operator
robot         controller, simulator
============  ==========================================================================

``operator`` is a person's command-line tools on the compute host (``lake sql`` through the catalog
owner, health and liveliness queries); ``catalog`` is the catalog owner (``neurogaze lake serve``).
"""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

__all__ = [
    "LayoutError",
    "DEFAULT_HOST_ROLES",
    "EXAMPLE_ADDRESSES",
    "HostSpec",
    "Layout",
    "parse_hosts",
    "router_name",
    "is_ip",
]

#: Roles of the three hosts of deploy/README.md, by host name ("amp" is accepted for "amplifier").
DEFAULT_HOST_ROLES: Mapping[str, tuple[str, ...]] = {
    "amplifier": ("acquisition",),
    "compute": ("preprocessing", "decoder", "session", "recorder", "catalog", "trainer", "liveview", "operator"),
    "robot": ("controller", "simulator"),
}
_ALIASES = {"amp": "amplifier"}

#: The example addresses of deploy/README.md (what the checked-in files of deploy/security use).
EXAMPLE_ADDRESSES: Mapping[str, str] = {"amplifier": "10.200.0.1", "compute": "10.200.0.2", "robot": "10.200.0.3"}

# A host or role name becomes a file name, a certificate common name and part of an ACL id.
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")
_DNS = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9\-]*[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9\-]*[A-Za-z0-9])?)*$")


class LayoutError(ValueError):
    """A host list, role or address that cannot describe a deployment, said in one line."""


def router_name(host: str) -> str:
    """Common name of a host's router certificate: ``router.<host>``."""
    return f"router.{host}"


def _check_name(name: str, what: str) -> str:
    if not _NAME.match(name):
        raise LayoutError(f"{what} must be letters, digits, '-' or '_' (starting with a letter or digit), got {name!r}")
    return name


def _check_address(address: str, host: str) -> str:
    try:
        ipaddress.ip_address(address)
        return address
    except ValueError:
        pass
    if not _DNS.match(address) or len(address) > 253:
        raise LayoutError(f"address of host {host!r} must be an IP address or a DNS name, got {address!r}")
    return address


def is_ip(address: str) -> bool:
    """Whether ``address`` is an IP address (else a DNS name)."""
    try:
        ipaddress.ip_address(address)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class HostSpec:
    """One host: its name, the addresses other hosts reach it on, and the roles it runs."""

    name: str
    addresses: tuple[str, ...]
    roles: tuple[str, ...]

    @property
    def router(self) -> str:
        """Common name of this host's router certificate."""
        return router_name(self.name)


@dataclass(frozen=True)
class Layout:
    """Hosts of one site, joined by their routers over TLS on ``port``.

    The ``hub`` host's router dials every other host's router; the others dial nobody (deploy/README.md).
    ``cert_dir`` is where each host keeps its own certificates (the same path on every host).
    """

    hosts: tuple[HostSpec, ...]
    site: str = "lab1"
    port: int = 7447
    hub: str = ""
    cert_dir: str = "/etc/neurogaze/certs"

    def __post_init__(self) -> None:
        names = [h.name for h in self.hosts]
        if not names:
            raise LayoutError("a layout needs at least one host")
        if len(set(names)) != len(names):
            raise LayoutError(f"host names must be distinct, got {', '.join(names)}")
        owners: dict[str, str] = {}
        for host in self.hosts:
            for role in host.roles:
                if role in owners:
                    raise LayoutError(f"role {role!r} is given to two hosts ({owners[role]} and {host.name}); one host runs a role")
                owners[role] = host.name
        if not 0 < self.port < 65536:
            raise LayoutError(f"router port must be 1..65535, got {self.port}")
        if self.hub and self.hub not in names:
            raise LayoutError(f"hub {self.hub!r} is not one of the hosts ({', '.join(names)})")
        if not self.hub:
            object.__setattr__(self, "hub", "compute" if "compute" in names else names[0])

    def host(self, name: str) -> HostSpec:
        """The host called ``name``."""
        for h in self.hosts:
            if h.name == name:
                return h
        raise LayoutError(f"no host {name!r}; the hosts are {', '.join(h.name for h in self.hosts)}")

    def host_of(self, role: str) -> HostSpec:
        """The host that runs ``role``."""
        for h in self.hosts:
            if role in h.roles:
                return h
        raise LayoutError(f"no host runs role {role!r}")

    def endpoint(self, address: str) -> str:
        """``tls/ADDRESS:PORT`` (IPv6 in brackets)."""
        if ":" in address:
            address = f"[{address}]"
        return f"tls/{address}:{self.port}"

    def local_endpoint(self) -> str:
        """Where a host's services reach its router: ``tls/127.0.0.1:PORT``."""
        return self.endpoint("127.0.0.1")

    def router_listen(self, host: str) -> list[str]:
        """The endpoints a host's router listens on: loopback, then each of its addresses."""
        found = [self.local_endpoint()] + [self.endpoint(a) for a in self.host(host).addresses]
        return list(dict.fromkeys(found))

    def router_connect(self, host: str) -> list[str]:
        """The endpoints a host's router dials: the hub dials every other router's first address."""
        if host != self.hub:
            return []
        return [self.endpoint(h.addresses[0]) for h in self.hosts if h.name != host]

    def cert_path(self, name: str, suffix: str) -> str:
        """Path of a certificate (``.pem``) or key (``.key``) in :attr:`cert_dir`."""
        return f"{self.cert_dir.rstrip('/')}/{name}{suffix}"


def parse_hosts(
    hosts: str | Sequence[str],
    roles: Iterable[str] = (),
    *,
    example_addresses: bool = False,
) -> list[HostSpec]:
    """Hosts from ``"amplifier=10.200.0.1,compute=10.200.0.2+compute.lab,robot"``.

    Each item is ``NAME[=ADDRESS[+ADDRESS...]]``; a host with no address is reached by its name (a
    DNS name).  ``roles`` items ``HOST=ROLE[+ROLE...]`` set a host's roles; otherwise the roles of
    :data:`DEFAULT_HOST_ROLES` for its name (``amp`` counts as ``amplifier``).  With
    ``example_addresses``, the three example hosts get deploy/README.md's addresses when none is given.

    Raises
    ------
    LayoutError
        For an empty list, a bad name or address, a role given twice, or a host with no role.
    """
    items = hosts.split(",") if isinstance(hosts, str) else list(hosts)
    items = [i.strip() for i in items if i.strip()]
    if not items:
        raise LayoutError("give the hosts, e.g. --hosts amplifier=10.200.0.1,compute=10.200.0.2,robot=10.200.0.3")
    given: dict[str, tuple[str, ...]] = {}
    for item in roles:
        name, sep, value = item.partition("=")
        if not sep or not value:
            raise LayoutError(f"--role expects HOST=ROLE[+ROLE...], got {item!r}")
        given[name.strip()] = tuple(_check_name(r.strip(), "a role name") for r in value.split("+") if r.strip())
    specs = []
    for item in items:
        name, _, addr = item.partition("=")
        name = _check_name(name.strip(), "a host name")
        canonical = _ALIASES.get(name, name)
        addresses = tuple(_check_address(a.strip(), name) for a in addr.split("+") if a.strip())
        if not addresses:
            if example_addresses and canonical in EXAMPLE_ADDRESSES:
                addresses = (EXAMPLE_ADDRESSES[canonical],)
            else:
                addresses = (name,)
        host_roles = given.pop(name, None)
        if host_roles is None:
            host_roles = DEFAULT_HOST_ROLES.get(canonical, ())
        if not host_roles:
            raise LayoutError(f"host {name!r} has no roles: give them with --role {name}=ROLE[+ROLE...] "
                              f"(known hosts: {', '.join(DEFAULT_HOST_ROLES)})")
        specs.append(HostSpec(name=name, addresses=addresses, roles=tuple(host_roles)))
    if given:
        raise LayoutError(f"--role names host(s) not in --hosts: {', '.join(sorted(given))}")
    return specs
