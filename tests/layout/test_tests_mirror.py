"""``tests/`` mirrors the packages (issue 17): a test of ``shared`` needs nothing above it.

- ``tests/shared/`` imports neither ``storage`` nor ``services`` and runs no ``python -m services...``;
- ``tests/storage/`` imports no service and runs none;
- tests of the ``neurogaze`` command are under ``tests/services/cli/``, of a service under
  ``tests/services/``; ``tests/integration/`` and ``tests/faults/`` start whole systems.

``KNOWN`` lists the files that break a rule today; the list may only shrink.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: Above-layer references a test folder may not make: (folder, forbidden top-level packages).
RULES = {"shared": ("storage", "services"), "storage": ("services",)}
KNOWN: set[str] = set()


def _references(path: Path) -> set[str]:
    """Top-level packages ``path`` imports (at any depth) or runs with ``-m`` in a subprocess."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
        elif isinstance(node, (ast.List, ast.Tuple)):
            items = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
            for a, b in zip(items, items[1:]):
                if a == "-m":
                    out.add(b.split(".")[0])
    return out


def test_each_test_folder_reaches_only_its_layer_and_below():
    bad, seen = [], set()
    for folder, forbidden in RULES.items():
        for path in sorted((ROOT / "tests" / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            hits = sorted(_references(path) & set(forbidden))
            if not hits:
                continue
            if rel in KNOWN:
                seen.add(rel)
            else:
                bad.append(f"{rel} reaches {', '.join(hits)}: move the test to the folder of the layer it tests")
    assert not bad, "\n".join(bad)
    assert seen == KNOWN, f"no longer breaking a rule, remove from KNOWN: {sorted(KNOWN - seen)}"


def test_the_rule_sees_imports_and_subprocess_modules(tmp_path):
    f = tmp_path / "t.py"
    f.write_text("import storage.lake\ndef t():\n    from services.cli import main\n"
                 "    run([sys.executable, '-m', 'services.cli', 'up'])\n")
    assert _references(f) == {"storage", "services"}
