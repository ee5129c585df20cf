"""Real-time scheduling (Linux ``SCHED_FIFO``) for the threads of the 500 Hz path.

One place asks the kernel for it: the service shell (``[service] realtime_priority``), the
simulator's stepping loop (``[simulator] realtime_priority``), ``neurogaze robot --realtime`` and
``neurogaze up``'s check of what this user may do.  A paced loop sleeps most of each period, so
``SCHED_FIFO`` costs other processes little, while it keeps a busy 2-core machine from preempting the
loop past its deadline.  It needs root, ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` (``ulimit -r``) of
at least the priority.
"""

from __future__ import annotations

import os
import threading

__all__ = ["HINT", "fifo_refusal", "leave_fifo", "request_fifo", "request_realtime_priority"]

HINT = ("needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority "
        "(ulimit -r; systemd: LimitRTPRIO= and AmbientCapabilities=CAP_SYS_NICE)")


def request_fifo(priority: int) -> str | None:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (threads it starts later inherit
    it); returns None if granted, else why not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as exc:
        return str(exc)
    return None


def leave_fifo() -> None:
    """Put the calling thread back under the ordinary scheduler (always allowed)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def request_realtime_priority(priority: int = 10) -> bool:
    """:func:`request_fifo` for the calling thread; True if granted."""
    return request_fifo(priority) is None


def fifo_refusal(priority: int) -> str | None:
    """Whether this user may run threads under ``SCHED_FIFO`` at ``priority``, tried on a thread of
    its own that then goes back to the ordinary scheduler: None if allowed, else why not."""
    outcome: list[str | None] = []

    def attempt() -> None:
        refused = request_fifo(priority)
        if refused is None:
            leave_fifo()
        outcome.append(refused)

    probe = threading.Thread(target=attempt, name="realtime probe")
    probe.start()
    probe.join()
    return outcome[0]
