"""``python -m services.catalog`` / ``neurogaze lake serve``: the catalog owner and the model registry.

A thin shell around :class:`services.catalog.owner.CatalogOwner` and
:class:`services.catalog.registry.RegistryOwner`::

    neurogaze lake serve [--lake DIR] [--catalog FILE]     # the same as python -m services.catalog

It opens the lake's DuckDB catalog for writing (DuckDB lets one process hold it; a second owner
exits with the holder's pid), brings it up to date with the lake's files, restores the registry from
the model files if the catalog lacks them, then serves SQL, indexing and registry requests, hands
retraining jobs to trainers and answers ``model/current``, until SIGINT/SIGTERM.  The liveliness
token (``neurogaze/<site>/@svc/catalog/alive``) appears only once all of that is in place.

Exit codes: 0 after a clean stop; 2 for a configuration, Zenoh or lake problem (one line on stderr,
``<prog>: error: ...``; the catalog held by another process is one of them).
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from shared import keys
from shared.service.config import add_config_arguments

if TYPE_CHECKING:  # DuckDB and Zenoh wait until the owner runs, not for `neurogaze --help`
    from shared.service import Service

NAME = keys.CATALOG_SERVICE

__all__ = ["NAME", "parser", "run", "run_args", "main"]


def run(svc: Service, args: argparse.Namespace, *, catalog: Any, lake: Any, report: Any = None,
        prog: str = NAME) -> int:
    """The owner's body: serve the open ``catalog`` of ``lake`` and the registry until stopped."""
    from services.catalog.owner import CatalogOwner
    from services.catalog.registry import serve_registry
    from storage.lake import LakeError

    if report is not None:
        svc.log.info("catalog", extra={"path": str(lake.catalog), "lake": str(lake.root),
                                       **{k: v for k, v in report.to_dict().items() if k != "partial"},
                                       "partial": len(report.partial)})
    try:
        owner = CatalogOwner(svc, catalog, lake, max_rows=int(svc.config.section("lake")["max_rows"]))
        try:
            registry = serve_registry(svc, catalog, lake)  # the catalog's one writer serves the registry too
            try:
                return svc.run()
            finally:
                registry.close()
        finally:
            owner.close()
    except LakeError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


def parser(prog: str = "python -m services.catalog") -> argparse.ArgumentParser:
    """The owner's flags on top of the service shell's (``neurogaze lake serve`` takes the same)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--lake", metavar="DIR", help="lake root (default: $NEUROGAZE_LAKE, [lake] root, "
                   "~/.local/share/neurogaze/lake)")
    p.add_argument("--catalog", metavar="FILE", help="catalog file (default: <lake>/catalog.duckdb)")
    add_config_arguments(p)
    return p


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {"lake.catalog": args.catalog}


def run_args(args: argparse.Namespace, *, prog: str = NAME) -> int:
    """Run the owner for flags already parsed by :func:`parser`; errors are said as ``<prog>: error: ...``.

    The catalog is opened and brought up to date before the service joins the bus, so a second owner
    (the catalog held by another process) exits without ever appearing on it.
    """
    from shared.service import run_service
    from shared.service.config import ConfigError, config_from_args
    from storage.catalog import Catalog
    from storage.lake import LakeError, lake_from_section

    try:
        lake = lake_from_section(config_from_args(args, _overrides(args)).section("lake"), args.lake)
        catalog = Catalog(lake.catalog, external_access=False)
    except (ConfigError, LakeError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    with catalog:
        try:
            report = catalog.index(lake)
        except LakeError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        return run_service(prog, lambda svc, a: run(svc, a, catalog=catalog, lake=lake, report=report, prog=prog),
                           args, overrides=_overrides, name_of=lambda _config: NAME)


def main(argv: list[str] | None = None) -> int:
    return run_args(parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
