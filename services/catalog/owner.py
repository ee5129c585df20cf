"""The catalog owner: the one process that holds the DuckDB file, serving SQL and indexing over Zenoh.

DuckDB locks its file against every other process once one holds it for writing, so the catalog has
one owner, this service (``catalog``); everyone else reaches it through
:class:`storage.owner.CatalogClient`, whose docstring describes the two queryables
(``@svc/catalog/sql``, ``@svc/catalog/index``; :func:`shared.keys.catalog_sql`,
:func:`shared.keys.catalog_index`).  An error is a Zenoh error reply
``{"error": "...", "kind": "ReadOnlyError"}`` (the kinds of :data:`storage.owner.ERRORS`).
"""

from __future__ import annotations

import json
import threading
from typing import Any

import zenoh

from shared import keys
from shared.service.shell import Service
from storage.catalog import Catalog, CatalogError
from storage.lake import Lake, LakeError
from storage.owner import ERRORS

__all__ = ["CatalogOwner"]

_JSON = zenoh.Encoding.APPLICATION_JSON


def _request(query: zenoh.Query) -> dict[str, Any]:
    payload = query.payload
    if payload is None:
        return {}
    text = payload.to_bytes()
    if not text.strip():
        return {}
    try:
        data = json.loads(text)
    except ValueError:
        raise CatalogError(f"expected a JSON object as the request, got {text[:60]!r}") from None
    if not isinstance(data, dict):
        raise CatalogError(f"expected a JSON object as the request, got {type(data).__name__}")
    return data


class CatalogOwner:
    """Serves a :class:`Catalog` opened read-write on the bus of ``service``.

    Parameters
    ----------
    service
        A started service named :data:`shared.keys.CATALOG_SERVICE` (its liveliness token is what clients wait for).
    catalog
        The catalog, open for writing.
    lake
        The lake whose files it indexes.
    max_rows
        Most rows one SQL reply carries (``truncated`` is set beyond).
    """

    def __init__(self, service: Service, catalog: Catalog, lake: Lake, *, max_rows: int = 100_000) -> None:
        self.service = service
        self.catalog = catalog
        self.lake = lake
        self.max_rows = max_rows
        self._index_lock = threading.Lock()
        session = service.session
        assert session is not None
        site = service.site
        self._queryables = [
            session.declare_queryable(keys.catalog_sql(site), self._on_sql),
            session.declare_queryable(keys.catalog_index(site), self._on_index),
        ]

    def _reply(self, query: zenoh.Query, key: str, fn: Any) -> None:
        try:
            result = fn(_request(query))
            query.reply(key, json.dumps(result).encode(), encoding=_JSON)
        except LakeError as exc:
            kind = type(exc).__name__ if type(exc).__name__ in ERRORS else "CatalogError"
            self.service.stats.count("requests_refused")
            query.reply_err(json.dumps({"error": str(exc), "kind": kind}).encode(), encoding=_JSON)
        except Exception as exc:  # never let one request take the owner down
            self.service.log.exception("catalog request failed", extra={"key": key})
            query.reply_err(json.dumps({"error": f"internal error: {exc}", "kind": "CatalogError"}).encode(),
                            encoding=_JSON)

    def _on_sql(self, query: zenoh.Query) -> None:
        def run(request: dict[str, Any]) -> dict[str, Any]:
            sql = request.get("sql")
            if not isinstance(sql, str):
                raise CatalogError("expected {'sql': 'SELECT ...', 'params': [...]}, got no 'sql' string")
            params = request.get("params")
            max_rows = min(int(request.get("max_rows") or self.max_rows), self.max_rows)
            self.service.stats.count("sql_queries")
            return self.catalog.query(sql, params, max_rows=max_rows).to_dict()

        self._reply(query, keys.catalog_sql(self.service.site), run)

    def _on_index(self, query: zenoh.Query) -> None:
        def run(request: dict[str, Any]) -> dict[str, Any]:
            paths = request.get("paths")
            with self._index_lock:
                if paths is not None:
                    if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
                        raise CatalogError("expected {'paths': ['relative/path.mcap', ...]}")
                    report = self.catalog.index(self.lake, [self.lake.absolute(p) for p in paths])
                else:
                    report = self.catalog.index(self.lake, rebuild=bool(request.get("rebuild")))
            self.service.stats.count("files_indexed", report.indexed)
            self.service.log.info("indexed", extra={k: v for k, v in report.to_dict().items() if k != "partial"})
            return report.to_dict()

        self._reply(query, keys.catalog_index(self.service.site), run)

    def close(self) -> None:
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                pass
