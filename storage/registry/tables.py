"""The registry's way into the catalog: one cursor of its own, one lock, JSON columns decoded.

Shared by the registry's parts (:mod:`~storage.registry.models`, :mod:`~storage.registry.jobs`,
:mod:`~storage.registry.scores`), so that their writes are serialised by one lock in the one
writer process.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Sequence
from typing import Any

from storage.catalog import Catalog, ReadOnlyError
from storage.registry.records import RegistryError

__all__ = ["RegistryTables"]

_JSON_FIELDS = ("hyperparameters", "validation", "parameters", "detail")


class RegistryTables:
    """The registry tables of ``catalog`` (migration ``0003_registry.sql``).

    Parameters
    ----------
    catalog
        The catalog; open for writing to change anything (only the catalog owner does), read-only
        for listing.
    clock_ns
        Wall clock, ns since the epoch (injectable for tests).

    Raises
    ------
    RegistryError
        If the catalog predates the registry (schema version below 3).
    """

    def __init__(self, catalog: Catalog, *, clock_ns: Any = time.time_ns) -> None:
        if catalog.schema_version < 3:
            raise RegistryError(f"the catalog {catalog.path} predates the model registry; open it for writing once to migrate")
        self.catalog = catalog
        self.clock_ns = clock_ns
        self.read_only = catalog.read_only
        # One cursor of our own (a second connection to the same database), so that registry calls
        # never wait for the catalog's lock while it indexes a lake; writes are serialised here.
        with catalog._lock:
            self._cur = catalog._con.cursor()
        #: Re-entrant: a compound operation (promote, finish) holds it across its reads and writes.
        self.lock = threading.RLock()

    def now_ns(self) -> int:
        return int(self.clock_ns())

    def require_writable(self) -> None:
        if self.read_only:
            raise ReadOnlyError(f"the catalog {self.catalog.path} is open read-only; the registry writes through "
                                "the catalog owner (`neurogaze lake serve`)")

    def rows(self, sql: str, params: Sequence[Any] | None = None) -> list[dict[str, Any]]:
        """The rows of a query as dicts, JSON columns decoded."""
        with self.lock:
            result = self._cur.execute(sql, params)
            names = [d[0] for d in result.description or []]
            rows = [dict(zip(names, row)) for row in result.fetchall()]
        for row in rows:
            for key in _JSON_FIELDS:
                if isinstance(row.get(key), str):
                    row[key] = json.loads(row[key])
        return rows

    def execute(self, sql: str, params: Sequence[Any] | None = None) -> None:
        """One write (refused on a read-only catalog)."""
        self.require_writable()
        with self.lock:
            self._cur.execute(sql, params)

    def close(self) -> None:
        with self.lock:
            self._cur.close()
