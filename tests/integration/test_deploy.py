"""deploy/: every role config loads, the router configs agree with them, the systemd units are sound.

The three-host layout itself runs in ``test_netns.py`` (a network namespace per host); here each file
is checked on its own: through :func:`shared.service.load_config` (which refuses unknown keys and
wrong types), through Zenoh's own config parser (which refuses unknown keys), and, for the units,
through ``systemd-analyze verify``.
"""

from __future__ import annotations

import argparse
import configparser
import importlib
import importlib.util
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from services.cli import build_parser
from shared.service import ZenohSettings, load_config
from tests.setting import unavailable

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
ROLES = {
    "amplifier": ("10.200.0.1", ("router", "acquisition")),
    "compute": ("10.200.0.2", ("router", "preprocessing", "decoder", "catalog", "recorder", "trainer")),
    "robot": ("10.200.0.3", ("router", "controller", "simulator")),
}
PREFIX = "/opt/neurogaze"  # where deploy/README.md installs the checkout and its .venv


def _role(name: str):
    # An empty environment: a NEUROGAZE_* variable of the machine running the tests must not mask the file.
    return load_config(DEPLOY / "roles" / f"{name}.toml", environ={})


@pytest.mark.parametrize("role", sorted(ROLES))
def test_role_config_loads_and_points_services_at_their_own_router(role):
    cfg = _role(role)
    address = ROLES[role][0]
    zen, router = cfg.section("zenoh"), cfg.section("router")
    assert cfg.sources["zenoh.connect"].endswith(f"{role}.toml")  # the file was applied, not the defaults
    assert zen["mode"] == "peer" and zen["multicast_scouting"] == "off"
    # Services reach only this host's router, on loopback, and listen on loopback only.
    loopback_router = [e for e in router["listen"] if e.startswith("tcp/127.0.0.1:")]
    assert zen["connect"] == loopback_router and len(loopback_router) == 1
    assert all(e.startswith("tcp/127.0.0.1:") for e in zen["listen"])
    assert f"tcp/{address}:7447" in router["listen"]
    assert not any("0.0.0.0" in e for e in router["listen"] + zen["listen"])
    settings = ZenohSettings.from_config(cfg)
    assert not settings.multicast
    assert settings.to_zenoh().get_json("mode") == '"peer"'


def test_routers_dial_only_endpoints_other_hosts_listen_on():
    listening = {role: set(_role(role).section("router")["listen"]) for role in ROLES}
    dialled = {role: _role(role).section("router")["connect"] for role in ROLES}
    assert sorted(dialled["compute"]) == ["tcp/10.200.0.1:7447", "tcp/10.200.0.3:7447"]
    for role, endpoints in dialled.items():
        for endpoint in endpoints:
            owners = [r for r, eps in listening.items() if endpoint in eps]
            assert owners and role not in owners, (role, endpoint)
    # Every host is reachable from the hub (compute), so the routed network is connected.
    assert {r for r in ROLES if listening[r] & set(dialled["compute"])} == {"amplifier", "robot"}


