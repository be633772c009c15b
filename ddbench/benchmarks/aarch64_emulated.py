"""Run the native-kernel tests on AArch64 (the NEON build) under QEMU user-mode emulation.

No ARM64 host is needed: the C kernels are compiled by the ``aarch64-linux-gnu-gcc`` cross compiler
(vecmath.h selects NEON: 4 floats, 32 registers), and an AArch64 Python (Debian's python3.11, its
libraries unpacked into a sysroot) runs pytest under ``qemu-aarch64`` with AArch64 wheels from PyPI.
The tests then compare the NEON build against eager PyTorch *on AArch64*, as they do for every x86-64
build on an x86-64 host. Emulation says nothing about speed: NEON timings need real hardware.

Needs a Debian host with root (apt), the network to Debian and PyPI, and about 1.5 GB of disk:

    dpkg --add-architecture arm64 && apt-get update
    apt-get install gcc-aarch64-linux-gnu qemu-user
    ddbench bench aarch64-emulated --out results/benchmarks/aarch64-emulated.json

Notes on what runs:

- PyTorch on Linux AArch64: the PyPI wheel of the pinned ``torch==2.13.0`` is a CUDA build (it needs
  cuda-toolkit and cuDNN wheels, and does not import without them); ``torch==2.9.1`` is the newest
  AArch64 CPU wheel on PyPI, and is used here as the eager reference.
- ``diptest`` has no AArch64 wheel (sdist only); the tests run here do not import it.
- ``MUJOCO_GL=disable``: the GLFW binding runs ``sys.executable`` to probe its library, which a
  user-mode emulator without binfmt cannot start.
- ``CC=aarch64-linux-gnu-gcc``: the library builder (``accel/build.py``) runs the cross compiler
  natively from the emulated Python; ``-march=native`` is rejected by it and the build retries
  without, as on any compiler that lacks it (``armv8-a``: NEON is baseline).
- ``QEMU_CPU`` (default ``neoverse-n1``, AWS Graviton 2): with QEMU's default CPU model (no QEMU_CPU), eager
  PyTorch stopped with an illegal instruction in a convolution.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from ddbench.benchmarks import arg_parser, checkout

ROOT = checkout()

#: Debian (bookworm) arm64 packages of the sysroot: python3.11 and the libraries it and the wheels load
DEBS = ["gcc-12-base", "libbz2-1.0", "libc6", "libcrypt1", "libdb5.3", "libexpat1", "libffi8", "libgcc-s1",
        "liblzma5", "libncursesw6", "libnsl2", "libpython3.11-minimal", "libpython3.11-stdlib", "libreadline8",
        "libsqlite3-0", "libssl3", "libstdc++6", "libtinfo6", "libtirpc3", "libuuid1", "libzstd1",
        "python3.11-minimal", "python3.11", "zlib1g", "libgomp1", "libgssapi-krb5-2", "libk5crypto3",
        "libkeyutils1", "libkrb5-3", "libkrb5support0", "libcom-err2"]
#: AArch64 wheels: torch alone with --no-deps (pip evaluates its CUDA markers for this host, not the target)
TORCH = "torch==2.9.1"
WHEELS = ["mujoco>=4.0.1", "numpy>=1.26", "scipy>=1.11", "scikit-learn>=1.4", "typer>=0.12", "rich>=13",
          "pandas>=2.1", "pyarrow>=14", "pydantic>=2.5", "matplotlib>=3.8", "pyulog>=1.0", "optuna>=4.0",
          "pytest>=8", "hypothesis>=6", "filelock", "typing-extensions", "sympy", "networkx", "jinja2", "fsspec"]
PURE = ["filterpy>=1.4.5"]                   # an sdist of pure Python: installed for any platform
PLATFORM = ["--platform", "manylinux_2_28_aarch64", "--platform", "manylinux_2_17_aarch64",
            "--platform", "manylinux2014_aarch64", "--python-version", "3.11", "--implementation", "cp",
            "--only-binary=:all:"]
#: the tests of the native kernels (sampler, training tape, rotor pipeline, whole-period simulator step)
TESTS = ["tests/unit/test_native_isa.py", "tests/unit/test_ddpm_native.py", "tests/unit/test_ddpm_backend.py",
         "tests/unit/test_ddpm_flat.py", "tests/unit/test_ddpm_train_tape.py", "tests/unit/test_sim_native_rotor.py",
         "tests/unit/test_sim_native_period.py", "tests/unit/test_sim_plan.py", "tests/unit/test_gcpause.py"]
CROSS_CC = "aarch64-linux-gnu-gcc"


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw)


def prepare(work: Path) -> None:
    """The sysroot (work/root) and the wheels (work/site) — once; delete ``work`` to redo."""
    root, site = work / "root", work / "site"
    if not (root / "usr/bin/python3.11").exists():
        debs = work / "debs"
        debs.mkdir(parents=True, exist_ok=True)
        _run(["apt-get", "download", *(f"{d}:arm64" for d in DEBS)], cwd=debs)
        for d in sorted(debs.glob("*.deb")):
            _run(["dpkg", "-x", str(d), str(root)])
    if not (site / "torch").exists():
        pip = [sys.executable, "-m", "pip", "install", "-q", "--target", str(site)]
        _run([*pip, *PLATFORM, "--no-deps", TORCH])
        _run([*pip, *PLATFORM, *WHEELS])
        _run([*pip, "--no-deps", *PURE])


def _host_torch() -> str:
    return _run([sys.executable, "-c", "import torch; print(torch.__version__)"]).stdout.strip()


def package_metadata(work: Path) -> Path:
    """This checkout's installed-package metadata (the wheel's ``.dist-info``, with the entry points that
    register the built-in models and controllers), beside the checkout on the emulated path."""

    wheel_dir, meta = work / "wheel", work / "meta"
    shutil.rmtree(wheel_dir, ignore_errors=True)
    shutil.rmtree(meta, ignore_errors=True)
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheel_dir),
          str(ROOT)])
    with zipfile.ZipFile(next(wheel_dir.glob("ddbench-*.whl"))) as z:
        z.extractall(meta, [n for n in z.namelist() if ".dist-info/" in n])
    return meta


def emulated_env(work: Path, meta: Path, cpu: str) -> dict[str, str]:
    """The emulated Python's environment: this checkout, its metadata (``meta``) and the wheels on the path."""
    return dict(os.environ, PYTHONPATH=f"{ROOT}:{meta}:{work / 'site'}", QEMU_CPU=cpu, MUJOCO_GL="disable",
                CC=CROSS_CC, DDBENCH_NATIVE_CACHE=str(work / "native-cache"), DDBENCH_CACHE=str(work / "cache"))


