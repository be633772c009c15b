"""A flight's per-step rows with bounded memory: chunks spilled to an unnamed temporary file.

:func:`ddbench.eval.closed_loop.fly` appends one small array per logged quantity and outer step
(``(B,)``, ``(B, 3)`` or ``(B, 4)`` for B lockstep trials). Held as Python lists, each entry costs an
ndarray header on top of its data, so a flight's rows grew linearly with its length, at a multiple
of the finished log's size. :class:`StepRows` is such a list that keeps at most :data:`SPILL_STEPS`
entries in memory: when that many are pending they are stacked into one ``(n, *shape)`` block and
appended to an unnamed temporary file (``tempfile.TemporaryFile``: already unlinked on Linux, so a
``kill -9`` leaves no file behind and the space is freed when the flight's arrays are released).
:meth:`StepRows.stack` then returns the whole ``(T, *shape)`` array as a copy-on-write memory map
of that file — the same values and dtype as ``np.stack`` over every entry (a block is the raw bytes
of the entries; dtypes are promoted exactly as ``np.stack`` promotes them), so anything computed from
it is bit-identical to the all-in-memory path.

Why spill-and-map rather than a bounded in-memory buffer of compact blocks: the blocks would still
grow with the flight (only by a smaller factor), while the mapped file's pages are clean page cache
that the kernel may drop under pressure; the flight's own memory stays one chunk. A flight of at
most :data:`SPILL_STEPS` steps (34 s at 30 Hz by default) never touches the disk and takes exactly
the old path.

Spill folder: ``$DDBENCH_SPILL_DIR``, else Python's temporary folder (``$TMPDIR``, ``/tmp``); point it
at a disk-backed folder where ``/tmp`` is a RAM file system. A full disk while spilling is the
one-line :class:`~ddbench.errors.DiskFullError` (exit 4) naming that folder.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import numpy as np

from ddbench.io import disk_full, is_disk_full

#: entries one :class:`StepRows` keeps in memory before it spills them to its file (0: never spill)
SPILL_STEPS = 1024
#: environment variable naming the folder of the spill files (default: Python's temporary folder)
SPILL_DIR_ENV = "DDBENCH_SPILL_DIR"


def spill_dir() -> str:
    """The folder spill files are created in (``$DDBENCH_SPILL_DIR`` or ``tempfile.gettempdir()``)."""
    return os.environ.get(SPILL_DIR_ENV) or tempfile.gettempdir()


def _spill_file():
    """A new unnamed temporary file in :func:`spill_dir` (binary, read-write)."""
    return tempfile.TemporaryFile(prefix="ddbench-flight-", dir=spill_dir())


class StepRows:
    """An append-only list of equally shaped arrays, one per step, stacked by :meth:`stack`.

    ``spill_steps``: entries held in memory before they are written to the spill file (None: the
    module's :data:`SPILL_STEPS`, read when the object is made; 0: never spill, all in memory).
    """

    __slots__ = ("spill_steps", "_chunk", "_file", "_dtype", "_shape", "_spilled", "_result")

    def __init__(self, spill_steps: int | None = None):
        self.spill_steps = int(SPILL_STEPS if spill_steps is None else spill_steps)
        self._chunk: list[Any] = []
        self._file = None
        self._dtype: np.dtype | None = None
        self._shape: tuple[int, ...] | None = None
        self._spilled = 0                        # entries already in the file
        self._result: np.ndarray | None = None

    def append(self, value: Any) -> None:
        if self._result is not None:
            raise RuntimeError("StepRows: append after stack()")
        self._chunk.append(value)
        if 0 < self.spill_steps <= len(self._chunk):
            self._spill()

    def __len__(self) -> int:
        return self._spilled + len(self._chunk)

    @property
    def spilled(self) -> int:
        """Entries written to the spill file so far."""
        return self._spilled

    def _spill(self) -> None:
        block = np.stack(self._chunk)
        if self._file is None:
            self._dtype, self._shape = block.dtype, block.shape[1:]
            try:
                self._file = _spill_file()
            except OSError as err:
                self._fail(err, block.nbytes)
        else:
            if block.shape[1:] != self._shape:   # what np.stack over every entry refuses
                raise ValueError(f"StepRows: an entry of shape {block.shape[1:]} after entries of shape "
                                 f"{self._shape}; all input arrays must have the same shape")
            common = np.result_type(self._dtype, block.dtype)
            if common != self._dtype:            # np.stack would promote the earlier entries too
                self._promote(common)
            block = block.astype(self._dtype, copy=False)
        try:
            self._file.write(memoryview(np.ascontiguousarray(block)).cast("B"))
        except OSError as err:
            self._fail(err, block.nbytes)
        self._spilled += len(block)
        self._chunk = []

    def _promote(self, dtype: np.dtype) -> None:
        self._file.flush()
        self._file.seek(0)
        old = np.frombuffer(self._file.read(), dtype=self._dtype).astype(dtype)
        self._file.seek(0)
        self._file.truncate()
        self._file.write(memoryview(old).cast("B"))
        self._dtype = np.dtype(dtype)

    def _fail(self, err: OSError, nbytes: int):
        if is_disk_full(err):
            raise disk_full(os.path.join(spill_dir(), "ddbench-flight-*"), err, needed=nbytes) from None
        raise err

    def stack(self) -> np.ndarray:
        """The ``(T, *shape)`` array of every entry (computed once; later calls return the same array)."""
        if self._result is None:
            if self._file is None:
                self._result = np.stack(self._chunk)   # never spilled: the in-memory path
            else:
                if self._chunk:
                    self._spill()
                self._file.flush()
                mm = np.memmap(self._file, dtype=self._dtype, mode="c", shape=(self._spilled, *self._shape))
                self._file.close()                     # the map keeps its own descriptor
                self._file = None
                self._result = np.asarray(mm)          # a plain ndarray view of the map
            self._chunk = []
        return self._result
