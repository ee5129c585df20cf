"""``neurogaze deploy certs|acl|verify`` and the policy they render, checked through the real CLI."""

from __future__ import annotations

import configparser
import importlib
import importlib.util
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from shared import keys
from shared.security.layout import DEFAULT_HOST_ROLES, EXAMPLE_ADDRESSES, Layout, parse_hosts
from shared.security.pki import common_name, load_certificate, verify_issued_by
from shared.security.policy import ROLES, render_env, render_router_config
from shared.service.config import load_config

ROOT = Path(__file__).resolve().parents[2]
HOSTS = ",".join(f"{h}={a}" for h, a in EXAMPLE_ADDRESSES.items())


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "deploy", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def one_error_line(r: subprocess.CompletedProcess) -> str:
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("neurogaze deploy: error:"), r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    r = cli("certs", "--out", str(out), "--hosts", HOSTS)
    assert r.returncode == 0, r.stderr
    return out


def test_certs_make_a_lab_ca_and_every_hosts_router_and_role_certificates(certs):
    ca = load_certificate(certs / "ca" / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert stat.S_IMODE(os.stat(certs / "ca" / "ca.key").st_mode) == 0o600
    for host in parse_hosts(HOSTS):
        folder = certs / host.name
        assert (folder / "ca.pem").read_bytes() == (certs / "ca" / "ca.pem").read_bytes()
        assert not (folder / "ca.key").exists(), "the CA's key never goes to a host"
        router = load_certificate(folder / "router.pem")
        verify_issued_by(router, ca)
        assert common_name(router) == f"router.{host.name}"
        sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        ips = {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)}
        assert ips == {"127.0.0.1", *host.addresses}, ips
        assert ExtendedKeyUsageOID.SERVER_AUTH in router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        for role in host.roles:
            cert = load_certificate(folder / f"{role}.pem")
            verify_issued_by(cert, ca)
            assert common_name(cert) == role
            usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
            assert list(usage) == [ExtendedKeyUsageOID.CLIENT_AUTH], "a role's certificate cannot serve TLS"
            assert stat.S_IMODE(os.stat(folder / f"{role}.key").st_mode) == 0o600
        r = cli("verify", str(folder))
        assert r.returncode == 0 and r.stdout.count("ok ") == 1 + len(host.roles), r.stdout + r.stderr


def test_certs_never_overwrite_and_reuse_the_ca_for_a_new_host(certs):
    line = one_error_line(cli("certs", "--out", str(certs), "--hosts", HOSTS))
    assert "exists" in line and "--force" in line
    r = cli("certs", "--out", str(certs), "--hosts", "lab2=10.200.0.9", "--role", "lab2=recorder+operator")
    assert r.returncode == 0 and "(reused)" in r.stdout, r.stderr
    verify_issued_by(load_certificate(certs / "lab2" / "recorder.pem"), load_certificate(certs / "ca" / "ca.pem"))


def test_verify_finds_a_foreign_certificate_and_a_readable_key(certs, tmp_path):
    other = tmp_path / "other"
    assert cli("certs", "--out", str(other), "--hosts", "robot").returncode == 0
    folder = tmp_path / "robot"
    folder.mkdir()
    for name in ("ca.pem", "controller.pem", "controller.key"):
        (folder / name).write_bytes((certs / "robot" / name).read_bytes())
    (folder / "controller.key").chmod(0o600)
    for name in ("simulator.pem", "simulator.key"):  # signed by another CA
        (folder / name).write_bytes((other / "robot" / name).read_bytes())
    (folder / "simulator.key").chmod(0o600)
    assert "1 of 2" in one_error_line(cli("verify", str(folder)))
    (folder / "simulator.pem").unlink()
    (folder / "simulator.key").unlink()
    (folder / "controller.key").chmod(0o644)
    assert "readable by others" in one_error_line(cli("verify", str(folder)))


@pytest.mark.parametrize("hosts, roles, expected", [
    ("", [], "give the hosts"),
    ("comp ute", [], "host name"),
    ("compute=not_an_address!", [], "IP address or a DNS name"),
    ("lab9", [], "has no roles"),
    ("compute,robot", ["lab9=recorder"], "not in --hosts"),
    ("compute,robot", ["robot=recorder"], "given to two hosts"),
])
def test_bad_hosts_are_one_clear_line(tmp_path, hosts, roles, expected):
    args = ["certs", "--out", str(tmp_path / "x"), "--hosts", hosts] + [a for r in roles for a in ("--role", r)]
    assert expected in one_error_line(cli(*args))


