"""The catalog owner's client: SQL and indexing requests to the one process that holds the DuckDB file.

DuckDB locks its file against every other process once one holds it for writing, so the catalog
has one owner (the ``catalog`` service, ``python -m services.catalog`` or ``neurogaze lake serve``:
:class:`services.catalog.owner.CatalogOwner`), and everyone else (the recorder after each session,
``neurogaze lake sql|index|ls`` on any host, the session asking where it was recorded) reaches it
with :class:`CatalogClient` through two queryables under the owner's own keys:

``neurogaze/<site>/@svc/catalog/sql`` (:func:`shared.keys.catalog_sql`)
    request ``{"sql": "SELECT ...", "params": [...], "max_rows": N}``, reply
    :meth:`storage.catalog.QueryResult.to_dict` as JSON; read-only (see :mod:`storage.catalog`).
``neurogaze/<site>/@svc/catalog/index`` (:func:`shared.keys.catalog_index`)
    request ``{"paths": ["<relative path>", ...]}`` (files just finished), ``{}`` (the whole
    lake, incremental) or ``{"rebuild": true}``; reply :meth:`IndexReport.to_dict`.

An error is a Zenoh error reply ``{"error": "...", "kind": "ReadOnlyError"}``, re-raised by
:class:`CatalogClient` as the same exception class.  Paths travel relative to the lake root, so a
recorder and an owner on different hosts sharing the lake under different mount points agree.

The ``@svc`` chunk keeps these keys out of every ``neurogaze/<site>/**`` subscription (the
recorder's included).
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from shared import keys
from shared.service.discovery import wait_for_service
from storage.catalog import CatalogError, CatalogLocked, IndexReport, QueryResult, ReadOnlyError

__all__ = ["OWNER_SERVICE", "ERRORS", "CatalogClient"]

#: The catalog owner's service name (:data:`shared.keys.CATALOG_SERVICE`).
OWNER_SERVICE = keys.CATALOG_SERVICE
#: The exception classes an error reply names (``{"error": ..., "kind": ...}``).
ERRORS: dict[str, type[CatalogError]] = {
    "ReadOnlyError": ReadOnlyError, "CatalogLocked": CatalogLocked, "CatalogError": CatalogError,
}
_JSON = zenoh.Encoding.APPLICATION_JSON


class CatalogClient:
    """Reaches the catalog owner of ``site`` over an open Zenoh ``session``.

    Parameters
    ----------
    session
        An open Zenoh session.
    site
        The owner's site.
    timeout
        Seconds to wait for a reply (indexing a large lake from scratch takes longer: pass more).
    """

    def __init__(self, session: zenoh.Session, site: str, *, timeout: float = 30.0) -> None:
        self.session = session
        self.site = keys.check_site(site)
        self.timeout = timeout

    def wait(self, timeout: float) -> bool:
        """True once the owner's liveliness token is seen, False after ``timeout`` seconds."""
        try:
            wait_for_service(self.session, self.site, keys.CATALOG_SERVICE, timeout)
        except TimeoutError:
            return False
        return True

    def _call(self, key: str, request: dict[str, Any], timeout: float | None) -> dict[str, Any]:
        wait = self.timeout if timeout is None else timeout
        problems = []
        for reply in self.session.get(key, payload=json.dumps(request).encode(), encoding=_JSON, timeout=wait):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            raw = reply.err.payload.to_bytes() if reply.err is not None else b""
            try:
                err = json.loads(raw)
                raise ERRORS.get(err.get("kind", ""), CatalogError)(err.get("error", "unknown error"))
            except ValueError:
                problems.append(raw.decode(errors="replace"))
        detail = "; ".join(problems) or "no reply"
        raise CatalogError(f"the catalog owner on site {self.site!r} did not answer on {key} within {wait:g} s: {detail}")

    def sql(self, sql: str, params: list[Any] | None = None, *, max_rows: int | None = None,
            timeout: float | None = None) -> QueryResult:
        """Run a read-only query on the owner's catalog."""
        request: dict[str, Any] = {"sql": sql, "params": params}
        if max_rows is not None:
            request["max_rows"] = max_rows
        return QueryResult.from_dict(self._call(keys.catalog_sql(self.site), request, timeout))

    def index(self, paths: list[str] | None = None, *, rebuild: bool = False,
              timeout: float | None = None) -> IndexReport:
        """Ask the owner to index ``paths`` (relative to the lake root), or the whole lake."""
        request: dict[str, Any] = {"rebuild": True} if rebuild else ({"paths": paths} if paths is not None else {})
        return IndexReport(**self._call(keys.catalog_index(self.site), request, timeout))
