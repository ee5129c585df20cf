"""``neurogaze router``: a Zenoh router for neurogaze, as a Python session in router mode.

The Rust ``zenohd`` is not on PyPI (and takes minutes to build), while a Python session in
``mode="router"`` routes just as well between clients and across hosts.  It runs in the service
shell, so it has a liveliness token (``neurogaze/<site>/@svc/router/alive``), a health queryable,
JSON logs and a clean stop on SIGINT/SIGTERM::

    neurogaze router --listen tcp/127.0.0.1:7447
    neurogaze router --listen tcp/10.0.0.1:7447 --connect tcp/10.0.0.2:7447   # join another host's router
"""

from __future__ import annotations

import argparse
from typing import Any

from shared.service.config import add_config_arguments

__all__ = ["register", "run_router"]


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    # --listen / --connect set the [router] section, which is what the router's session uses.
    return {"router.listen": args.listen, "router.connect": args.connect}


def run_router(args: argparse.Namespace) -> int:
    """Run the router until SIGINT/SIGTERM; returns the exit code."""
    from services.cli import UserError
    from shared.service.bus import BusError
    from shared.service.config import ConfigError, config_from_args
    from shared.service.shell import Service

    if args.mode not in (None, "router"):
        raise UserError(f"neurogaze router always runs in router mode, got --mode {args.mode}")
    try:
        config = config_from_args(args, _overrides(args))
        values = dict(config.values)
        # The router's session takes its endpoints from [router]; the rest of [zenoh] still applies.
        values["zenoh"] = {**config.section("zenoh"), "listen": config.section("router")["listen"],
                           "connect": config.section("router")["connect"]}
        config = type(config)(values=values, sources=config.sources)
        with Service(args.name, config, mode="router") as service:
            return service.run()
    except (ConfigError, BusError, ValueError) as exc:
        raise UserError(str(exc)) from None


def register(subparsers: Any) -> None:
    """Add ``neurogaze router`` to the command line."""
    parser = subparsers.add_parser(
        "router",
        help="run a Zenoh router for the neurogaze services (a Python session in router mode)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_arguments(parser)
    parser.add_argument("--name", default="router", help="service name of this router (default: router)")
    parser.set_defaults(func=run_router)
