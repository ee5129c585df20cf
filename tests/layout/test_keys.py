"""Key expressions are spelled in ``shared/keys.py`` only (issue 17).

Every ``neurogaze/<site>/...`` key a service or the storage layer uses comes from a function of
:mod:`shared.keys`; no string literal or f-string in ``storage/`` or ``services/`` starts a key with
``neurogaze/`` or holds a service key's ``@svc`` chunk.  Docstrings may quote keys.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                out.add(id(first.value))
    return out


def _spelled_keys(source: str, filename: str = "<source>") -> list[tuple[int, str]]:
    """(line, text) of every non-docstring string piece that spells a key expression."""
    tree = ast.parse(source, filename=filename)
    skip = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            text = node.value
            if text.startswith("neurogaze/") or "@svc" in text:
                found.append((node.lineno, text))
    return found


def test_keys_are_spelled_in_shared_keys_only():
    found = []
    for top in ("storage", "services"):
        for path in sorted((ROOT / top).rglob("*.py")):
            for line, text in _spelled_keys(path.read_text(), str(path)):
                found.append(f"{path.relative_to(ROOT)}:{line}: {text[:60]!r}")
    assert not found, "key expressions spelled outside shared/keys.py (use a shared.keys function):\n" + "\n".join(found)


def test_the_rule_sees_f_strings_and_spares_docstrings():
    source = '"""neurogaze/lab1/@svc/catalog/sql in prose"""\ndef f(site):\n    return f"neurogaze/{site}/@svc/x/job"\n'
    assert {line for line, _ in _spelled_keys(source)} == {3}
