"""Imports run one way: studies -> estimation -> factors. Walks every module's import statements
(including those inside functions) with the standard library's parser."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"factors": ("estimation", "studies"), "estimation": ("studies",)}


def _imports(path: Path, package: str):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: within the package itself
                yield node.lineno, package
            elif node.module:
                yield node.lineno, node.module.split(".")[0]


def test_no_import_runs_upward():
    bad = []
    for package, banned in FORBIDDEN.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            for line, top in _imports(path, package):
                if top in banned:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {top}")
    assert not bad, "\n".join(bad)
