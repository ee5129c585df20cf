"""``neurogaze deploy``: the lab's certificates and the locked-down Zenoh configurations of each host.

    neurogaze deploy certs --out certs --hosts amplifier=10.200.0.1,compute=10.200.0.2,robot=10.200.0.3
    neurogaze deploy acl   --out deploy/security --hosts amplifier=10.200.0.1,compute=10.200.0.2,robot=10.200.0.3
    neurogaze deploy verify certs/compute

``certs`` makes a lab CA (or reuses the one in ``OUT/ca``) and, per host, its router's certificate
and one per service role it runs.  ``acl`` writes, per host, the router's Zenoh JSON5 (TLS with
mutual authentication, access control by certificate common name), one JSON5 per role (a TLS
client of the host's router) and ``neurogaze.env`` (the variables that put the host's services on
TLS).  ``verify`` checks a host's folder: every certificate signed by its CA and valid now, every
key its certificate's.  Give both commands the same ``--hosts``: names and addresses go into the
certificates and the configurations.  See deploy/SECURITY.md.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from services.cli import UserError

__all__ = ["register", "run_certs", "run_acl", "run_verify", "render_layout_files"]

#: Services that deploy/systemd has a unit for (the router's unit reads /etc/neurogaze/router.json5 itself).
_UNIT_ROLES = ("acquisition", "preprocessing", "decoder", "controller", "simulator", "liveview", "recorder", "catalog",
               "trainer")

_ROLE_HELP = "the roles of a host, e.g. --role lab2=acquisition+recorder (default: deploy/README.md's layout)"


def _layout(args: argparse.Namespace) -> Any:
    from shared.security.layout import Layout, LayoutError, parse_hosts

    try:
        hosts = parse_hosts(args.hosts, args.role or ())
        return Layout(tuple(hosts), site=getattr(args, "site", "lab1"), port=getattr(args, "port", 7447),
                      hub=getattr(args, "hub", "") or "", cert_dir=getattr(args, "cert_dir", "/etc/neurogaze/certs"))
    except LayoutError as exc:
        raise UserError(str(exc)) from None


def run_certs(args: argparse.Namespace) -> int:
    """``neurogaze deploy certs``."""
    from shared.security.pki import PkiError, issue_certificates

    layout = _layout(args)
    try:
        result = issue_certificates(args.out, layout.hosts, days=args.days, ca_days=args.ca_days, force=args.force)
    except PkiError as exc:
        raise UserError(str(exc)) from None
    print(f"lab CA: {result.ca_cert} ({'reused' if result.reused_ca else 'new'}); "
          f"keep {result.ca_key} offline, it is needed only to issue certificates")
    for host in layout.hosts:
        names = ", ".join(p.name for p in result.hosts[host.name])
        print(f"{host.name}: {result.out / host.name}/  {names}")
        print(f"    router CN {host.router} for {', '.join(['127.0.0.1', 'localhost', host.name, *host.addresses])}; "
              f"roles {', '.join(host.roles)}")
    print("copy each host's folder to that host's /etc/neurogaze/certs (keys readable by the neurogaze user only)")
    return 0


def _grants(items: list[str], layout: Any) -> dict[str, Any]:
    from shared.security.policy import Access

    known = [r for h in layout.hosts for r in h.roles]

    grants: dict[str, Any] = {}
    for item in items:
        role, sep, value = item.partition("=")
        streams = tuple(s.strip() for s in value.split("+") if s.strip())
        if not sep or not role.strip() or not streams:
            raise UserError(f"--grant expects ROLE=STREAM[+STREAM...], e.g. liveview=eeg/raw; got {item!r}")
        if role.strip() not in known:
            raise UserError(f"--grant names role {role.strip()!r}, which no host runs; the roles are {', '.join(known)}")
        grants[role.strip()] = Access(subscribe=streams)
    return grants


def render_layout_files(layout: Any, grants: dict[str, Any] | None = None) -> dict[str, str]:
    """Relative path -> text of every file ``deploy acl`` writes for ``layout``."""
    from shared.security.policy import render_env, render_router_config, render_service_config, to_json5

    files: dict[str, str] = {}
    for host in layout.hosts:
        where = f"{host.name} ({', '.join(host.addresses)})"
        files[f"{host.name}/router.json5"] = to_json5(render_router_config(layout, host.name, grants), [
            f"Zenoh router of host {where}, site {layout.site!r}: written by `neurogaze deploy acl`; edit the",
            "role table in shared/security/policy.py and re-render rather than editing this file.",
            "TLS only, mutual authentication against the lab CA; access control by certificate common name:",
            f"this host's roles ({', '.join(host.roles)}) on loopback, the other hosts' routers by router.<host>.",
            f"  neurogaze router --config /etc/neurogaze/neurogaze.toml --zenoh-config {host.name}/router.json5",
        ])
        for role in host.roles:
            files[f"{host.name}/{role}.json5"] = to_json5(render_service_config(layout, role), [
                f"Zenoh session of the {role!r} role on host {host.name}: a TLS client of this host's router,",
                f"with the {role} certificate. Written by `neurogaze deploy acl`.",
            ])
        env = render_env(layout, host.name)
        lines = [f"# Security on for host {host.name}: its services are TLS clients of its router, which talks",
                 "# TLS to the other hosts' routers. Written by `neurogaze deploy acl`; installed as",
                 "# /etc/neurogaze/neurogaze.env (read by every unit), or `set -a; . ./neurogaze.env` in a shell."]
        lines += [f"{k}={v}" for k, v in env.items()]
        files[f"{host.name}/neurogaze.env"] = "\n".join(lines) + "\n"
    # Drop-ins for the units of deploy/systemd: each service's session uses its role's JSON5.
    roles = [r for h in layout.hosts for r in h.roles]
    for role in _UNIT_ROLES:
        if role in roles:
            files[f"systemd/neurogaze-{role}.service.d/security.conf"] = (
                f"# Security on (deploy/SECURITY.md): the {role} service is a TLS client of its host's router with\n"
                f"# the {role} certificate. Written by `neurogaze deploy acl`; install into /etc/systemd/system/.\n"
                f"[Service]\nEnvironment=NEUROGAZE_ZENOH_CONFIG_FILE=/etc/neurogaze/security/{role}.json5\n")
    return files


def run_acl(args: argparse.Namespace) -> int:
    """``neurogaze deploy acl``."""
    from shared.security.layout import LayoutError

    layout = _layout(args)
    grants = _grants(args.grant or [], layout)
    try:
        files = render_layout_files(layout, grants)
    except (LayoutError, ValueError) as exc:
        raise UserError(str(exc)) from None
    out = Path(args.out)
    for rel, text in files.items():
        path = out / rel
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise UserError(f"cannot write {path}: {exc.strerror}") from None
    for host in layout.hosts:
        listen = ", ".join(layout.router_listen(host.name))
        dial = ", ".join(layout.router_connect(host.name)) or "nobody"
        print(f"{host.name}: {out / host.name}/ router listens on {listen}, dials {dial}; "
              f"roles {', '.join(host.roles)}")
    print(f"certificates expected in {layout.cert_dir} on each host (neurogaze deploy certs)")
    return 0


def run_verify(args: argparse.Namespace) -> int:
    """``neurogaze deploy verify DIR``: every certificate of a host folder against its CA."""
    from cryptography.hazmat.primitives import serialization

    from shared.security.pki import PkiError, common_name, load_certificate, verify_issued_by

    folder = Path(args.folder)
    if not (folder / "ca.pem").is_file():
        raise UserError(f"{folder} has no ca.pem; expected a host folder written by `neurogaze deploy certs`")
    problems = []
    try:
        ca = load_certificate(folder / "ca.pem")
    except PkiError as exc:
        raise UserError(str(exc)) from None
    certs = sorted(p for p in folder.glob("*.pem") if p.name != "ca.pem")
    if not certs:
        raise UserError(f"{folder} holds no certificate besides ca.pem")
    for pem in certs:
        try:
            cert = load_certificate(pem)
            verify_issued_by(cert, ca)
            key_path = pem.with_suffix(".key")
            key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
            if key.public_key().public_numbers() != cert.public_key().public_numbers():  # type: ignore[union-attr]
                raise PkiError(f"{key_path} is not the key of {pem}")
            mode = os.stat(key_path).st_mode & 0o777
            if mode & 0o077:
                raise PkiError(f"{key_path} is readable by others (mode {mode:o}); chmod 600 it")
            print(f"ok  {pem.name}: CN {common_name(cert)}, valid until {cert.not_valid_after_utc:%Y-%m-%d}")
        except (PkiError, OSError, ValueError, TypeError) as exc:
            problems.append(f"{pem.name}: {exc}")
            print(f"BAD {pem.name}: {exc}")
    if problems:
        raise UserError(f"{len(problems)} of {len(certs)} certificate(s) in {folder} failed: {problems[0]}")
    return 0


def _host_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hosts", required=True, metavar="NAME[=ADDR[+ADDR]],...",
                   help="the hosts and the addresses the others reach them on, e.g. "
                        "amplifier=10.200.0.1,compute=10.200.0.2,robot=10.200.0.3 (no address: its name, by DNS)")
    p.add_argument("--role", action="append", metavar="HOST=ROLE[+ROLE]", help=_ROLE_HELP)


def register(subparsers: Any) -> None:
    """Add ``neurogaze deploy certs|acl|verify``."""
    parser = subparsers.add_parser("deploy", help="lab certificates and locked-down Zenoh configurations per host",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="deploy_command", metavar="SUBCOMMAND")
    sub.required = True

    p = sub.add_parser("certs", help="make a lab CA and each host's router and role certificates")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (DIR/ca, DIR/<host>)")
    _host_arguments(p)
    p.add_argument("--days", type=int, default=825, help="validity of the issued certificates (default 825)")
    p.add_argument("--ca-days", type=int, default=3650, help="validity of a new CA (default 3650)")
    p.add_argument("--force", action="store_true", help="replace existing files, and make a new CA")
    p.set_defaults(func=run_certs)

    p = sub.add_parser("acl", help="write each host's router, role and environment files (TLS + access control)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (DIR/<host>/...)")
    _host_arguments(p)
    p.add_argument("--site", default="lab1", help="site, the second chunk of every key (default lab1)")
    p.add_argument("--port", type=int, default=7447, help="the routers' TLS port (default 7447)")
    p.add_argument("--hub", default="", help="host whose router dials the others (default: compute, else the first)")
    p.add_argument("--cert-dir", default="/etc/neurogaze/certs",
                   help="where each host keeps its certificates; {host} is replaced by the host's name "
                        "(default /etc/neurogaze/certs)")
    p.add_argument("--grant", action="append", metavar="ROLE=STREAM[+STREAM]",
                   help="let a role also subscribe to streams, e.g. --grant liveview=eeg/raw (see deploy/SECURITY.md)")
    p.set_defaults(func=run_acl)

    p = sub.add_parser("verify", help="check a host's certificate folder: signatures, validity, keys, permissions")
    p.add_argument("folder", metavar="DIR", help="a host folder written by `deploy certs` (e.g. certs/compute)")
    p.set_defaults(func=run_verify)
