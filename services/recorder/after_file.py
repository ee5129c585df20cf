"""What follows each file the recorder finishes, off the recording path: its report, then its indexing.

The recorder's writer hands each finished file to :meth:`AfterFile.submit` and never waits: the
queue is bounded (:data:`AFTER_FILE_CAPACITY` files) and, when full, the newest file's report and
index are skipped and counted (``after_file_skipped``), never the file; `neurogaze lake index` and
`neurogaze lake report` catch up.
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Any

__all__ = ["AFTER_FILE_CAPACITY", "REPORT_TIMEOUT_S", "AfterFile"]

#: Finished files waiting for their report and index.
AFTER_FILE_CAPACITY = 64
#: A report reads the test phase of one file: hours of it take minutes.
REPORT_TIMEOUT_S = 600.0


class AfterFile:
    """What follows each finished file, off the recording path: its report, then its indexing.

    The report is made by a child process at niceness 10 (:class:`storage.session_report.ReportProcess`):
    one that fails or times out is logged and counted (``reports_failed``), and the file, already
    closed and renamed, is indexed all the same.  Reporting comes first, so that a session the
    catalog lists has its report beside it.
    """

    def __init__(self, svc: Any, lake: Any, *, index: bool, report: bool) -> None:
        from storage.owner import CatalogClient
        from storage.session_report import ReportProcess

        self._client = CatalogClient
        self.svc = svc
        self.lake = lake
        self.index = index
        self.reports = ReportProcess(timeout_s=REPORT_TIMEOUT_S) if report else None
        # Bounded, one entry per finished file; when full (reports far behind), the new file's report
        # and index are skipped and counted (``after_file_skipped``), never the file itself: the
        # recorder's writer never waits here, and `neurogaze lake index` / `lake report` catch up.
        self.queue: queue.Queue[Path | None] = queue.Queue(maxsize=AFTER_FILE_CAPACITY)
        self.no_more_reports = threading.Event()
        self.thread = threading.Thread(target=self._run, name="recorder after-file", daemon=True)
        self.thread.start()

    def submit(self, path: Path) -> None:
        try:
            self.queue.put_nowait(path)
        except queue.Full:
            self.svc.stats.count("after_file_skipped")
            self.svc.log.warning("no report or index for this file: the after-file queue is full; "
                                 "run `neurogaze lake index` and `neurogaze lake report`",
                                 extra={"path": self.lake.relative(path), "capacity": AFTER_FILE_CAPACITY})

    def _run(self) -> None:
        while True:
            path = self.queue.get()
            if path is None:
                return
            rel = self.lake.relative(path)
            if self.reports is not None and self.no_more_reports.is_set():
                self.svc.log.info("no report: the recorder is stopping; `neurogaze lake report` makes it",
                                  extra={"path": rel})
            elif self.reports is not None:
                try:
                    html = self.reports.make(path)
                    self.svc.stats.count("reports_written")
                    self.svc.log.info("report written", extra={"path": rel, "report": self.lake.relative(html)})
                except Exception as exc:  # a ReportError, or anything else: the file is safe either way
                    self.svc.stats.count("reports_failed")
                    self.svc.log.warning("no report", extra={"path": rel, "error": str(exc)})
            if self.index:
                self._index(path, rel)

    def _index(self, path: Path, rel: str) -> None:
        session = self.svc.session
        if session is None:
            return
        client = self._client(session, self.svc.site, timeout=30.0)
        if not client.wait(0.5):
            self.svc.log.info("no catalog owner; index later with `neurogaze lake index`", extra={"path": rel})
            return
        try:
            report = client.index([rel])
            self.svc.stats.count("files_indexed", report.indexed)
            self.svc.log.info("indexed by the catalog owner", extra={"path": rel, "errors": report.errors})
        except Exception as exc:  # a LakeError, or Zenoh failing: indexing is a convenience
            self.svc.log.warning("catalog owner could not index", extra={"path": rel, "error": str(exc)})

    def close(self, timeout: float, *, reports: bool = True) -> None:
        """Finish what is queued within ``timeout`` s (without starting a report, if not ``reports``);
        a report still running then is stopped."""
        if not reports:
            self.no_more_reports.set()
        self.queue.put(None)  # waits for room: the worker keeps draining
        self.thread.join(timeout)
        if self.thread.is_alive() and self.reports is not None:
            self.reports.stop()
            self.thread.join(5.0)
