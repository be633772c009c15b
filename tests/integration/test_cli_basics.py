"""CLI conventions: list works, --json prints one object, bad names exit 2 with one line."""

import json
import subprocess
import sys

from clirun import run_in_process


def run(*args):
    return run_in_process(*args)


def test_list_json_is_one_object():
    r = run("list", "models", "--json")
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert {"ddpm", "gp", "sn-dnn", "gpt"} <= set(obj["models"])


def test_unknown_list_kind_is_one_line_exit_2():
    r = run("list", "gizmos")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "gizmos" in r.stderr


def test_bench_bad_requests_are_one_line_exit_2(tmp_path):
    for args, word in ((("bench", "warp-drive"), "warp-drive"), (("bench", "few-step"), "--model"),
                       (("bench", "few-step", "--model", str(tmp_path), "--data", str(tmp_path)), str(tmp_path))):
        r = run(*args)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and word in r.stderr, (args, r.stderr)
        assert "flight-ab" in r.stderr or args != ("bench", "warp-drive"), r.stderr   # it names the scripts too


def test_bench_lists_every_script_and_hands_it_its_own_arguments(capsys):
    """`ddbench bench --help` lists every script of ddbench.benchmarks.SCRIPTS (the one table: every module
    of the package but the suite and the harness) with its docstring's first line; `bench NAME ...` hands
    everything after NAME to the script's main(argv), its --help and its options included."""
    import ast
    import os
    from pathlib import Path

    import pytest

    import ddbench.benchmarks as B
    from ddbench.cli import main

    pkg = Path(B.__path__[0])
    assert sorted(B.SCRIPTS.values()) == sorted(p.stem for p in pkg.glob("*.py")
                                                if p.stem not in ("__init__", "suite", "ddpm"))
    assert not set(B.SCRIPTS) & set(B.SUITE) and not (pkg.parents[1] / "benchmarks").exists()
    for mod in B.SCRIPTS.values():
        tree = ast.parse((pkg / f"{mod}.py").read_text())
        mains = [f for f in tree.body if isinstance(f, ast.FunctionDef) and f.name == "main"]
        assert mains and [a.arg for a in mains[0].args.args] == ["argv"], mod
    r = subprocess.run([sys.executable, "-m", "ddbench.cli", "bench", "--help"], capture_output=True, text=True,
                       env={**os.environ, "COLUMNS": "250"})
    assert r.returncode == 0, r.stderr
    for name in B.SCRIPTS:
        assert name in r.stdout and B.description(name).replace("``", "") in r.stdout, name
    r = run("bench", "kernel-registers", "--help")
    assert r.returncode == 0 and "usage: ddbench bench kernel-registers" in r.stdout and "--out" in r.stdout, r
    with pytest.raises(SystemExit) as e:                     # positionals and -march= flags reach the script
        main(["bench", "isa-disasm", "HEAD", "WORKTREE", "-march=x86-64-v3", "--bogus"])
    assert e.value.code == 2 and "unrecognized arguments: --bogus" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["bench", "train-step", "5", "many"])
    assert e.value.code == 2 and "batch: invalid int value: 'many'" in capsys.readouterr().err
