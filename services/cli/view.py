"""``neurogaze liveview``: the live view service (``python -m services.liveview``), on any host.

Serves raw and filtered EEG, the PCA inputs, decoded vs. actual position and the robot to Foxglove
over WebSocket (``--host``/``--port``, default ``ws://127.0.0.1:8765``); display only, off unless
started.  Every flag of the service shell applies (``--config``, ``--connect``, ...).
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from services.liveview.__main__ import serve

    return serve(args)


def register(sub: Any) -> None:
    """Add ``neurogaze liveview`` to the command line, with the service's own flags (so ``--help``
    and every flag work as they do for ``python -m services.liveview``)."""
    from services.liveview.options import add_arguments
    from shared.service.config import add_config_arguments

    p = sub.add_parser("liveview", help="serve the live streams to Foxglove over WebSocket (python -m services.liveview)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(add_config_arguments(p))
    p.set_defaults(func=_run)
