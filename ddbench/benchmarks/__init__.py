"""Every speed measurement of ddbench, behind ``ddbench bench NAME``; outputs in ``results/benchmarks/``.

* the suite (:mod:`.suite`): ``sampler``, ``train``, ``sim``, ``flight`` (``all``: these four), ``lockstep``
  and ``few-step``, with the options of ``ddbench bench``;
* the timing harness they and the scripts share (:mod:`.ddpm`: interleaved medians, the paper-size net);
* the scripts of :data:`SCRIPTS`, each ``ddbench bench NAME [its own arguments]`` (``NAME --help``: its
  usage), each a module with ``main(argv)``; its description is its docstring's first line.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
from pathlib import Path

from ddbench.benchmarks.suite import NAMES as SUITE
from ddbench.errors import UserError

#: script name (``ddbench bench NAME``) -> module of this package: the one list of the scripts
SCRIPTS: dict[str, str] = {
    "aarch64-emulated": "aarch64_emulated",
    "bem": "bem",
    "flight-ab": "flight_ab",
    "flight-calls": "flight_calls",
    "flight-memory": "flight_memory",
    "gpt-query": "gpt_query",
    "gpt-steps": "gpt_steps",
    "isa-builds": "isa_builds",
    "isa-disasm": "isa_disasm",
    "kernel-registers": "kernel_registers",
    "prediction": "prediction",
    "sampler-ab": "sampler_ab",
    "sampler-bits": "sampler_bits",
    "sampler-latency": "sampler_latency",
    "sampler-rows": "sampler_rows",
    "sim-throughput": "sim_throughput",
    "train-step": "train_step",
}


def unknown(name: str) -> UserError:
    return UserError(f"unknown benchmark '{name}'; expected one of: {', '.join(SUITE)}, "
                     f"or a script: {', '.join(SCRIPTS)}")


def description(name: str) -> str:
    """The first line of script ``name``'s docstring, read without importing the module."""
    spec = importlib.util.find_spec(f"{__name__}.{SCRIPTS[name]}")
    doc = ast.get_docstring(ast.parse(Path(spec.origin).read_text(encoding="utf-8"))) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def run_script(name: str, argv: list[str] | None = None) -> None:
    """``ddbench bench NAME ARGS...``: the script's ``main(ARGS)``."""
    if name not in SCRIPTS:
        raise unknown(name)
    importlib.import_module(f"{__name__}.{SCRIPTS[name]}").main(list(argv or []))


def arg_parser(module: str, doc: str | None) -> argparse.ArgumentParser:
    """The parser of the script in ``module`` (its ``__name__``): usage ``ddbench bench NAME``, the
    module docstring as the description."""
    name = {m: n for n, m in SCRIPTS.items()}.get(module.rpartition(".")[2])     # None: run as __main__
    return argparse.ArgumentParser(prog=f"ddbench bench {name}" if name else None, description=doc,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


def checkout() -> Path:
    """The source tree this package runs from (the folder that holds ``ddbench/``): where the scripts
    that compare checkouts, build a wheel or run the tests start their child processes."""
    return Path(__file__).resolve().parents[2]