@pytest.mark.parametrize("role", sorted(ROLES))
def test_router_json5_loads_in_zenoh_and_agrees_with_the_toml(role):
    path = DEPLOY / "zenoh" / f"{role}-router.json5"
    conf = zenoh.Config.from_file(str(path))  # Zenoh refuses unknown keys
    router = _role(role).section("router")
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == router["listen"]
    assert json.loads(conf.get_json("connect/endpoints")) == router["connect"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/exit_on_failure")) is False
    # What `neurogaze router --config <role>.toml --zenoh-config <json5>` builds on top of the file.
    settings = ZenohSettings(mode="router", listen=tuple(router["listen"]), connect=tuple(router["connect"]),
                             multicast_scouting="off", config_file=str(path))
    merged = settings.to_zenoh()
    assert json.loads(merged.get_json("listen/endpoints")) == router["listen"]
    assert json.loads(merged.get_json("scouting/gossip/multihop")) is False


def _unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read(path)
    return parser


def _services() -> list[Path]:
    return sorted((DEPLOY / "systemd").glob("neurogaze-*.service"))


def test_every_service_has_a_unit_running_the_real_command_on_the_config_path():
    units = {p.stem.removeprefix("neurogaze-"): p for p in _services()}
    needed = {name for _, names in ROLES.values() for name in names} | {"liveview"}
    assert needed <= set(units), sorted(needed - set(units))
    parser = build_parser()
    commands = {c for a in parser._actions if isinstance(a, argparse._SubParsersAction) for c in a.choices}
    for name, path in units.items():
        service = _unit(path)["Service"]
        exec_start = service["ExecStart"].split()
        if name == "router":
            assert exec_start[:2] == [f"{PREFIX}/.venv/bin/neurogaze", "router"] and "router" in commands
            flags = exec_start[2:]
        else:
            assert exec_start[:3] == [f"{PREFIX}/.venv/bin/python", "-m", f"services.{name}"], path
            assert importlib.util.find_spec(f"services.{name}.__main__") is not None, name
            flags = exec_start[3:]
        # Templated on the config path: one unit for every host, the role is the file it is given.
        assert flags[:2] == ["--config", "${NEUROGAZE_CONFIG}"], path
        # (Environment= repeats, which configparser folds into the last one: read the lines themselves.)
        assert "Environment=NEUROGAZE_CONFIG=/etc/neurogaze/neurogaze.toml" in path.read_text().splitlines()
        assert service["KillSignal"] == "SIGTERM" and service["Restart"] == "on-failure"


def test_unit_commands_parse_their_flags():
    # What each ExecStart passes, with the unit's variables filled in, is accepted by the command
    # (a flag the command does not know would make the service fail at every start).
    env = {"NEUROGAZE_CONFIG": str(DEPLOY / "roles" / "compute.toml"),
           "NEUROGAZE_ZENOH_CONFIG_FILE": str(DEPLOY / "zenoh" / "compute-router.json5"),
           "NEUROGAZE_LIVEVIEW_HOST": "127.0.0.1", "NEUROGAZE_LIVEVIEW_PORT": "8765"}
    from shared.service import service_parser

    for path in _services():
        words = _unit(path)["Service"]["ExecStart"].split()
        words = [env.get(w[2:-1], w) if w.startswith("${") else w for w in words]
        if words[1] == "router":
            args = build_parser().parse_args(words[1:])
            assert args.config == env["NEUROGAZE_CONFIG"] and args.zenoh_config == env["NEUROGAZE_ZENOH_CONFIG_FILE"]
        elif words[2] == "services.liveview":
            from services.liveview.__main__ import parser

            args = parser().parse_args(words[3:])
            assert args.config == env["NEUROGAZE_CONFIG"] and args.port == 8765
        else:
            # A service with flags of its own (recorder, catalog, trainer) has a parser() for them; the
            # five real-time services take exactly the service shell's (shared.service.service_parser).
            module = importlib.import_module(f"{words[2]}.__main__")
            own = getattr(module, "parser", None)
            p = own() if own is not None else service_parser(words[2].removeprefix("services."))
            args = p.parse_args(words[3:])
            assert args.config == env["NEUROGAZE_CONFIG"]


@pytest.mark.parametrize("role", sorted(ROLES))
def test_role_target_wants_exactly_its_services(role):
    unit = _unit(DEPLOY / "systemd" / f"neurogaze-{role}.target")["Unit"]
    assert unit["Wants"].split() == [f"neurogaze-{n}.service" for n in ROLES[role][1]]
    for name in ROLES[role][1]:
        assert (DEPLOY / "systemd" / f"neurogaze-{name}.service").is_file()


def test_units_pass_systemd_analyze_verify(tmp_path):
    if shutil.which("systemd-analyze") is None:
        unavailable("systemd-analyze is not installed")
    # The units name the install prefix of deploy/README.md; verify them pointed at this checkout, the
    # one change made, so that systemd can check that the command exists.
    venv_bin = Path(sys.executable).parent
    for path in [*_services(), *sorted((DEPLOY / "systemd").glob("*.target"))]:
        text = path.read_text().replace(f"{PREFIX}/.venv/bin", str(venv_bin)).replace(f"={PREFIX}", f"={ROOT}")
        (tmp_path / path.name).write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *sorted(str(p) for p in tmp_path.iterdir())],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # Unknown keys or bad values are only warnings for systemd: none may appear.
    assert r.stderr.strip() == "", r.stderr


def test_readme_names_only_files_that_exist():
    text = (DEPLOY / "README.md").read_text()
    named = set(re.findall(r"deploy/[\w./-]+\.(?:toml|json5|service|target)", text))
    assert len(named) >= 9, named
    missing = sorted(n for n in named if not (ROOT / n).exists())
    assert not missing, missing
