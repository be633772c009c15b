"""Atomic file writing: write to a temporary file in the same folder, fsync, then rename.

A killed run therefore never leaves a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import hashlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ddbench.errors import DiskFullError, UserError

#: the process umask, read once at import (os.umask can only be read by setting it): the temporary
#: file of mkstemp is created 0600, and the renamed result gets the mode a plain open() would give
_UMASK = os.umask(0o022)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    The temporary name is ``.<name>.<random>.tmp``: hidden, and never ending in the final extension,
    so a ``glob("*.parquet")`` by a user or a reader never picks up a file still being written (or
    one left behind by a killed run). Writers that infer the format from the extension must be told
    it explicitly (``savefig(tmp, format="png")``).
    """
    path = Path(path)
    tmp_path = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    except OSError as err:
        if is_disk_full(err):     # the old file under the final name is untouched; the partial one goes
            written = tmp_path.stat().st_size if tmp_path is not None and tmp_path.exists() else 0
            raise disk_full(path, err, needed=_NEEDED.get(id(tmp_path), 0) or None, written=written) from None
        raise
    finally:
        _NEEDED.pop(id(tmp_path), None)
        if tmp_path is not None and tmp_path.exists():
            tmp_path.unlink()


#: bytes a writer announced for a temporary path (write_text / write_bytes know their size)
_NEEDED: dict[int, int] = {}


def is_disk_full(err: BaseException) -> bool:

    # pyarrow's IO errors are OSErrors that may carry only the message
    return isinstance(err, OSError) and (err.errno in (errno.ENOSPC, errno.EDQUOT)
                                         or "No space left on device" in str(err))


def disk_full(path: str | os.PathLike, err: OSError | None = None, *, needed: int | None = None,
              written: int = 0):
    """The one-line :class:`~ddbench.errors.DiskFullError` (exit 4) of a write to ``path`` that ran out
    of space: the path, the bytes it needed (exact when the writer knew its size, else "more than" the
    bytes written before the failure) and the free bytes left on that file system."""

    path = Path(path)
    probe = next((q for q in [path.parent, *path.parent.parents] if q.exists()), Path("."))
    try:
        free = f"{shutil.disk_usage(probe).free} bytes free"
    except OSError:
        free = "free space unknown"
    need = f"{needed} bytes needed" if needed else f"size not known in advance, {written} bytes written before it failed"
    why = (err.strerror if err is not None and err.strerror else "no space left on device").lower()
    return DiskFullError(f"{path}: {why} ({need}, {free} on {probe}); nothing already stored was changed — "
                         "free some space and run the command again (with --resume where it has one)")


def ensure_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """Create the output folder ``path`` (and its parents) now, before any work is done, or raise a
    one-line :class:`~ddbench.errors.UserError` naming ``what`` and the path: a file in the way, a
    read-only or unwritable parent, a name the file system refuses."""

    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{what} {path}: cannot create the folder: a file of that name is in the way") from None
    except OSError as err:
        raise UserError(f"{what} {path}: cannot create the folder ({err.strerror or type(err).__name__})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise UserError(f"{what} {path}: the folder is not writable")
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


#: resolution of every PNG figure ddbench writes (dots per inch)
FIGURE_DPI = 110


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = FIGURE_DPI, **savefig: Any) -> Path:
    """Write matplotlib figure ``fig`` as PNG atomically (temp file + rename; ``savefig`` keywords such as
    ``bbox_inches`` passed on): the one PNG writer of the package."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, **savefig)
    return path


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        _NEEDED[id(tmp)] = len(data)          # for the message if the disk is full (atomic_path pops it)
        tmp.write_bytes(data)
    return Path(path)


def strict_json(o: Any) -> Any:
    """``o`` as strict-JSON values (no NaN): numpy values and arrays as Python ones, NaN / ±inf as None,
    dict keys as strings, anything else that is not str / int / float / bool / None as its ``str``."""

    if isinstance(o, dict):
        return {str(k): strict_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return strict_json(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o if o is None or isinstance(o, (str, int, float, bool)) else str(o)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


#: the lock file a run holds in its ``--out`` folder (and a training in its model-cache entry)
LOCK_NAME = ".ddbench.lock"


@contextlib.contextmanager
def dir_lock(folder: str | os.PathLike, what: str = "--out", *, wait: bool = False,
             log=None) -> Iterator[Path]:
    """Hold an exclusive lock on ``folder`` (created if missing) for the body: ``folder/.ddbench.lock``.

    Mechanism: ``fcntl.flock(LOCK_EX)`` on that file, which also holds the holder's PID (for the
    message). flock rather than an ``O_EXCL`` lock file because the kernel drops a flock when its
    process dies in any way (``kill -9``, OOM, power-off of a local disk): a lock left by a killed run
    is stale by construction and is simply taken over — no PID-liveness guess, no PID-reuse race, no
    file to clean up. The file itself stays (unlinking a flock file races with a waiter on the old
    inode); its PID line is rewritten by every holder. Spawned workers do not inherit the descriptor.

    Busy: ``wait=False`` raises a one-line :class:`~ddbench.errors.UserError` (exit 2) naming the
    holder's PID; ``wait=True`` logs that line (``log``) and blocks until the holder is done.
    """

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~_UMASK)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            msg = (f"{what} {folder}: in use by another ddbench run (PID {holder}, lock {path}); "
                   f"wait for it to finish or choose another {what}")
            if not wait:
                raise UserError(msg) from None
            if log is not None:
                log(f"waiting: {msg}")
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)              # releases the flock


def data_digest(path: str | os.PathLike) -> str:
    """Content hash (sha256, 16 hex) of training data: a folder's flight logs — each ``*.parquet`` under it
    (hidden temporary files left out) by its path relative to the folder and its bytes — or a file's
    bytes. The model-cache key holds this, not the folder's location, so a cache copied or moved to
    another path (another machine) is reused. A path that does not exist hashes its name only (a dry
    run's stand-in; nothing can be trained from it). Cached per process on (path, names, sizes, mtimes)."""

    path = Path(path)
    if not path.exists():
        return "absent-" + hashlib.sha256(path.name.encode()).hexdigest()[:16]
    files = [path] if path.is_file() else sorted(
        q for q in path.rglob("*.parquet") if not any(part.startswith(".") for part in q.relative_to(path).parts))
    stamp = tuple((str(q), q.stat().st_size, q.stat().st_mtime_ns) for q in files)
    return _digest(stamp, str(path), path.is_file())


@functools.lru_cache(maxsize=64)
def _digest(stamp: tuple, root: str, is_file: bool) -> str:
    h = hashlib.sha256()
    for name, _, _ in stamp:
        rel = Path(name).name if is_file else str(Path(name).relative_to(root))
        h.update(rel.encode() + b"\0")
        with open(name, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()[:16]