def python(work: Path) -> list[str]:
    return ["qemu-aarch64", "-L", str(work / "root"), str(work / "root/usr/bin/python3.11")]


#: trains the net of tests/unit/test_ddpm_backend.py::test_native_and_eager_training_give_the_same_curve on both
#: backends (its ``trained_on_both_backends``) and saves the weights (argv[1], .npz), so that the two
#: platforms' weights can be compared
WEIGHTS_PROBE = r"""
import sys, numpy as np, torch
sys.path[:0] = ["tests/unit", "tests"]
torch.set_num_threads(1)
from test_ddpm_backend import trained_on_both_backends
out = {}
for b, (core, _) in zip(("native", "eager"), trained_on_both_backends()):
    out.update({f"{b}/{n}": p.detach().numpy().copy() for n, p in core.net.named_parameters()})
np.savez(sys.argv[1], **out)
"""


def weight_differences(work: Path, env: dict[str, str], py: list[str]) -> dict[str, dict]:
    """Max |Δ| over the weights after 30 Adam steps (lr 1e-3), and the parameter it is in, between
    backends and platforms: this host (its own Python and torch) and the emulated AArch64."""

    host, arm = work / "weights-host.npz", work / "weights-aarch64.npz"
    _run([sys.executable, "-c", WEIGHTS_PROBE, str(host)], cwd=ROOT)
    _run([*py, "-c", WEIGHTS_PROBE, str(arm)], env=env, cwd=ROOT)
    h, a = np.load(host), np.load(arm)
    names = sorted({k.split("/", 1)[1] for k in h.files})

    def d(x, kx, y, ky):
        diff, name = max((float(np.abs(x[f"{kx}/{n}"] - y[f"{ky}/{n}"]).max()), n) for n in names)
        return {"max_abs_diff": diff, "parameter": name}

    return {"host native vs host eager": d(h, "native", h, "eager"),
            "aarch64 native vs aarch64 eager": d(a, "native", a, "eager"),
            "aarch64 native vs host eager": d(a, "native", h, "eager"),
            "aarch64 native vs host native": d(a, "native", h, "native"),
            "aarch64 eager vs host eager": d(a, "eager", h, "eager")}


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache/ddbench/aarch64-emulated")
    ap.add_argument("--cpu", default="neoverse-n1", help="QEMU_CPU model (qemu-aarch64 -cpu help)")
    ap.add_argument("--out", type=Path, help="write the JSON here (temp file + rename)")
    ap.add_argument("tests", nargs="*", default=TESTS)
    args = ap.parse_args(argv)
    missing = [t for t in ("qemu-aarch64", CROSS_CC, "apt-get", "dpkg") if shutil.which(t) is None]
    if missing:
        ap.error(f"missing {', '.join(missing)} (apt-get install gcc-aarch64-linux-gnu qemu-user, after "
                 "dpkg --add-architecture arm64 && apt-get update)")
    prepare(args.work)
    env, py = emulated_env(args.work, package_metadata(args.work), args.cpu), python(args.work)
    probe = ("import platform, sys, torch, numpy, ctypes; from ddbench.accel.native_unet import load_library; "
             "lib = load_library(); print(__import__('json').dumps({'machine': platform.machine(), "
             "'python': sys.version.split()[0], 'torch': torch.__version__, 'numpy': numpy.__version__, "
             "'kernel_isa': lib.dd_isa().decode(), 'floats_per_vector': lib.dd_vec_floats(), "
             "'cflags': lib.cflags}))")
    info = json.loads(_run([*py, "-c", probe], env=env, cwd=ROOT).stdout.strip().splitlines()[-1])
    junit = args.work / "junit.xml"
    t0 = time.perf_counter()
    r = subprocess.run([*py, "-m", "pytest", "-p", "no:cacheprovider", "-o", "addopts=", "-q", "-rs",
                        f"--junitxml={junit}", *args.tests], env=env, cwd=ROOT, capture_output=True, text=True,
                       check=False)
    wall = time.perf_counter() - t0
    cases = {}
    for tc in ET.parse(junit).getroot().iter("testcase"):
        outcome = "passed"
        for tag in ("failure", "error", "skipped"):
            el = tc.find(tag)
            if el is not None:
                outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
                outcome += f": {(el.get('message') or '').splitlines()[0][:200]}" if el.get("message") else ""
        cases[f"{tc.get('classname')}::{tc.get('name')}"] = outcome
    counts = {k: sum(v.split(":")[0] == k for v in cases.values()) for k in ("passed", "failed", "error", "skipped")}
    git = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False).stdout.strip()
    qemu = _run(["qemu-aarch64", "--version"]).stdout.splitlines()[0]
    res = {"what": "native-kernel tests on AArch64 (NEON build) under QEMU user-mode emulation; not a timing",
           "git_revision": git, "host": f"{platform.machine()} {platform.node()}", "qemu": qemu,
           "qemu_cpu": args.cpu, "cross_compiler": _run([CROSS_CC, "--version"]).stdout.splitlines()[0],
           "emulated": info, "host_torch": _host_torch(), "pytest_exit": r.returncode, "wall_s": round(wall, 1),
           "counts": counts, "tests": cases,
           "training_weights": weight_differences(args.work, env, py)}
    text = json.dumps(res, indent=1) + "\n"
    if args.out:
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, args.out)
    print(json.dumps({k: res[k] for k in ("emulated", "counts", "pytest_exit", "wall_s")}))
    if r.returncode:
        print(r.stdout[-4000:], file=sys.stderr)
    sys.exit(r.returncode)


if __name__ == "__main__":
    main()
