"""The catalog service: the one DuckDB writer, the model registry's owner, the one answer to ``model/current``.

* :mod:`services.catalog.owner`: :class:`CatalogOwner`, SQL and indexing requests.
* :mod:`services.catalog.registry`: :class:`RegistryOwner` (registry requests, job hand-out to
  trainers, promotions announced) and :class:`SiteModelState` (what ``model/current`` answers).
* ``__main__``: the service shell (``python -m services.catalog`` / ``neurogaze lake serve``).

The clients are in :mod:`storage` (:class:`storage.owner.CatalogClient`,
:class:`storage.registry.client.RegistryClient`).
"""

__all__: list[str] = []