def test_acl_renders_what_deploy_security_holds_and_zenoh_accepts_it(tmp_path):
    r = cli("acl", "--out", str(tmp_path), "--hosts", HOSTS)
    assert r.returncode == 0, r.stderr
    rendered = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    checked_in = sorted(p.relative_to(ROOT / "deploy" / "security") for p in (ROOT / "deploy" / "security").rglob("*")
                        if p.is_file() and p.parent != ROOT / "deploy" / "security")
    assert rendered == checked_in
    for rel in rendered:
        assert (tmp_path / rel).read_text() == (ROOT / "deploy" / "security" / rel).read_text(), \
            f"deploy/security/{rel} is stale: re-render with `neurogaze deploy acl --out deploy/security --hosts {HOSTS}`"
        if rel.suffix == ".json5":
            zenoh.Config.from_file(str(tmp_path / rel))  # Zenoh itself parses every key


def test_the_secure_overlay_fits_the_hosts_role_files():
    """deploy/roles/<host>.toml unchanged, deploy/security/<host>/neurogaze.env over it: TLS clients."""
    for host in EXAMPLE_ADDRESSES:
        env = {}
        for line in (ROOT / "deploy" / "security" / host / "neurogaze.env").read_text().splitlines():
            if line and not line.startswith("#"):
                k, _, v = line.partition("=")
                env[k] = v
        config = load_config(ROOT / "deploy" / "roles" / f"{host}.toml", environ=env)
        assert config.get("zenoh.mode") == "client" and config.get("zenoh.connect") == ["tls/127.0.0.1:7447"]
        assert config.get("zenoh.listen") == [] and config.get("zenoh.multicast_scouting") == "off"
        assert all(e.startswith("tls/") for e in config.get("router.listen") + config.get("router.connect"))
        assert f"tls/{EXAMPLE_ADDRESSES[host]}:7447" in config.get("router.listen")


def _subjects_allowed(acl: dict, message: str, flow: str, key: str) -> set[str]:
    """Subjects of ``acl`` one of whose allow rules lets ``message`` on ``key`` pass in ``flow``."""
    rules = {r["id"]: r for r in acl["rules"]}
    names = {s["id"]: s for s in acl["subjects"]}
    out = set()
    for policy in acl["policies"]:
        for rid in policy["rules"]:
            rule = rules[rid]
            if message in rule["messages"] and flow in rule["flows"] and any(
                    zenoh.KeyExpr(k).intersects(zenoh.KeyExpr(key)) for k in rule["key_exprs"]):
                out.update(names[s]["id"] for s in policy["subjects"])
    return out


def test_policy_only_the_controller_commands_and_only_three_roles_read_raw_eeg():
    layout = Layout(tuple(parse_hosts(HOSTS)))
    acls = {h: render_router_config(layout, h)["access_control"] for h in EXAMPLE_ADDRESSES}
    command, eeg = keys.robot_command("lab1"), keys.eeg_raw("lab1")
    assert _subjects_allowed(acls["robot"], "put", "ingress", command) == {"role-controller"}
    assert _subjects_allowed(acls["compute"], "put", "ingress", command) == {"router-robot"}  # relayed
    # The amplifier's router links with the hub only, which may relay the controller's commands (nobody
    # there may receive them).
    assert _subjects_allowed(acls["amplifier"], "put", "ingress", command) == {"router-compute"}
    assert not {s for flow in ("ingress", "egress") for s in _subjects_allowed(acls["amplifier"], "put", flow, command)
                if s.startswith("role-")}
    assert {s["id"] for s in acls["amplifier"]["subjects"] if s["id"].startswith("router-")} == {"router-compute"}
    assert _subjects_allowed(acls["amplifier"], "put", "ingress", eeg) == {"role-acquisition"}
    assert _subjects_allowed(acls["amplifier"], "put", "egress", eeg) == {"router-compute"}
    assert _subjects_allowed(acls["compute"], "put", "egress", eeg) == {"role-preprocessing", "role-recorder",
                                                                        "role-session"}
    assert not {s for s in _subjects_allowed(acls["robot"], "put", "egress", eeg) if s.startswith("role-")}
    for acl in acls.values():
        assert acl["default_permission"] == "deny"
        for subject in acl["subjects"]:
            if subject["id"].startswith("role-"):
                assert subject["interfaces"] == ["lo"], subject  # a role only from its own host


def test_role_table_agrees_with_the_key_table():
    for row in keys.STREAMS:
        publisher = row.publisher.strip()
        if publisher in ROLES and row.qos != "query":
            assert row.stream in ROLES[publisher].publish, (row.stream, publisher)
    streams = {row.stream for row in keys.STREAMS}
    for role, access in ROLES.items():
        for stream in access.publish:
            # A service's own keys (@svc/<service>/...) are documented with it, not in the stream table.
            assert stream in streams or stream.startswith(f"@svc/{role}/"), (role, stream)


