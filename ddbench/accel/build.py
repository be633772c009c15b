"""Compile a C source of ddbench once per machine and load it with ctypes.

The source is compiled with ``$CC`` (default ``cc``) and ``-O3`` plus the flags of a named
instruction-set build (:data:`ISAS`; ``native`` is ``-march=native``, retried without it for
compilers that lack it, and the flags actually used are recorded) into the user cache (``$DDBENCH_NATIVE_CACHE``, else
``$XDG_CACHE_HOME/ddbench/native``, else ``~/.cache/ddbench/native``; a temporary folder if that is
not writable), under a name keyed by the source and the headers beside it, the compiler's version,
the CPU flags and the compiler flags. The ISA build is chosen by the caller (a parameter, e.g.
``--isa`` of ``ddbench bench``); the C sources pick their vector width and register blocking from
the compiler's predefined macros for that ISA (``accel/native/vecmath.h``). The file is written under a temporary name and renamed, so
concurrent workers never load half a library. ``DDBENCH_NATIVE=0`` switches every native path off.
Users: the DDPM sampler (``accel/native_unet``), its training kernels (``accel/train_kernels``)
and the simulator's rotor pipeline (``sim/native_rotor``).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import re
import subprocess
import tempfile
import threading
from pathlib import Path

from ddbench.errors import UserError

FLAGS = ["-O3", "-std=gnu11", "-fPIC", "-shared"]


#: the header shared by the sampler (unet.c) and the training kernels (train.c)
VECMATH = Path(__file__).with_name("native") / "vecmath.h"


def header_int(name: str, header: Path = VECMATH) -> int:
    """The integer a ``#define NAME value`` line of ``header`` gives: the C sources' constants that
    Python checks against have their one definition there."""
    m = re.search(rf"^#define {re.escape(name)} (\d+)\b", header.read_text(), re.MULTILINE)
    if m is None:
        raise RuntimeError(f"{header}: no '#define {name} <integer>'")
    return int(m.group(1))


#: the widest GroupNorm (channels) the sampler (unet.c) and the training kernels (train.c) take
GN_MAX_CHANNELS = header_int("DD_GN_MAX_CHANNELS")

#: instruction-set builds: name -> the compiler flags that select it. ``native`` is this CPU's
#: (-march=native); the x86-64 levels are the psABI microarchitecture levels: v4 AVX-512, v3
#: AVX2 + FMA, v2 SSE4.2 (the C sources' generic 128-bit path).
ISAS: dict[str, list[str]] = {"native": ["-march=native"], "x86-64-v4": ["-march=x86-64-v4"],
                              "x86-64-v3": ["-march=x86-64-v3"], "x86-64-v2": ["-march=x86-64-v2"]}
#: /proc/cpuinfo flags an x86-64 level needs to run (the level's defining features)
_LEVEL_FLAGS = {"x86-64-v2": {"cx16", "popcnt", "sse4_1", "sse4_2", "ssse3"},
                "x86-64-v3": {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"},
                "x86-64-v4": {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}}


def check_isa(isa: str) -> None:
    """UserError unless ``isa`` names a build of :data:`ISAS` that this CPU can execute."""

    if isa not in ISAS:
        raise UserError(f"isa: unknown instruction-set build '{isa}'; expected one of {', '.join(ISAS)}")
    why = _cannot_run(isa)
    if why:
        raise UserError(f"isa {isa}: {why}")


def _cannot_run(isa: str) -> str | None:
    if isa == "native":
        return None
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return f"an x86-64 build, this machine is {platform.machine()}"
    have = set(_cpu_key().split(":", 1)[-1].split())
    need = set().union(*(f for lvl, f in _LEVEL_FLAGS.items() if lvl <= isa))
    missing = sorted(need - have)
    return f"this CPU lacks {' '.join(missing)}" if missing else None


def executable_isas() -> list[str]:
    """The builds of :data:`ISAS` this CPU can execute (``native`` always)."""
    return [isa for isa in ISAS if _cannot_run(isa) is None]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else :func:`platform.processor`."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "Model", "Hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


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


def _compile(cc: str, source: Path, out: Path, flags: list[str]) -> None:
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    cmd = [cc, *FLAGS, *flags, f"-I{source.parent}", str(source), "-o", str(tmp), "-lm"]
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


class Built(ctypes.CDLL):
    """A loaded library and how it was built: ``isa`` (the :data:`ISAS` name) and ``cflags`` (the
    compiler flags actually used)."""

    isa: str
    cflags: str


def _attempts(isa: str, flags: list[str], optional: list[str]) -> list[list[str]]:
    """Flag lists to try in order: the optional flags dropped last; ``native`` retried without
    -march=native (compilers without it), an explicit x86-64 level never (its flags are the point)."""
    with_opt = (flags + optional, flags) if optional else (flags,)
    march = [ISAS[isa]] + ([[]] if isa == "native" else [])
    return [[*fl, *m] for fl in with_opt for m in march]


def build(source: Path, stem: str, flags: list[str] | None = None,
          optional: list[str] | None = None, isa: str = "native") -> tuple[Built | None, str | None]:
    """Compile ``source`` (with the headers beside it) for the instruction-set build ``isa``
    (:data:`ISAS`) once into the cache and load it.

    ``optional`` flags (e.g. ``-fopenmp``) are dropped if the compiler rejects them. Returns
    (library, None) or (None, why not). The cache key covers the source and header texts, the
    compiler's version, the CPU flags and the compiler flags."""
    if isa not in ISAS:
        return None, f"unknown instruction-set build '{isa}' (expected one of {', '.join(ISAS)})"
    if os.environ.get("DDBENCH_NATIVE", "1") == "0":
        return None, "disabled by DDBENCH_NATIVE=0"
    why = _cannot_run(isa)
    if why:
        return None, f"{isa} build: {why}"
    cc = os.environ.get("CC", "cc")
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30, check=False).stdout
    except (OSError, subprocess.SubprocessError) as e:
        return None, f"no C compiler ({cc}): {e}"
    texts = [source.read_text(), *(h.read_text() for h in sorted(source.parent.glob("*.h")))]
    flags, optional = list(flags or []), list(optional or [])
    reason = None
    for d in (_cache_dir(), Path(tempfile.gettempdir()) / "ddbench-native"):
        try:
            d.mkdir(parents=True, exist_ok=True)
            attempts = _attempts(isa, flags, optional)
            for i, fl in enumerate(attempts):
                key = hashlib.sha256("\0".join([*texts, version, _cpu_key(), " ".join(FLAGS + fl)])
                                     .encode()).hexdigest()
                path = d / f"{stem}-{key[:16]}.so"
                try:
                    if not path.exists():
                        _compile(cc, source, path, fl)
                    break
                except subprocess.CalledProcessError as e:
                    if i == len(attempts) - 1:
                        raise OSError(f"{' '.join(e.cmd)}: {e.stderr.decode(errors='replace').strip()[:300]}") from e
            lib = Built(str(path))
            lib.isa, lib.cflags = isa, " ".join(FLAGS + fl)
            return lib, None
        except (OSError, subprocess.SubprocessError) as e:
            reason = f"could not build {source.name} with {cc}: {e}"
    return None, reason


