"""The wheel is complete: every file of the packages (code, built-in tasks, vehicles, scenarios,
trajectories, mappings, C sources and headers) and every resource the code loads is inside it.

The resources the code loads are the module-level locations below; a new ``Path(__file__)`` or
``resources.files(`` lookup in the package must be added to ``RESOURCES`` (the grep test fails
until it is), so the wheel check covers it.
"""

from __future__ import annotations

import fnmatch
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _resources() -> dict[str, list[Path]]:
    """module -> the files it loads (a folder stands for the files in it)."""
    from ddbench.accel import build, native_unet, train_kernels
    from ddbench.data import importers
    from ddbench.eval import task
    from ddbench.report import compare
    from ddbench.sim import native_rotor, scenario, vehicle
    from ddbench.trajectories import library

    def files(p: Path) -> list[Path]:
        return sorted(q for q in p.iterdir() if q.is_file()) if p.is_dir() else [p]

    def with_headers(src: Path) -> list[Path]:   # nativebuild compiles a source with the headers beside it
        return [src, *sorted(src.parent.glob("*.h"))]

    return {
        "ddbench/eval/task.py": files(task.builtin_tasks_dir()),
        "ddbench/sim/vehicle.py": files(vehicle.VEHICLE_DIR),
        "ddbench/sim/scenario.py": files(scenario.SCENARIO_DIR),
        "ddbench/data/importers/__init__.py": files(importers.MAPPING_DIR),
        "ddbench/report/compare.py": [compare.REFERENCE],
        "ddbench/sim/native_rotor.py": with_headers(native_rotor.SOURCE),
        "ddbench/accel/native_unet.py": with_headers(native_unet.SOURCE),
        "ddbench/accel/train_kernels.py": with_headers(train_kernels.SOURCE),
        "ddbench/accel/build.py": [build.VECMATH],     # GN_MAX_CHANNELS is read from it
        "ddbench/trajectories/library.py": files(library._data_path("complex-a").parent),
    }


#: modules that mention __file__ for something other than a package resource
NOT_RESOURCES = {"ddbench/provenance.py": "the git revision of the source tree",
                 "ddbench/plugins.py": "hashes a component's installed source files",
                 "ddbench/benchmarks/__init__.py": "the source checkout benchmark scripts run child processes in"}


def _tracked(*dirs: str) -> list[str]:
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the tracked-file list is unknown")
    out = subprocess.run(["git", "ls-files", *dirs], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return sorted(line for line in out.splitlines() if (ROOT / line).is_file())


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _package_data_globs() -> list[str]:
    return _setuptools()["package-data"]["ddbench"]


def _in_wheel(tracked: str) -> str:
    """The wheel path of a tracked file: the top-level ``tasks/`` installs as ``ddbench/tasks/``."""
    return "ddbench/" + tracked if tracked.startswith("tasks/") else tracked


def _matches(rel: str, pattern: str) -> bool:
    """setuptools' package-data glob (``**/`` = any folders, also none), for a path below ddbench/."""
    return fnmatch.fnmatch(rel, pattern) or (pattern.startswith("**/") and fnmatch.fnmatch(rel, pattern[3:]))


def test_every_resource_lookup_is_listed():
    """Every module that locates files relative to itself is in RESOURCES (or explained)."""
    res = _resources()
    for f in _tracked("ddbench", "tasks"):
        if not f.endswith(".py") or f.startswith("tasks/"):
            continue
        text = (ROOT / f).read_text()
        if "__file__" in text or "resources.files(" in text:
            assert f in res or f in NOT_RESOURCES, f"{f} loads files beside itself: list them in RESOURCES"


def test_package_data_covers_every_data_file():
    """Each tracked non-Python file in the package (and each resource the code loads) matches a
    package-data glob, and each glob matches something (fast: no build)."""
    globs = _package_data_globs()
    data = [f for f in _tracked("ddbench", "baselines") if not f.endswith(".py")]
    assert not [f for f in data if f.startswith("baselines/")], "baselines has no package-data globs"
    loaded = {str(p.resolve().relative_to(ROOT)) for ps in _resources().values() for p in ps}
    tasks = _tracked("tasks")
    assert loaded <= set(data) | set(tasks), \
        f"resources the code loads that are not tracked: {sorted(loaded - set(data) - set(tasks))}"
    for f in data:
        rel = f.removeprefix("ddbench/")
        assert any(_matches(rel, g) for g in globs), f"{f} is not shipped: no package-data glob matches it"
    for g in globs:
        assert any(_matches(f.removeprefix("ddbench/"), g) for f in data), f"package-data glob {g} matches nothing"
    for f in tasks:   # the top-level tasks/ is the package ddbench.tasks (pyproject.toml's package-dir)
        if f.endswith(".py"):
            continue
        pkg = "ddbench." + str(Path(f).parent).replace("/", ".")
        assert _setuptools()["package-dir"].get(pkg) == str(Path(f).parent), f"{f}: {pkg} is not mapped"
        assert any(fnmatch.fnmatch(Path(f).name, g) for g in _setuptools()["package-data"].get(pkg, [])), \
            f"{f} is not shipped: no package-data glob of {pkg} matches it"
    assert not (ROOT / "ddbench" / "tasks").exists(), \
        "ddbench/tasks/: the built-in tasks live in the top-level tasks/ (one definition)"


def test_wheel_holds_every_file_the_code_loads(tmp_path):
    """Build the wheel from the tracked files and compare its file list with the packages' files
    and the resources the code loads (about 2 s)."""
    src = tmp_path / "src"
    for f in _tracked("ddbench", "baselines", "tasks") + ["pyproject.toml", "README.md"]:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, src / f)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("ddbench-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [f for f in _tracked("ddbench", "baselines", "tasks") if _in_wheel(f) not in names]
    assert not missing, f"files left out of the wheel: {missing}"
    for mod, paths in _resources().items():
        for p in paths:
            rel = _in_wheel(str(p.resolve().relative_to(ROOT)))
            assert rel in names, f"{mod} loads {rel}, which the wheel lacks"
    # the built-in tasks are there and the console script and entry points are declared
    assert {f"ddbench/tasks/{n}.toml" for n in ("quick", "paper-sim", "paper-adaptation", "hover-horizon",
                                                "toy")} <= names
    ep = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(ep).decode()
    assert "ddbench = ddbench.cli:main" in text and "[ddbench.models]" in text
