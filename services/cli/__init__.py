"""The ``neurogaze`` command line.

Each sub-command group lives in its own module of this package, exposing ``register(subparsers)``;
``main`` wires them together.  A command returns an exit code; a :class:`UserError` raised anywhere
becomes one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["UserError", "main"]

# Modules contributing sub-commands; each defines register(subparsers).
_COMMAND_MODULES = ("services.cli.offline", "services.cli.subject", "services.cli.robot", "services.cli.bus", "services.cli.live", "services.cli.lake", "services.cli.view", "services.cli.deploy", "services.cli.models")


class UserError(Exception):
    """A problem with the user's input (file, flag, data) worth one clear line, not a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="neurogaze",
        description="Decode where a person looks into 3-D robot motion from low-frequency surface EEG.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # module not written yet: its commands are simply absent
                continue
            raise
        module.register(sub)
    return parser


#: Commands handed their arguments untouched: each is a service with its own parser (argparse's
#: REMAINDER would refuse a leading flag such as ``--connect``, python/cpython#61252).
PASSTHROUGH = {name: f"services.{name}.__main__" for name in
               ("acquisition", "preprocessing", "decoder", "controller", "simulator")}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASSTHROUGH:
        module = importlib.import_module(PASSTHROUGH[argv[0]])
        return int(module.main(argv[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"neurogaze {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
