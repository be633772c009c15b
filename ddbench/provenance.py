"""Provenance recorded next to every result: config, seed, package versions, git revision, machine."""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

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


def machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "hostname": platform.node()}


def native_paths() -> dict[str, str]:
    """Which compiled paths this process has used so far: "native", the reason it fell back, or
    "not used" (a path is only built when first needed; results agree to float rounding either way)."""
    import sys

    out = {}
    for key, mod in (("ddpm_sampler", "ddbench.models.ddpm.native.runner"),
                     ("ddpm_training", "ddbench.models.ddpm.train_fast"), ("sim_rotor", "ddbench.sim.native_rotor")):
        lib = getattr(sys.modules[mod], "_LIB", None) if mod in sys.modules else None
        out[key] = lib.describe() if lib is not None else "not used"
    tape = sys.modules.get("ddbench.models.ddpm.train_tape")
    if out["ddpm_training"].startswith("native"):
        # the whole-network body (default) and the per-layer one differ in float rounding
        out["ddpm_training_body"] = "tape" if tape is not None and tape.USED else "per-layer"
    return out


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
