"""What a registered component is made of: its distribution, version and a hash of its source files.

Recorded in model cache keys and provenance, so that a change to a plugin's code (or an upgrade of
the package that provides it) retrains the models built from it instead of reusing a stale cache.

* distribution: the entry point's distribution, else the distribution that installs the component's
  top-level module (``importlib.metadata.packages_distributions``), else ``None`` (a class
  registered at run time from a script);
* ``module_hash``: SHA-256 (first 16 hex digits) over the relative paths and bytes of every file
  of the top-level packages the distribution installs (for ddbench's built-ins: ``ddbench`` and
  ``baselines``), or of the component's own top-level package or single module when no distribution
  is known (``__pycache__`` and compiled files excluded, and for ``ddbench`` the parts in
  :data:`NOT_CACHE_INPUTS`). Cached by the files' (path, size, mtime), so a call costs only the
  ``stat`` calls.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import inspect
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

_SKIP_SUFFIXES = (".pyc", ".pyo", ".so", ".pyd", ".dll", ".dylib")
_HASHES: dict[tuple, str] = {}

#: Parts of the ``ddbench`` package (first path component below its root) that no cached artefact
#: depends on: reporting, analyses, the speed benchmarks (``benchmarks``: the suite, the DDPM timing harness,
#: the scripts), the built-in task files (``tasks``: the top-level tasks/ of a source tree, which lies outside
#: the package folder, is ``ddbench/tasks`` in an installed wheel), the CLI and the pipeline drivers. They are
#: left out of :func:`module_hash`, so that editing a table renderer or a task file does not retrain
#: every model and refly every training flight. Everything else — new modules included — is hashed:
#: a deny-list errs towards retraining, never towards a stale cache.
NOT_CACHE_INPUTS = {"ddbench": ("report", "analysis", "tasks", "benchmarks", "cli.py", "reproduce.py", "resumable.py",
                                "tune.py", "progress.py", "catalog.py")}


def cache_input_files(top: str, root: Path, files: list[Path]) -> list[Path]:
    """The files of top-level package ``top`` (rooted at ``root``) that cached artefacts depend on."""
    skip = NOT_CACHE_INPUTS.get(top, ())
    return [f for f in files if not (f.is_relative_to(root) and f.relative_to(root).parts[0] in skip)]


@functools.lru_cache(maxsize=1)
def _top_level_distributions() -> dict[str, list[str]]:
    return metadata.packages_distributions()


def source_files(module_name: str) -> tuple[Path | None, list[Path]]:
    """(root, files) of the top-level package of ``module_name`` (or its single module file);
    found without importing it (an imported module's own location wins)."""
    top = module_name.split(".")[0]
    mod = sys.modules.get(top)
    if mod is not None:
        paths, file = list(getattr(mod, "__path__", []) or []), getattr(mod, "__file__", None)
    else:
        try:
            spec = importlib.util.find_spec(top)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            return None, []
        paths, file = list(spec.submodule_search_locations or []), spec.origin
    if paths:                        # a package: every file below its folder(s)
        root = Path(paths[0])
        files = [f for p in paths for f in Path(p).rglob("*")
                 if f.is_file() and "__pycache__" not in f.parts and f.suffix not in _SKIP_SUFFIXES]
        return root, sorted(files)
    return (Path(file).parent, [Path(file)]) if file and Path(file).is_file() else (None, [])


def module_hash(*module_names: str) -> str | None:
    """Hash of the source files of the top-level packages (or modules) of ``module_names``."""
    rel_files = []
    for top in sorted({m.split(".")[0] for m in module_names}):
        root, files = source_files(top)
        if root is None:
            continue
        files = cache_input_files(top, root, files)
        rel_files += [(f"{top}/{f.relative_to(root) if f.is_relative_to(root) else f.name}", f) for f in files]
    if not rel_files:
        return None
    stats = tuple((rel, f.stat().st_size, f.stat().st_mtime_ns) for rel, f in rel_files)
    if stats not in _HASHES:
        h = hashlib.sha256()
        for rel, f in rel_files:
            h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
        _HASHES[stats] = h.hexdigest()[:16]
    return _HASHES[stats]


def distribution_of(module_name: str, ep: metadata.EntryPoint | None = None) -> tuple[str | None, str | None]:
    dist = getattr(ep, "dist", None) if ep is not None else None
    if dist is not None:
        return dist.metadata["Name"], dist.version
    top = module_name.split(".")[0]
    names = _top_level_distributions().get(top, [])
    for name in names:
        try:
            return name, metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return None, None


def component_info(obj: Any, ep: metadata.EntryPoint | None = None) -> dict[str, Any]:
    """{"module", "distribution", "version", "module_hash"} of a registered class or function."""
    module_name = getattr(obj, "__module__", None) or (inspect.getmodule(obj).__name__ if inspect.getmodule(obj)
                                                       else "")
    dist, version = distribution_of(module_name, ep)
    tops = [t for t, ds in _top_level_distributions().items() if dist in ds] if dist else []
    return {"module": f"{module_name}:{getattr(obj, '__qualname__', type(obj).__qualname__)}",
            "distribution": dist, "version": version,
            "module_hash": module_hash(module_name, *[t for t in tops if t.isidentifier()])}
