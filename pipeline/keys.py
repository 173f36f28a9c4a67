"""Cache keys: what makes an artifact (or a stored closed-loop run) what it is.

``cache_key(kind, parameters, inputs, code)`` is the SHA-256 of the canonical JSON of

* ``kind`` — the stage name, or the kind of run (``"control"``);
* ``parameters`` — every setting that can change the result, defaults filled in; a
  :class:`~pathlib.Path` value stands for its file's *content* (name and SHA-256), so an
  edited mesh or reference CSV gives a new key and the same file elsewhere gives the same;
* ``inputs`` — ``{stage: key}`` of the input artifacts;
* ``code`` — the :func:`code digest <CodeIndex.digest>` of the code that computes it.

Code digest
-----------
The digest of a module covers its source and, transitively, every softrom module it imports
(lazy imports inside functions included), each taken *without comments and docstrings*
(the module is parsed and printed back by :mod:`ast`), so a docstring edit changes no key
and a changed line changes the keys of exactly the stages whose code reaches it. Importing
``softrom.a.b`` depends on the module ``softrom.a.b`` alone, not on the package
``softrom.a``'s ``__init__`` (packages whose ``__init__`` re-exports are imported by name
and so included by name).
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import json
import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from softrom.store import sha256_file

__all__ = ["canonical_json", "cache_key", "CodeIndex", "CODE", "ParameterError"]

#: The package whose modules enter code digests.
PACKAGE = "softrom"


class ParameterError(ValueError):
    """A parameter that cannot be part of a key (not JSON-able, not finite, missing file)."""


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return _plain(obj.item())
    if isinstance(obj, Path):
        # Content, not location: the same file elsewhere gives the same key.
        if not obj.is_file():
            raise ParameterError(f"parameter file not found: {obj}")
        return {"file": obj.name, "sha256": sha256_file(obj)}
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ParameterError(f"parameters must be finite numbers, got {obj!r}")
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise ParameterError(f"cannot use {type(obj).__name__} {obj!r} as a parameter")


def canonical_json(obj: Any) -> str:
    """Deterministic JSON: sorted keys, no spaces, shortest float repr, files as digests."""
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)


def cache_key(kind: str, parameters: Mapping[str, Any], inputs: Mapping[str, str],
              code: str) -> str:
    """SHA-256 hex of (kind, parameters, input keys, code digest); see the module docstring."""
    payload = canonical_json({"kind": kind, "parameters": parameters, "inputs": dict(inputs),
                              "code": code})
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def _read_source(module: str) -> tuple[str, str]:
    """(source text, file) of a module, found without importing it."""
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        raise ParameterError(f"code digest: no Python source for module {module!r}")
    path = Path(spec.origin)
    return path.read_text(encoding="utf-8"), str(path)


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


class CodeIndex:
    """Digests of modules and their transitive softrom imports (cached per instance).

    Parameters
    ----------
    source : callable, optional
        ``source(module) -> (text, file)``; default: the module's file on disk.
    """

    def __init__(self, source: Callable[[str], tuple[str, str]] | None = None) -> None:
        self._source = source or _read_source
        self._own: dict[str, tuple[str, tuple[str, ...]]] = {}

    def _analyse(self, module: str) -> tuple[str, tuple[str, ...]]:
        if module not in self._own:
            text, file = self._source(module)
            try:
                tree = ast.parse(text, filename=file)
            except SyntaxError as exc:
                raise ParameterError(f"code digest: cannot parse {file}: {exc}") from None
            package = module if file.endswith("__init__.py") else module.rpartition(".")[0]
            deps: set[str] = set()
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    deps.update(a.name for a in node.names)
                elif isinstance(node, ast.ImportFrom):
                    base = node.module or ""
                    if node.level:
                        parts = package.split(".")
                        anchor = ".".join(parts[:len(parts) - node.level + 1])
                        base = f"{anchor}.{base}" if base else anchor
                    for alias in node.names:
                        sub = f"{base}.{alias.name}"
                        deps.add(sub if base.startswith(PACKAGE) and _is_module(sub) else base)
            deps = {d for d in deps if d == PACKAGE or d.startswith(PACKAGE + ".")}
            deps.discard(module)
            normal = ast.unparse(_strip_docstrings(tree))
            digest = hashlib.sha256(normal.encode("utf-8")).hexdigest()
            self._own[module] = (digest, tuple(sorted(deps)))
        return self._own[module]

    def closure(self, roots: Iterable[str]) -> dict[str, str]:
        """``{module: digest of its own normalised source}`` of ``roots`` and their imports."""
        out: dict[str, str] = {}
        todo = list(roots)
        while todo:
            name = todo.pop()
            if name in out or (name == PACKAGE and not _is_module(name)):
                continue
            digest, deps = self._analyse(name)
            out[name] = digest
            todo.extend(deps)
        return dict(sorted(out.items()))

    def digest(self, *roots: str) -> str:
        """One SHA-256 over the closure of ``roots`` (module names)."""
        blob = json.dumps(self.closure(roots), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()


#: The index of the code on disk, shared by the process.
CODE = CodeIndex()
