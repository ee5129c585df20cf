"""The live view's flags, and their checks (``python -m services.liveview``, ``neurogaze liveview``)."""

from __future__ import annotations

import argparse

from shared.robot.names import ARM_NAMES
from shared.service import ConfigError, service_parser

__all__ = ["add_arguments", "check_arguments", "parser"]


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The live view's own flags (the service shell's are added by :func:`parser`)."""
    p.add_argument("--host", default="127.0.0.1", help="address the Foxglove WebSocket server binds (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="its port (default 8765; 0 picks a free one)")
    p.add_argument("--tick-hz", type=float, default=25.0, help="display updates per second (default 25)")
    p.add_argument("--decimate", type=int, default=10, help="500 Hz samples per displayed point (default 10)")
    p.add_argument("--backlog", type=int, default=1024, help="messages kept per slow Foxglove client (default 1024)")
    p.add_argument("--arm", choices=ARM_NAMES,
                   help="draw this arm (default: the arm the robot announces on robot/info; until it does, "
                        "[robot] arm of the configuration, pa10)")
    p.add_argument("--nice", type=int, default=10,
                   help="scheduling niceness added to this process (default 10: the real-time chain comes first)")
    return p


def parser(prog: str, description: str | None) -> argparse.ArgumentParser:
    """The service shell's flags and :func:`add_arguments`', ``description`` shown verbatim."""
    p = service_parser("liveview")
    p.prog = prog
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = description
    return add_arguments(p)


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse out-of-range flags with a :class:`ConfigError` naming the flag."""
    if not (0.5 <= args.tick_hz <= 250.0):
        raise ConfigError(f"--tick-hz must be between 0.5 and 250, got {args.tick_hz}")
    if args.decimate < 1:
        raise ConfigError(f"--decimate must be at least 1, got {args.decimate}")
    if not (0 <= args.port <= 65535):
        raise ConfigError(f"--port must be 0-65535, got {args.port}")
    if args.backlog < 1:
        raise ConfigError(f"--backlog must be at least 1, got {args.backlog}")
    if not (0 <= args.nice <= 19):
        raise ConfigError(f"--nice must be 0-19, got {args.nice}")