def test_env_dials_only_from_the_hub():
    layout = Layout(tuple(parse_hosts(HOSTS)))
    assert render_env(layout, "compute")["NEUROGAZE_ROUTER_CONNECT"] == "tls/10.200.0.1:7447,tls/10.200.0.3:7447"
    assert render_env(layout, "robot")["NEUROGAZE_ROUTER_CONNECT"] == ""
    assert json.loads(json.dumps(render_router_config(layout, "robot")))["connect"]["endpoints"] == []


def test_certs_take_the_short_host_names_of_the_brief(tmp_path):
    r = cli("certs", "--out", str(tmp_path), "--hosts", "amp,compute,robot")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "amp" / "acquisition.pem").is_file() and (tmp_path / "robot" / "controller.pem").is_file()
    router = load_certificate(tmp_path / "amp" / "router.pem")
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "amp" in names.get_values_for_type(x509.DNSName)  # reached by its name when no address is given


def test_systemd_drop_ins_name_files_the_hosts_have():
    security = ROOT / "deploy" / "security"
    roles = {p.stem for p in security.glob("*/*.json5") if p.stem != "router"}
    drop_ins = sorted(security.glob("systemd/*.service.d/security.conf"))
    assert drop_ins
    for conf in drop_ins:
        role = conf.parent.name.removeprefix("neurogaze-").removesuffix(".service.d")
        assert role in roles and (ROOT / "deploy" / "systemd" / f"neurogaze-{role}.service").is_file(), conf
        assert f"NEUROGAZE_ZENOH_CONFIG_FILE=/etc/neurogaze/security/{role}.json5" in conf.read_text()


def _unit_section(path: Path, section: str) -> configparser.SectionProxy:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read(path)
    return parser[section]


def test_each_unit_runs_an_existing_module_under_a_role_of_the_acl_table_on_its_host():
    """Every service unit of deploy/systemd runs ``python -m services.<name>`` (a module that exists),
    under a service name that is a role of the access-control table, on the host whose target wants it;
    its security drop-in gives it that role's file."""
    systemd = ROOT / "deploy" / "systemd"
    wanted_by = {}
    for target in systemd.glob("neurogaze-*.target"):
        host = target.stem.removeprefix("neurogaze-")
        for unit in _unit_section(target, "Unit")["Wants"].split():
            wanted_by[unit] = host
    units = [p for p in sorted(systemd.glob("neurogaze-*.service")) if p.stem != "neurogaze-router"]
    assert {"neurogaze-catalog", "neurogaze-recorder", "neurogaze-trainer"} <= {p.stem for p in units}
    for path in units:
        # The unit's own Environment= lines fill its ${VARIABLES} (configparser keeps only the last one).
        env = dict(line.removeprefix("Environment=").split("=", 1) for line in path.read_text().splitlines()
                   if line.startswith("Environment="))
        words = [env.get(w[2:-1], w) if w.startswith("${") else w
                 for w in _unit_section(path, "Service")["ExecStart"].split()]
        assert words[1:2] == ["-m"] and words[2].startswith("services."), path
        module = words[2]
        assert importlib.util.find_spec(f"{module}.__main__") is not None, f"{path.name}: no module {module}"
        main = importlib.import_module(f"{module}.__main__")
        args = main.parser().parse_args(words[3:]) if hasattr(main, "parser") else None
        if args is not None and hasattr(args, "name"):
            # A service that names itself (the trainer's default is trainer-<host>-<pid>, no role's
            # name): the unit must give it its role's name.
            assert args.name, f"{path.name} runs {module} without --name: it would not be a role access control knows"
            role = args.name
        else:
            role = module.removeprefix("services.")
        assert role in ROLES, f"{path.name} runs as {role!r}, not a role of shared/security/policy.py"
        host = wanted_by.get(path.name)
        if host is not None:
            assert role in DEFAULT_HOST_ROLES[host], f"{path.name} (role {role}) is wanted by the {host} target"
            assert (ROOT / "deploy" / "security" / host / f"{role}.json5").is_file()
        else:  # an optional unit (the live view): still a role some host runs
            assert any(role in roles for roles in DEFAULT_HOST_ROLES.values()), path.name
        drop_in = ROOT / "deploy" / "security" / "systemd" / f"{path.name}.d" / "security.conf"
        assert f"NEUROGAZE_ZENOH_CONFIG_FILE=/etc/neurogaze/security/{role}.json5" in drop_in.read_text(), drop_in
