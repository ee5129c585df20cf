"""The layers match the folders (issue 17): an import-rule test on the AST, lazy imports included.

- ``shared/`` (numerics, schemas and keys, signal-file I/O, sources, robot, synthetic subject, the
  service shell, the pipeline API) imports neither ``storage`` nor ``services``;
- ``storage/`` (the lake, the catalog, the registry's tables and clients) imports no service;
- ``services/<name>/`` imports no other service, except ``services/cli``, the ``neurogaze`` command,
  the one place allowed to reach every service.

``KNOWN`` lists the imports that break a rule today (none since the command moved from ``shared/cli``
to ``services/cli``): the test fails on any import that breaks a rule and is not listed, and on a
listed one that is gone (so the list only shrinks).

A service is a thin shell: every ``services/<name>/__main__.py`` is at most :data:`MAX_MAIN_LINES`
lines of wiring.  ``LONG_MAINS`` lists the ones still longer, each with its length today; like
``KNOWN``, it only shrinks: the test fails on a file longer than its entry allows, on a new long one,
and on an entry whose file now fits (remove it then).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

KNOWN: set[tuple[str, str]] = set()

MAX_MAIN_LINES = 200
#: Services whose ``__main__.py`` is being trimmed to MAX_MAIN_LINES (issue 17: their library code
#: moves out), with the most lines each may have until then.  Shrinking only: drop an entry once its
#: file fits.
LONG_MAINS: dict[str, int] = {}


def _imports(path: Path) -> list[str]:
    """Every module ``path`` imports, at the top or inside a function (absolute imports)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append(node.module)
    return out


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _breaks(module: str, imported: str) -> bool:
    top, target = module.split(".")[0], imported.split(".")
    if top == "shared":
        return target[0] in ("storage", "services")
    if top == "storage":
        return target[0] == "services"
    if top == "services" and target[0] == "services" and len(target) > 1:
        own = module.split(".")[1] if "." in module else ""
        return own != "cli" and target[1] != own
    return False


def _known(module: str, imported: str) -> tuple[str, str] | None:
    """The ``KNOWN`` entry covering this import (package prefixes), if any."""
    for mod, imp in KNOWN:
        if (module == mod or module.startswith(mod + ".")) and (imported == imp or imported.startswith(imp + ".")):
            return mod, imp
    return None


def test_the_layers_import_only_downwards():
    new, seen = [], set()
    for top in ("shared", "storage", "services"):
        for path in sorted((ROOT / top).rglob("*.py")):
            module = _module(path)
            for imported in _imports(path):
                if not _breaks(module, imported):
                    continue
                entry = _known(module, imported)
                if entry is None:
                    new.append(f"{path.relative_to(ROOT)}: {module} imports {imported}")
                else:
                    seen.add(entry)
    assert not new, "imports that break the layering (shared < storage < services):\n" + "\n".join(new)
    assert seen == KNOWN, f"no longer imported, remove from KNOWN: {sorted(KNOWN - seen)}"


def test_the_rule_sees_lazy_imports(tmp_path):
    # An import inside a function counts as much as one at the top.
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from storage.lake import Lake\n    import services.decoder\n")
    assert _imports(source) == ["storage.lake", "services.decoder"]
    assert _breaks("shared.x", "storage.lake") and _breaks("storage.x", "services.decoder")
    assert _breaks("services.decoder.core", "services.recorder") and not _breaks("services.cli", "services.recorder")
    assert not _breaks("services.trainer", "storage.retraining") and not _breaks("shared.x", "shared.y")


def test_every_service_main_is_a_thin_shell():
    lengths = {p.parent.name: len(p.read_text().splitlines()) for p in sorted((ROOT / "services").glob("*/__main__.py"))}
    too_long = {name: n for name, n in lengths.items() if n > LONG_MAINS.get(name, MAX_MAIN_LINES)}
    assert not too_long, f"services/<name>/__main__.py over {MAX_MAIN_LINES} lines (or over its LONG_MAINS entry): {too_long}"
    fits = sorted(name for name in LONG_MAINS if lengths.get(name, 0) <= MAX_MAIN_LINES)
    assert not fits, f"now at most {MAX_MAIN_LINES} lines, remove from LONG_MAINS: {fits}"
