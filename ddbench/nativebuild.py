"""Compile a C source of ddbench once per machine and load it with ctypes.

The source is compiled with ``$CC`` (default ``cc``) and ``-O3 -march=native`` (retried without
``-march=native`` for compilers that lack it) into the user cache (``$DDBENCH_NATIVE_CACHE``, else
``$XDG_CACHE_HOME/ddbench/native``, else ``~/.cache/ddbench/native``; a temporary folder if that is
not writable), under a name keyed by the source and the headers beside it, the compiler's version,
the CPU flags and the compiler flags. The file is written under a temporary name and renamed, so
concurrent workers never load half a library. ``DDBENCH_NATIVE=0`` switches every native path off.
Users: the DDPM sampler (``models/ddpm/native``), its training kernels (``models/ddpm/train_fast``)
and the simulator's rotor pipeline (``sim/native_rotor``).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import subprocess
import tempfile
import threading
from pathlib import Path

FLAGS = ["-O3", "-std=gnu11", "-fPIC", "-shared"]


def _cache_dir() -> Path:
    if os.environ.get("DDBENCH_NATIVE_CACHE"):
        return Path(os.environ["DDBENCH_NATIVE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ddbench" / "native"


def _cpu_key() -> str:
    """The CPU feature set the library is built for (-march=native code must not move between CPUs)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.machine() + platform.processor()


def _compile(cc: str, source: Path, out: Path, march: bool, flags: list[str]) -> None:
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    cmd = [cc, *FLAGS, *flags, *(["-march=native"] if march else []), f"-I{source.parent}", str(source), "-o",
           str(tmp), "-lm"]
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def build(source: Path, stem: str, flags: list[str] | None = None,
          optional: list[str] | None = None) -> tuple[ctypes.CDLL | None, str | None]:
    """Compile ``source`` (with the headers beside it) once into the cache and load it.

    ``optional`` flags (e.g. ``-fopenmp``) are dropped if the compiler rejects them. Returns
    (library, None) or (None, why not). The cache key covers the source and header texts, the
    compiler's version, the CPU flags and the compiler flags."""
    if os.environ.get("DDBENCH_NATIVE", "1") == "0":
        return None, "disabled by DDBENCH_NATIVE=0"
    cc = os.environ.get("CC", "cc")
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30, check=False).stdout
    except (OSError, subprocess.SubprocessError) as e:
        return None, f"no C compiler ({cc}): {e}"
    texts = [source.read_text(), *(h.read_text() for h in sorted(source.parent.glob("*.h")))]
    flags, optional = list(flags or []), list(optional or [])
    key = hashlib.sha256("\0".join([*texts, version, _cpu_key(), " ".join(FLAGS + flags + optional)])
                         .encode()).hexdigest()
    reason = None
    for d in (_cache_dir(), Path(tempfile.gettempdir()) / "ddbench-native"):
        path = d / f"{stem}-{key[:16]}.so"
        try:
            d.mkdir(parents=True, exist_ok=True)
            if not path.exists():
                # retried without -march=native, then without the optional flags
                attempts = [(m, fl) for fl in ((flags + optional, flags) if optional else (flags,)) for m in (True, False)]
                for i, (march, fl) in enumerate(attempts):
                    try:
                        _compile(cc, source, path, march, fl)
                        break
                    except subprocess.CalledProcessError:
                        if i == len(attempts) - 1:
                            raise
            return ctypes.CDLL(str(path)), None
        except (OSError, subprocess.SubprocessError) as e:
            reason = f"could not build {source.name} with {cc}: {e}"
    return None, reason


class NativeLibrary:
    """One C source, built and loaded at most once per process (thread-safe).

    ``get()`` returns the ``ctypes.CDLL`` with its prototypes set by ``setup(lib)``, or None — then
    ``reason`` says why (no compiler, ``DDBENCH_NATIVE=0``, a failed build, an ABI mismatch against
    the integer the ``abi_symbol`` function returns). ``reset()`` forgets the attempt (tests)."""

    def __init__(self, source: Path, stem: str, flags: list[str], abi_symbol: str, abi: int, setup,
                 optional: list[str] | None = None):
        self.source, self.stem, self.flags, self.optional = source, stem, list(flags), list(optional or [])
        self.abi_symbol, self.abi, self.setup = abi_symbol, int(abi), setup
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        self.lib: ctypes.CDLL | None = None
        self.reason: str | None = None
        self.tried = False

    def get(self) -> ctypes.CDLL | None:
        with self._lock:
            if self.tried:
                return self.lib
            self.tried = True
            lib, self.reason = build(self.source, self.stem, self.flags, self.optional)
            if lib is None:
                return None
            found = getattr(lib, self.abi_symbol)()
            if found != self.abi:
                self.reason = f"{lib._name} has ABI {found}, expected {self.abi}"
                return None
            self.setup(lib)
            self.lib = lib
            return lib