def build_info(lib: Built | None) -> dict[str, str]:
    """What ``bench`` output names: the ISA build, the compiler flags used, the CPU model."""
    if lib is None:
        return {"isa": "none (not built)", "cflags": "", "cpu_model": cpu_model()}
    return {"isa": lib.isa, "cflags": lib.cflags, "cpu_model": cpu_model()}


class NativeLibrary:
    """One C source, built and loaded at most once per process and instruction-set build (thread-safe).

    ``get(isa)`` returns the library (a :class:`Built`) with its prototypes set by ``setup(lib)``, or
    None — then ``reason(isa)`` says why (no compiler, ``DDBENCH_NATIVE=0``, a failed build, a CPU
    that cannot run that ISA, an ABI mismatch against the integer the ``abi_symbol`` function
    returns). ``describe()`` names what was built (provenance); ``reset()`` forgets every attempt (tests)."""

    def __init__(self, source: Path, stem: str, flags: list[str], abi_symbol: str, abi: int, setup,
                 optional: list[str] | None = None):
        self.source, self.stem, self.flags, self.optional = source, stem, list(flags), list(optional or [])
        self.abi_symbol, self.abi, self.setup = abi_symbol, int(abi), setup
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        self._builds: dict[str, tuple[Built | None, str | None]] = {}

    @property
    def tried(self) -> bool:
        return bool(self._builds)

    def reason(self, isa: str = "native") -> str | None:
        """Why ``get(isa)`` returned None (None when it loaded or was not tried)."""
        return self._builds.get(isa, (None, None))[1]

    def describe(self) -> str:
        """'native (ISA: flags)' per build tried, or 'fallback (reason)'; 'not used' when none was."""
        if not self._builds:
            return "not used"
        return "; ".join(f"native ({isa}: {lib.cflags})" if lib is not None else f"fallback ({isa}: {why})"
                         for isa, (lib, why) in self._builds.items())

    def get(self, isa: str = "native") -> Built | None:
        with self._lock:
            if isa in self._builds:
                return self._builds[isa][0]
            lib, why = build(self.source, self.stem, self.flags, self.optional, isa=isa)
            if lib is not None:
                found = getattr(lib, self.abi_symbol)()
                if found != self.abi:
                    lib, why = None, f"{lib._name} has ABI {found}, expected {self.abi}"
                else:
                    self.setup(lib)
            self._builds[isa] = (lib, why)
            return lib
