"""The store package: its ``__init__`` only re-exports what the concern modules define."""

from __future__ import annotations

import ast
from pathlib import Path

import softrom.store

INIT = Path(softrom.store.__file__)


def test_init_holds_only_the_docstring_imports_and_all():
    tree = ast.parse(INIT.read_text(encoding="utf-8"))
    kinds = {type(node).__name__ for node in tree.body[1:]}
    assert isinstance(tree.body[0], ast.Expr) and kinds == {"ImportFrom", "Assign"}
    assigned = [t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets]
    assert assigned == ["__all__"]


def test_every_public_name_comes_from_a_concern_module():
    for name in softrom.store.__all__:
        obj = getattr(softrom.store, name)
        module = getattr(obj, "__module__", None)
        if module is not None and not isinstance(obj, int):
            assert module.startswith("softrom.store.") and module != "softrom.store", name
    assert softrom.store.Store.__module__ == "softrom.store.store"
    assert softrom.store.sha256_file is softrom.store.manifests.sha256_file
    assert softrom.store.MANIFEST_SCHEMA_VERSION == softrom.store.manifests.MANIFEST_SCHEMA_VERSION
