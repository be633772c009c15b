"""Provenance recorded next to every result: config, seed, package versions, git revision, machine."""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from ddbench.accel.build import _cpu_key, cpu_model
from ddbench.plugins import module_hash

_PACKAGES = ("ddbench", "torch", "numpy", "scipy", "scikit-learn", "mujoco", "pandas", "pyarrow",
             "pydantic", "filterpy", "diptest", "pyulog", "ray")


def package_versions() -> dict[str, str]:
    out = {}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    out["python"] = platform.python_version()
    return out


@functools.lru_cache(maxsize=8)
def git_revision(cwd: str | os.PathLike | None = None) -> str:
    """The git revision of the ddbench source tree (``+dirty`` when it has uncommitted changes).

    Cached per process: a run records the revision it started from."""
    cwd = cwd or Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True,
                             timeout=5).stdout.strip()
        if not rev:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def code_hash() -> str | None:
    """Hash of the ddbench source a cached artefact depends on (:func:`ddbench.plugins.module_hash` of
    ``ddbench`` and ``baselines``, reporting and pipeline drivers left out): the ``code`` of the data
    and model cache keys. Unlike the git revision it does not change with a commit that touches only
    tests, docs, results or reports, so a protocol run in pieces across such commits resumes."""

    return module_hash("ddbench", "baselines")


def machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "hostname": platform.node()}


def native_paths() -> dict[str, str]:
    """Whether the simulator's compiled rotor pipeline was used in this process: "native", the reason
    it fell back, or "not used". (A model's backend is recorded from the model itself, :func:`backend_of`.)"""

    mod = sys.modules.get("ddbench.sim.native_rotor")
    lib = getattr(mod, "_LIB", None)
    return {"sim_rotor": lib.describe() if lib is not None else "not used"}


def backend_of(model: Any) -> dict[str, Any] | None:
    """The backend a model was built with (:meth:`ddbench.accel.backend.Backend.record`), through a
    linear head to the model it wraps; None for a model without one (it runs plain PyTorch / numpy)."""
    while model is not None and not hasattr(model, "backend") and hasattr(model, "inner"):
        model = model.inner
    b = getattr(model, "backend", None)
    return b.record() if hasattr(b, "record") else None


def config_hash(obj: Any) -> str:
    """Stable short hash of a JSON-able config (sorted keys)."""
    blob = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def provenance(config: Any = None, seed: int | None = None, **extra: Any) -> dict[str, Any]:
    if hasattr(config, "model_dump"):
        config = config.model_dump(mode="json")
    return {
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "config": config,
        "seed": seed,
        "versions": package_versions(),
        "git_revision": git_revision(),
        "machine": machine(),
        "native": native_paths(),
        **extra,
    }


def cpu_description() -> dict[str, Any]:
    """CPU model, vector ISA class and logical cores of this host (the CPU model and feature flags as
    the native builder reads them, :mod:`ddbench.accel.build`; cores and platform from
    :func:`machine`)."""

    flags = set(_cpu_key().partition(":")[2].split())
    if "avx512f" in flags:
        isa = "AVX-512 (avx512f)"
    elif {"avx2", "fma"} <= flags:
        isa = "AVX2 + FMA (no AVX-512)"
    elif "asimd" in flags or platform.machine() in ("aarch64", "arm64"):
        isa = "ARM64 NEON"
    else:
        isa = "no AVX2/AVX-512/NEON"
    m = machine()
    return {"cpu_model": cpu_model(), "isa": isa, "cores": m["cpus"], "platform": m["platform"]}
