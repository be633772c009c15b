#!/usr/bin/env bash
# CI step: build the wheel, install it into a throwaway venv that reuses the pinned dependencies
# (torch, mujoco, …) of .venv, and run the built-in `quick` task from a folder outside the checkout.
# Fails if the wheel lacks a file the run needs (task, vehicle, C source, …) or if the installed
# package is not the one that runs. Usage: .ci/wheel-smoke.sh [extra `eval matrix` options]
# Environment: VENV (default ROOT/.venv) — the venv whose python builds the wheel and whose
# site-packages provide the dependencies.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
VENV="${VENV:-$ROOT/.venv}"
PY="$VENV/bin/python"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
t0=$(date +%s)

# 1. the wheel, from the tracked files only (a build in the checkout would leave build/ behind)
mkdir -p "$TMP/src"
(cd "$ROOT" && git ls-files -z ddbench baselines tasks pyproject.toml README.md | xargs -0 cp --parents -t "$TMP/src")
"$PY" -m pip wheel -q --no-deps --no-build-isolation -w "$TMP/dist" "$TMP/src"
WHEEL="$(ls "$TMP"/dist/ddbench-*.whl)"

# 2. a fresh venv; the dependencies come from $VENV's site-packages through a .pth path line (not
#    processed as a site dir, so $VENV's editable ddbench finder is not installed), ddbench from the wheel
"$PY" -m venv "$TMP/venv"
DEPS="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
NEW="$("$TMP/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
echo "$DEPS" > "$NEW/zz-ddbench-deps.pth"
"$TMP/venv/bin/python" -m pip install -q --no-deps --no-index "$WHEEL"

# 3. run outside the checkout, with a fresh cache
mkdir -p "$TMP/work"
cd "$TMP/work"
# a fresh native cache: the C sources are compiled from the wheel's copies
export DDBENCH_CACHE="$TMP/work/cache" DDBENCH_NATIVE_CACHE="$TMP/native" OMP_NUM_THREADS=1
where="$("$TMP/venv/bin/python" -c 'import ddbench, sys; sys.stdout.write(ddbench.__file__)')"
case "$where" in
  "$NEW"/*) ;;
  *) echo "wheel-smoke: ddbench imported from $where, not from the wheel in $NEW" >&2; exit 1 ;;
esac
"$TMP/venv/bin/ddbench" check model mean > /dev/null       # the contract checks ship in the package
if command -v "${CC:-cc}" > /dev/null; then                 # every C source builds from the installed package
  "$TMP/venv/bin/python" -c '
import sys
from ddbench.accel import native_unet, train_kernels
from ddbench.sim import native_rotor
libs = {"sim rotor": native_rotor._LIB, "ddpm sampler": native_unet._LIB, "ddpm training": train_kernels.LIBRARY}
bad = [(name, lib.reason()) for name, lib in libs.items() if lib.get() is None]
sys.exit(f"wheel-smoke: native builds failed: {bad}" if bad else 0)'
fi
"$TMP/venv/bin/ddbench" eval matrix quick --out "$TMP/work/out" --json "$@" > "$TMP/summary.json"
"$TMP/venv/bin/python" - "$TMP/summary.json" "$TMP/work/out/provenance.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
assert s["records"] > 0 and s["failed"] == 0, f"wheel-smoke: {s['records']} records, {s['failed']} failed"
comp = json.load(open(sys.argv[2]))["components"]["models"]["ddpm"]
assert comp["distribution"] == "ddbench" and comp["module_hash"], f"wheel-smoke: provenance {comp}"
print(f"wheel-smoke: {s['records']} records from {s['cells']} cells, 0 failed; ddpm from {comp}")
PY
echo "wheel-smoke: ok in $(( $(date +%s) - t0 )) s"
