"""Compare the code the C kernels compile to for one ISA at two git revisions, function by function.

The AVX-512 figures cannot be measured on a host without AVX-512; what can be shown is that the
AVX-512 build's machine code is unchanged: compile ``unet.c`` and ``train.c`` (with the headers of
the same revision) for ``-march`` at both revisions and compare each function's instructions, with
addresses and jump targets masked.

Usage: ddbench bench isa-disasm OLD_REV [NEW_REV|WORKTREE] [-march=x86-64-v4 ...]   (prints JSON)

Another target's compiler and disassembler from ``$CC`` and ``$OBJDUMP``, e.g. AArch64 (NEON):
``CC=aarch64-linux-gnu-gcc OBJDUMP=aarch64-linux-gnu-objdump ... -march=armv8-a``.
"""

from __future__ import annotations

import collections
import json
import os
import re
import subprocess
import tempfile
from pathlib import Path

from ddbench.benchmarks import arg_parser, checkout

SRC = "ddbench/accel/native"
#: where the sources lived before they moved into accel/ (a revision before the move is read there)
OLD_SRC = "ddbench/models/ddpm/native"
FILES = ("unet.c", "train.c", "vecmath.h")


def _sources(rev: str, into: Path) -> Path:
    into.mkdir(parents=True)
    for f in FILES:
        if rev == "WORKTREE":
            text = (checkout() / SRC / f).read_text()
        else:
            r = subprocess.run(["git", "show", f"{rev}:{SRC}/{f}"], cwd=checkout(), capture_output=True, text=True)
            if r.returncode != 0:
                r = subprocess.run(["git", "show", f"{rev}:{OLD_SRC}/{f}"], cwd=checkout(), check=True,
                                   capture_output=True, text=True)
            text = r.stdout
        (into / f).write_text(text)
    return into


def _functions(obj: Path) -> dict[str, list[str]]:
    dis = subprocess.run([os.environ.get("OBJDUMP", "objdump"), "-d", "--no-show-raw-insn", str(obj)], check=True, capture_output=True,
                         text=True).stdout
    out: dict[str, list[str]] = {}
    cur = None
    for line in dis.splitlines():
        m = re.match(r"^[0-9a-f]+ <(.+)>:", line)
        if m:
            cur = m.group(1)
            out[cur] = []
        elif cur and re.match(r"^\s+[0-9a-f]+:", line):
            ins = line.split(":", 1)[1].split("#")[0].strip()
            out[cur].append(re.sub(r"<[^>]*>", "", re.sub(r"\b[0-9a-f]{3,}\b", "ADDR", ins)).strip())
    return out


def compare(old: str, new: str, march: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        res = {}
        for src in ("unet.c", "train.c"):
            funcs = []
            for rev in (old, new):
                d = _sources(rev, Path(tmp) / f"{rev}-{src}")
                obj = d / (src + ".o")
                subprocess.run([os.environ.get("CC", "cc"), "-O3", "-std=gnu11", "-fPIC", "-ffp-contract=fast", "-fopenmp", march,
                                f"-I{d}", "-c", str(d / src), "-o", str(obj)], check=True)
                funcs.append(_functions(obj))
            a, b = funcs
            rows = {}
            for f in sorted(set(a) | set(b)):
                x, y = a.get(f, []), b.get(f, [])
                if x == y:
                    rows[f] = f"identical ({len(x)} instructions)"
                    continue
                ca, cb = (collections.Counter(i.split()[0] for i in v if i) for v in (x, y))
                delta = {k: cb[k] - ca[k] for k in sorted(set(ca) | set(cb)) if cb[k] != ca[k]}
                rows[f] = f"{len(x)} -> {len(y)} instructions, mnemonic count changes {delta or 'none (order only)'}"
            res[src] = rows
        return res


def main(argv: list[str] | None = None) -> None:
    ap = arg_parser(__name__, __doc__)
    ap.add_argument("old", metavar="OLD_REV")
    ap.add_argument("new", metavar="NEW_REV", nargs="?", default="WORKTREE", help="default WORKTREE: this checkout")
    a, rest = ap.parse_known_args(argv)              # the -march=... flags, handed to the compiler
    if bad := [x for x in rest if not x.startswith("-march=")]:
        ap.error(f"unrecognized arguments: {' '.join(bad)}")
    marches = rest or ["-march=x86-64-v4", "-march=skylake-avx512"]
    print(json.dumps({m: compare(a.old, a.new, m) for m in marches}, indent=2))


if __name__ == "__main__":
    main()
