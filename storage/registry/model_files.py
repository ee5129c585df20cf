"""The registry's files beside the session files: what a catalog rebuilt from nothing gets back.

``<lake>/_models/<subject>/<version>.json``
    the exact bytes of a model file (their SHA-256 names the version);
``<lake>/_models/<subject>/<version>.entry.json``
    its registry row (:class:`~storage.registry.records.ModelEntry`);
``<lake>/_models/promotions.jsonl``
    every promotion, one JSON line each, appended and fsynced.

Files are written through a temporary file and a rename (never half a file).  No catalog here:
:meth:`storage.registry.models.ModelRegistry.sync_from_files` puts what these files hold back
into the tables.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

from storage.lake import Lake
from storage.registry.records import MODELS_DIR, PROMOTIONS_FILE, ModelEntry, Promotion, RegistryError

__all__ = ["ModelFiles"]


class ModelFiles:
    """The ``_models`` folder of ``lake``."""

    def __init__(self, lake: Lake) -> None:
        self.lake = lake

    @property
    def root(self) -> Path:
        """``<lake>/_models``."""
        return self.lake.root / MODELS_DIR

    def model_path(self, subject: str, version: str) -> Path:
        return self.root / subject / f"{version}.json"

    def write_model(self, entry: ModelEntry, payload: bytes) -> None:
        """The model's bytes at ``entry.file``, then its entry beside them."""
        path = self.lake.absolute(entry.file)
        _write_atomic(path, payload)
        _write_atomic(path.with_name(f"{entry.model_version}.entry.json"), json.dumps(entry.to_dict(), indent=1).encode())

    def read_model(self, entry: ModelEntry) -> bytes:
        """The file of ``entry``, checked against its registered SHA-256."""
        path = self.lake.absolute(entry.file)
        try:
            payload = path.read_bytes()
        except OSError as exc:
            raise RegistryError(f"the file of model {entry.model_version} ({path}) cannot be read: {exc.strerror or exc}") from None
        if hashlib.sha256(payload).hexdigest() != entry.sha256:
            raise RegistryError(f"the file of model {entry.model_version} ({path}) does not match its registered SHA-256")
        return payload

    def has_model_file(self, entry: ModelEntry) -> bool:
        return self.lake.absolute(entry.file).is_file()

    def append_promotion(self, promotion: Promotion) -> None:
        _append_line(self.root / PROMOTIONS_FILE, json.dumps(promotion.to_dict(), sort_keys=True))

    def entries(self) -> Iterator[ModelEntry]:
        """Every readable entry file, in path order (a torn or foreign one is skipped: its model can be
        registered again by hand)."""
        if not self.root.is_dir():
            return
        for entry_file in sorted(self.root.glob("*/*.entry.json")):
            try:
                yield ModelEntry.from_dict(json.loads(entry_file.read_text(encoding="utf-8")))
            except (OSError, ValueError, TypeError):
                continue

    def promotions(self) -> Iterator[Promotion]:
        """Every readable line of ``promotions.jsonl``, in order."""
        lines = self.root / PROMOTIONS_FILE
        if not lines.is_file():
            return
        for line in lines.read_text(encoding="utf-8").splitlines():
            try:
                yield Promotion.from_dict(json.loads(line))
            except (ValueError, TypeError):
                continue


def _write_atomic(path: Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` through a temporary file and a rename (never half a file)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_file() and path.read_bytes() == payload:
            return
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(payload)
        os.replace(tmp, path)
    except OSError as exc:
        raise RegistryError(f"cannot write {path}: {exc.strerror or exc}") from None


def _append_line(path: Path, line: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise RegistryError(f"cannot append to {path}: {exc.strerror or exc}") from None
