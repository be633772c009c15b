"""Does the sampler's matrix kernel keep its accumulator block in registers on every ISA build?

A static check, for ISAs this host cannot execute too (AVX-512 on an AVX2 host; AArch64 NEON with a
cross compiler): compile ``accel/native/unet.c`` to assembly with the flags of a build (``-O3`` and
the build's ``-march``: ``accel.build.FLAGS``, ``accel.native_unet.CFLAGS``, ``ISAS``), find each matrix kernel
``kern_MR_NV`` (MR rows x NV vector registers of columns, ``KERNEL`` in unet.c), take the innermost
loop that holds its multiply-adds and count, per step of that loop,

- the vector multiply(-add) instructions: MR·NV when every accumulator is a register;
- the instructions that address the stack: 0 when nothing spills.

Which kernels a build uses is read from the build's own ``MR_MAX`` table (the preprocessed source,
the table's one definition): a kernel with more rows than ``MR_MAX[NV - 1]`` is never called on that
build, and is reported as ``unused`` (on 16 registers, 6 x 4 spills: the check can see a spill).

This is the property issue #20 found broken (64-byte vectors on 16 x 256-bit registers spilled); it
is not a timing. Usage::

    ddbench bench kernel-registers [--out results/benchmarks/kernel-registers.json]

Targets: every :data:`ISAS` build with ``$CC`` (default ``cc``), plus AArch64 when
``aarch64-linux-gnu-gcc`` is on PATH (Debian: ``apt-get install gcc-aarch64-linux-gnu``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

from ddbench.accel.build import FLAGS, ISAS
from ddbench.accel.native_unet import CFLAGS
from ddbench.accel.native_unet import SOURCE as UNET
from ddbench.benchmarks import arg_parser
from ddbench.provenance import git_revision

#: the cross compiler for the AArch64 (NEON) build, run with no -march (armv8-a: NEON is baseline)
AARCH64_CC = "aarch64-linux-gnu-gcc"

_MULADD = re.compile(r"^(v?fmadd\d*ps|v?fmla|vmulps|mulps|fmul)\b")      # x86 FMA / SSE mul; AArch64 fmla
#: a memory operand on the stack (spill slots are addressed from the stack pointer; %rbp and x29 are
#: general registers at -O3 and are not matched)
_STACK = re.compile(r"\(%rsp\)|\[sp\b")
_LABEL = re.compile(r"^(\.?L[\w.$]+):")
_BRANCH = re.compile(r"^(j[a-z]+|b(\.[a-z]+)?|b[a-z]{2}|cbn?z|tbn?z)\s+(?:.*,\s*)?(\.?L[\w.$]+)\s*$")


def _compile(cc: str, flags: list[str], out: Path, what: str) -> str:
    """``what`` = '-S' (assembly) or '-E' (preprocessed source) of unet.c."""
    cmd = [cc, *[f for f in FLAGS if f != "-shared"], *CFLAGS, *flags, f"-I{UNET.parent}", what, str(UNET),
           "-o", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return out.read_text()


def mr_max(preprocessed: str) -> list[int]:
    """The build's ``MR_MAX`` (most rows per block for NV = 1..4 vector registers of columns)."""
    m = re.search(r"MR_MAX\[4\]\s*=\s*\{([^}]*)\}", preprocessed)
    if m is None:
        raise RuntimeError("unet.c: no MR_MAX[4] table in the preprocessed source")
    return [int(x) for x in m.group(1).split(",")]


def kernel_loops(asm: str) -> dict[tuple[int, int], dict[str, int]]:
    """(MR, NV) -> the multiply(-add) and stack instructions in the innermost loop of ``kern_MR_NV``
    that contains multiply(-add)s (a backward branch to a label of the same function)."""
    out: dict[tuple[int, int], dict[str, int]] = {}
    lines = asm.splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^kern_(\d+)_(\d+):", lines[i])
        if not m:
            i += 1
            continue
        body = []
        i += 1
        while i < len(lines) and not lines[i].lstrip().startswith(".size"):
            s = lines[i].split("//")[0].split("#")[0].strip()
            if s and (not s.startswith(".") or _LABEL.match(s)):
                body.append(s)
            i += 1
        labels = {lab.group(1): k for k, s in enumerate(body) if (lab := _LABEL.match(s))}
        loops = [(labels[b.group(3)], k) for k, s in enumerate(body)
                 if (b := _BRANCH.match(s)) and labels.get(b.group(3), k + 1) < k]
        best = None
        for lo, hi in loops:
            span = body[lo:hi + 1]
            n_mul = sum(bool(_MULADD.match(s)) for s in span)
            if n_mul and (best is None or hi - lo < best[1] - best[0]):
                best = (lo, hi, n_mul, sum(bool(_STACK.search(s)) for s in span if not _LABEL.match(s)))
        if best is None:
            raise RuntimeError(f"kern_{m.group(1)}_{m.group(2)}: no loop with multiply-adds found")
        out[(int(m.group(1)), int(m.group(2)))] = {"muladds": best[2], "stack_refs": best[3],
                                                  "loop_instructions": best[1] - best[0]}
    return out


def check(cc: str, flags: list[str]) -> dict:
    """Every kernel of one build: its loop counts and whether the build uses it; ``ok`` when every
    used kernel has MR·NV multiply(-add)s or a multiple (an unrolled loop) and no stack access."""
    with tempfile.TemporaryDirectory() as tmp:
        table = mr_max(_compile(cc, flags, Path(tmp, "unet.i"), "-E"))
        loops = kernel_loops(_compile(cc, flags, Path(tmp, "unet.s"), "-S"))
    rows, ok = {}, True
    for (mr, nv), c in sorted(loops.items()):
        used = mr <= table[nv - 1]
        fits = c["stack_refs"] == 0 and c["muladds"] % (mr * nv) == 0
        ok &= fits or not used
        rows[f"{mr}x{nv}"] = {**c, "used": used, "in_registers": fits}
    return {"compiler": cc, "flags": " ".join(flags), "mr_max": table, "ok": ok, "kernels": rows}


def targets() -> dict[str, tuple[str, list[str]]]:
    cc = os.environ.get("CC", "cc")
    out = {isa: (cc, flags) for isa, flags in ISAS.items()}
    if shutil.which(AARCH64_CC):
        out["aarch64 (armv8-a)"] = (AARCH64_CC, [])
    return out


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("--out", type=Path, help="write the JSON here (temp file + rename)")
    args = ap.parse_args(argv)
    res = {}
    for name, (cc, flags) in targets().items():
        try:
            version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout.splitlines()[0]
            res[name] = {"compiler_version": version, **check(cc, flags)}
        except (OSError, subprocess.CalledProcessError, RuntimeError) as e:
            res[name] = {"error": str(e)}

    res = {"git_revision": git_revision(), **res}
    text = json.dumps(res, indent=1) + "\n"
    if args.out:
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, args.out)
    summary = {k: (v.get("ok"), v.get("mr_max")) if "ok" in v else v["error"] for k, v in res.items()
               if isinstance(v, dict)}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
