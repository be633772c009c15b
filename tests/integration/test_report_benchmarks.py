"""docs/benchmarks.md is generated from `ddbench bench all --json`: machine header, every figure."""

from __future__ import annotations

import json

from clirun import run_in_process

from ddbench.provenance import cpu_description
from ddbench.report.benchmarks import benchmarks_markdown


def test_page_names_the_machine_and_every_figure():
    bench = {"machine": {"cpu_model": "AMD EPYC", "isa": "AVX2 + FMA (no AVX-512)", "cores": 2},
             "sampler": {"B1": {"native_ms": 2.5, "eager_ms": 90.0}}, "sampler_builds": ["native", "x86-64-v3"],
             "sim": {"B10_steps_per_s": 1583}}
    md = benchmarks_markdown(bench, "b.json")
    assert "| cpu_model | AMD EPYC |" in md and "| isa | AVX2 + FMA (no AVX-512) |" in md
    for row in ("| B1.native_ms | 2.5 |", "| B1.eager_ms | 90 |", "| sampler_builds | native, x86-64-v3 |",
                "| B10_steps_per_s | 1583 |"):
        assert row in md
    assert "## sampler" in md and "## sim" in md


def test_without_a_machine_record_the_host_is_read_and_said():
    md = benchmarks_markdown({"sim": {"x": 1.0}}, "b.json")
    assert cpu_description()["isa"] in md and "read at generation time" in md


def test_bad_input_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "b.json"
    bad.write_text("{not json")
    out = tmp_path / "page.md"
    r = run_in_process("report", "benchmarks", str(bad), "--out", str(out))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "b.json" in r.stderr
    assert not out.exists()
    good = tmp_path / "g.json"
    good.write_text(json.dumps({"sim": {"x": 1}}))
    r = run_in_process("report", "benchmarks", str(good), "--out", str(out))
    assert r.returncode == 0 and "## sim" in out.read_text()
