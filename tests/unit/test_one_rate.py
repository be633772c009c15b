"""The outer-loop rate is one setting (issue 35 item 5): ``ddbench.OUTER_RATE_HZ`` is its default, written
once; every ``rate_hz`` / ``outer_hz`` default in the package (a parameter default, or the default of a
pydantic ``Field``) reads it instead of restating a number. The check parses the sources (no import)."""

from __future__ import annotations

import ast
from pathlib import Path

import ddbench

ROOT = Path(__file__).resolve().parents[2]
RATE_NAMES = {"rate_hz", "outer_hz"}


def _literal_rate_defaults(path: Path) -> list[str]:
    """``file:line name`` for every rate parameter or field whose default is a number literal."""
    tree = ast.parse(path.read_text(), str(path))
    where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
    bad: list[str] = []

    def number(node) -> bool:
        return isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool)

    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults)) + list(zip(a.kwonlyargs, a.kw_defaults))
            bad += [f"{where}:{arg.lineno} {arg.arg}" for arg, d in pairs
                    if arg.arg in RATE_NAMES and d is not None and number(d)]
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id in RATE_NAMES:
            v = node.value
            if v is not None and (number(v) or (isinstance(v, ast.Call) and v.args and number(v.args[0]))):
                bad.append(f"{where}:{node.lineno} {node.target.id}")
    return bad


def test_no_module_restates_the_outer_rate():
    bad = [b for f in sorted((ROOT / "ddbench").rglob("*.py")) + sorted((ROOT / "baselines").rglob("*.py"))
           for b in _literal_rate_defaults(f)]
    assert not bad, f"rate defaults written as numbers (use ddbench.OUTER_RATE_HZ): {bad}"


def test_the_check_finds_a_restated_rate(tmp_path):
    f = tmp_path / "probe.py"
    f.write_text("def fly(rate_hz: float = 30.0):\n    pass\n\nclass S:\n    outer_hz: float = Field(30.0, gt=0)\n")
    assert sorted(b.split()[1] for b in _literal_rate_defaults(f)) == ["outer_hz", "rate_hz"]


def test_the_one_default_is_the_papers_and_every_spec_reads_it():
    from ddbench.data.collect import CollectSpec
    from ddbench.eval.closed_loop import FlightSpec
    from ddbench.eval.task import TaskConfig

    assert ddbench.OUTER_RATE_HZ == 30.0
    for model in (FlightSpec, TaskConfig, CollectSpec):
        assert model.model_fields["rate_hz"].default == ddbench.OUTER_RATE_HZ, model.__name__
