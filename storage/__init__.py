"""neurogaze storage: the data lake, one MCAP file per session, indexed in a DuckDB catalog.

One module per concept (import what you use; this package imports nothing on its own, so the
acquisition service can load :mod:`storage.replay` without DuckDB):

* :mod:`storage.lake`: the lake root (``--lake``, ``NEUROGAZE_LAKE``, ``[lake] root``) and its
  layout ``<root>/<subject>/<YYYY-MM-DD>/<session>.mcap``.
* :mod:`storage.mcap_writer`: :class:`SessionWriter`, chunks by time and size, schemas embedded,
  clear errors for a full disk.
* :mod:`storage.mcap_reader`: :func:`read_summary`, :func:`verify_file` (CRCs), :func:`iter_messages`.
* :mod:`storage.session_log`: the metadata records and attachments a session file carries.
* :mod:`storage.recorder`: :class:`Recorder`, the recorder service's logic (no bus).
* :mod:`storage.recover`: :func:`recover_file` for files a crash left unfinished.
* :mod:`storage.facts`, :mod:`storage.catalog`: the catalog rows of a file; :class:`Catalog`
  (migrations in ``storage/migrations``, indexing, read-only SQL); :mod:`storage.queries`, the
  named example queries.
* :mod:`storage.owner`: :class:`CatalogClient`, the client of the catalog owner (the ``catalog``
  service, ``services.catalog``) over Zenoh.
* :mod:`storage.registry`: the model registry's tables and model files (:class:`Registry`), and
  :mod:`storage.registry.client`, its client over Zenoh; :mod:`storage.retraining`: which recorded
  sessions a retraining job reads, and their samples.
* :mod:`storage.export`: BDF, CSV and Parquet export; :mod:`storage.replay`: a session file as an
  acquisition source.

``storage/README.md`` describes the lake for users: layout, file contents, catalog schema, queries.
"""

__all__: list[str] = []
