"""A session's answer to ``model/current`` while no catalog owner is on the bus.

The catalog service (``services.catalog``) is the one answer to ``model/current``: while a session
is live it answers with the model the session announced (:class:`services.catalog.registry.SiteModelState`).
A session run without one (``neurogaze session`` on a bench with no lake, ``neurogaze up --no-record``,
the fault tests) must still give its model to a decoder or a preprocessing service restarted
mid-session (:func:`shared.live.models.follow_current_model`), so the session declares this queryable:
it answers with the session's model only while no catalog owner's liveliness token
(``neurogaze/<site>/@svc/catalog/alive``) is present, and is silent otherwise, so that there is one
answer at a time.  (A catalog owner that starts mid-session asks ``model/current`` once before its
token appears, and so learns the session's model from here.)
"""

from __future__ import annotations

import threading
from typing import Any

from shared import keys, messages

__all__ = ["CurrentModelFallback"]


class CurrentModelFallback:
    """``model/current`` answered with :meth:`set`'s announcement while no catalog owner is up.

    Parameters
    ----------
    session
        An open Zenoh session.
    site
        The site whose ``model/current`` and catalog token are used.
    """

    def __init__(self, session: Any, site: str) -> None:
        from shared.service.bus import message_encoding

        self.site = keys.check_site(site)
        self._encoding = message_encoding(messages.ModelAnnouncement)
        self._msg: Any = None
        self._owners: set[str] = set()  # catalog tokens present (one, unless two lakes share a site)
        self._lock = threading.Lock()
        self._watch = session.liveliness().declare_subscriber(
            keys.service_alive(self.site, keys.CATALOG_SERVICE), self._on_token, history=True)
        self._queryable = session.declare_queryable(keys.model_current(self.site), self._on_query)

    def set(self, msg: Any) -> None:
        """The session's model from now on (the :class:`ModelAnnouncement` it published)."""
        with self._lock:
            self._msg = msg

    @property
    def catalog_up(self) -> bool:
        """Whether a catalog owner's liveliness token is present (this queryable is then silent)."""
        with self._lock:
            return bool(self._owners)

    def _on_token(self, sample: Any) -> None:
        import zenoh

        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._owners.add(str(sample.key_expr))
            else:
                self._owners.discard(str(sample.key_expr))

    def _on_query(self, query: Any) -> None:
        with self._lock:
            msg = None if self._owners else self._msg
        if msg is not None:
            query.reply(keys.model_current(self.site), messages.encode(msg), encoding=self._encoding)

    def close(self) -> None:
        for entity in (self._queryable, self._watch):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass
