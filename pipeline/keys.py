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

Parsing every module is the slow part of computing keys, so :data:`CODE` keeps what it
learnt of each source file (the normalised digest and the imports) in a small JSON file,
:func:`default_cache_path`, under the SHA-256 of the file's text: an unchanged file is
never parsed again, a changed one always is. Which imported names are modules is
looked up anew every time, so adding a module never leaves a stale entry behind.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import importlib.util
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from softrom.store import sha256_file

__all__ = ["canonical_json", "cache_key", "CodeIndex", "CODE", "ParameterError",
           "closure_digest", "default_cache_path"]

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
    """Whether ``name`` is a module, decided without importing it or its parent module.

    ``find_spec("a.b.c")`` imports ``a.b``: asked of ``from softrom.fem.model import FEM``
    (is ``FEM`` a submodule?), it would import the FEM's kernels and numba. Only a package
    has submodules, so the parent's spec (which imports the packages above it, never a
    plain module) and its folders decide.
    """
    parent, _, leaf = name.rpartition(".")
    try:
        spec = importlib.util.find_spec(parent) if parent else None
    except (ImportError, ValueError):
        return False
    if spec is None or spec.submodule_search_locations is None:
        return parent == "" and importlib.util.find_spec(name) is not None
    return any((Path(folder) / f"{leaf}.py").is_file()
               or (Path(folder) / leaf / "__init__.py").is_file()
               for folder in spec.submodule_search_locations)


#: Version of the cache file's layout; a file of another version is ignored.
CACHE_FORMAT = 1
_PYTHON = "{}.{}".format(*sys.version_info[:2])  # ast.unparse may print differently

#: An import as written: ``(module, None)`` for ``import module``, ``(base, name)`` for
#: ``from base import name`` (``name`` may be a submodule: decided when it is resolved).
_Import = tuple[str, str | None]


def default_cache_path() -> Path:
    """Where :data:`CODE` caches module digests: ``$SOFTROM_CACHE_DIR/code-digests.json``,
    else under ``$XDG_CACHE_HOME/softrom`` (``~/.cache/softrom``)."""
    folder = os.environ.get("SOFTROM_CACHE_DIR")
    if not folder:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        folder = Path(base) / "softrom"
    return Path(folder) / "code-digests.json"


def _parse(module: str, text: str, file: str) -> tuple[str, list[_Import]]:
    """Digest of the source without docstrings and comments, and its imports (absolute)."""
    try:
        tree = ast.parse(text, filename=file)
    except SyntaxError as exc:
        raise ParameterError(f"code digest: cannot parse {file}: {exc}") from None
    package = module if file.endswith("__init__.py") else module.rpartition(".")[0]
    imports: set[_Import] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports.update((a.name, None) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                anchor = ".".join(parts[:len(parts) - node.level + 1])
                base = f"{anchor}.{base}" if base else anchor
            imports.update((base, alias.name) for alias in node.names)
    normal = ast.unparse(_strip_docstrings(tree))
    digest = hashlib.sha256(normal.encode("utf-8")).hexdigest()
    return digest, sorted(imports, key=lambda i: (i[0], i[1] or ""))


def _resolve(module: str, imports: Iterable[_Import]) -> tuple[str, ...]:
    deps: set[str] = set()
    for base, name in imports:
        sub = f"{base}.{name}" if name is not None else None
        deps.add(sub if sub and base.startswith(PACKAGE) and _is_module(sub) else base)
    deps = {d for d in deps if d == PACKAGE or d.startswith(PACKAGE + ".")}
    deps.discard(module)
    return tuple(sorted(deps))


class CodeIndex:
    """Digests of modules and their transitive softrom imports (cached per instance).

    Parameters
    ----------
    source : callable, optional
        ``source(module) -> (text, file)``; default: the module's file on disk.
    cache : path, optional
        JSON file remembering each source file's digest and imports under the SHA-256 of
        its text (shared by processes and checkouts; unreadable or unwritable means no
        cache). The digests are the same with or without it.
    """

    def __init__(self, source: Callable[[str], tuple[str, str]] | None = None,
                 cache: Path | None = None) -> None:
        self._source = source or _read_source
        self._own: dict[str, tuple[str, tuple[str, ...]]] = {}
        self._cache_path = cache
        self._cache: dict[str, Any] | None = None
        self._learnt: dict[str, Any] = {}  # entries parsed here, not yet saved

    def _read_cache(self) -> dict[str, Any]:
        """``{file: entry}`` stored in the cache file; empty if absent or unusable."""
        if self._cache_path is None:
            return {}
        try:
            data = json.loads(self._cache_path.read_text(encoding="utf-8"))
            if data.get("format") == CACHE_FORMAT and data.get("python") == _PYTHON:
                return dict(data["files"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass  # a damaged cache is only a slower start
        return {}

    def _save_cache(self) -> None:
        if self._cache_path is None or not self._learnt:
            return
        # Merged with what other processes (other checkouts) saved meanwhile; entries of
        # files that are gone are dropped so the file does not grow without bound.
        files = {f: e for f, e in self._read_cache().items() if os.path.exists(f)}
        files.update(self._learnt)
        self._learnt = {}
        data = {"format": CACHE_FORMAT, "python": _PYTHON, "files": files}
        folder = self._cache_path.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".code-digests-", dir=folder)
        except OSError:
            return  # a read-only home: the next process parses again
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(data, f, sort_keys=True, separators=(",", ":"))
            os.replace(tmp, self._cache_path)  # readers see the old file or the new one
        except OSError:
            with contextlib.suppress(OSError):
                os.unlink(tmp)

    def _entries(self) -> dict[str, Any]:
        if self._cache is None:
            self._cache = self._read_cache()
        return self._cache

    def _lookup(self, module: str, source: str, file: str
                ) -> tuple[str, list[_Import]] | None:
        entry = self._entries().get(file)
        if not isinstance(entry, dict) or entry.get("source") != source \
                or entry.get("module") != module:
            return None
        try:
            return str(entry["digest"]), [(str(b), None if n is None else str(n))
                                          for b, n in entry["imports"]]
        except (KeyError, TypeError, ValueError):
            return None

    def _analyse(self, module: str) -> tuple[str, tuple[str, ...]]:
        if module not in self._own:
            text, file = self._source(module)
            source = hashlib.sha256(text.encode("utf-8")).hexdigest()
            hit = self._lookup(module, source, file)
            if hit is not None:
                digest, imports = hit
            else:
                digest, imports = _parse(module, text, file)
                if self._cache_path is not None:
                    entry = {"module": module, "source": source, "digest": digest,
                             "imports": [list(i) for i in imports]}
                    self._learnt[file] = self._entries()[file] = entry
            self._own[module] = (digest, _resolve(module, imports))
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
        self._save_cache()
        return dict(sorted(out.items()))

    def digest(self, *roots: str) -> str:
        """One SHA-256 over the closure of ``roots`` (module names)."""
        return closure_digest(self.closure(roots))


def closure_digest(closure: Mapping[str, str]) -> str:
    """The code digest of a :meth:`CodeIndex.closure` (``{module: digest}``)."""
    blob = json.dumps(dict(closure), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


#: The index of the code on disk, shared by the process (cached in
#: :func:`default_cache_path`).
CODE = CodeIndex(cache=default_cache_path())
