"""``ddbench cache export FILE`` / ``cache import FILE``: move the artefact cache (trained models, collected
data) to another machine, so a run resumes there without training again (issue #41 item 2).

The file is a gzip'd tar holding ``manifest.json`` and the cache's ``data/`` and ``models/`` entries (one
folder per key; the native-kernel builds under ``native/`` are machine-specific and stay behind). The
manifest names the format, the code hash of the source the entries were made with
(:func:`ddbench.provenance.code_hash`: every cache key contains it, so entries of other code are never
used), the git revision, the machine and the entries.

Import refuses, with one line and exit 2, and writes nothing when the file is not a readable export, when a
member would land outside the cache, or when its code hash differs from this checkout's (its entries would
be dead weight). Entries the cache already holds are kept, not overwritten; each new entry is unpacked
into a temporary folder beside the cache and renamed into place, so an interrupted import leaves whole
entries only.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
import tempfile
from pathlib import Path
from typing import Any

from ddbench.errors import DataError, UserError
from ddbench.io import atomic_path
from ddbench.provenance import code_hash, cpu_description, git_revision

FORMAT = "ddbench-cache/1"
MANIFEST = "manifest.json"
#: the cache folders that travel (one entry per key below each)
KINDS = ("data", "models")


def _entries(cache: Path) -> list[str]:
    """``kind/key`` of every entry of ``cache``, sorted."""
    return sorted(f"{k}/{p.name}" for k in KINDS if (cache / k).is_dir() for p in (cache / k).iterdir() if p.is_dir())


def export_cache(cache: Path, file: Path) -> dict[str, Any]:
    """Write every entry of ``cache`` with its manifest to ``file`` (atomically); the manifest."""
    cache = Path(cache)
    if not cache.is_dir():
        raise UserError(f"cache export: {cache}: no such cache folder (expected the folder of --cache or "
                        "DDBENCH_CACHE, holding data/ and models/)")
    entries = _entries(cache)
    manifest = {"format": FORMAT, "code_hash": code_hash(), "git_revision": git_revision(),
                "machine": cpu_description(), "entries": entries}
    with atomic_path(Path(file)) as tmp:
        with tarfile.open(tmp, "w:gz") as tar:
            data = json.dumps(manifest, indent=2).encode()
            info = tarfile.TarInfo(MANIFEST)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
            for e in entries:
                tar.add(cache / e, arcname=e)
    return manifest


def _read_manifest(tar: tarfile.TarFile, file: Path) -> dict[str, Any]:
    try:
        member = tar.getmember(MANIFEST)
        manifest = json.loads(tar.extractfile(member).read())
    except (KeyError, AttributeError, ValueError) as err:
        raise DataError(f"cache import: {file}: not a ddbench cache export (no readable {MANIFEST}: {err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DataError(f"cache import: {file}: {MANIFEST}: format is {manifest.get('format')!r}, "
                        f"expected {FORMAT!r}")
    return manifest


def _check_members(tar: tarfile.TarFile, file: Path, entries: list[str]) -> None:
    """Every member is the manifest or lies inside one listed entry (no absolute path, no ``..``, no link)."""
    for m in tar.getmembers():
        if m.name == MANIFEST:
            continue
        parts = Path(m.name).parts
        inside = len(parts) >= 2 and "/".join(parts[:2]) in entries and ".." not in parts
        if not inside or Path(m.name).is_absolute() or not (m.isfile() or m.isdir()):
            raise DataError(f"cache import: {file}: member {m.name!r} is not a file inside a listed cache entry")


def import_cache(file: Path, cache: Path) -> dict[str, Any]:
    """Unpack the entries of export ``file`` that ``cache`` lacks; {"added": [...], "kept": [...]}."""
    file, cache = Path(file), Path(cache)
    if not file.is_file():
        raise UserError(f"cache import: {file}: no such file")
    try:
        tar = tarfile.open(file, "r:gz")
    except (tarfile.TarError, OSError, EOFError) as err:
        raise DataError(f"cache import: {file}: not a readable gzip'd tar ({err})") from None
    with tar:
        try:
            manifest = _read_manifest(tar, file)
            entries = [str(e) for e in manifest.get("entries", [])]
            _check_members(tar, file, entries)
        except (tarfile.TarError, OSError, EOFError) as err:
            raise DataError(f"cache import: {file}: corrupt ({err})") from None
        here = code_hash()
        if manifest.get("code_hash") != here:
            raise DataError(f"cache import: {file}: made by code hash {manifest.get('code_hash')} (revision "
                            f"{manifest.get('git_revision')}); this checkout's is {here}: its entries would never "
                            "be used (export the cache from the same revision)")
        added, kept = [], []
        for e in entries:
            (kept if (cache / e).exists() else added).append(e)
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache, prefix=".import-") as tmp:
            try:
                tar.extractall(tmp, members=[m for m in tar.getmembers() if m.name != MANIFEST
                                             and "/".join(Path(m.name).parts[:2]) in added], filter="data")
            except (tarfile.TarError, OSError, EOFError) as err:
                raise DataError(f"cache import: {file}: corrupt ({err}); nothing was added") from None
            for e in added:                 # each entry whole, or not at all
                (cache / e).parent.mkdir(parents=True, exist_ok=True)
                os.replace(Path(tmp) / e, cache / e)
    return {"file": str(file), "cache": str(cache), "code_hash": here, "added": added, "kept": kept}

