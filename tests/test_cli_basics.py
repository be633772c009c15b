"""CLI conventions: list works, --json prints one object, bad names exit 2 with one line."""

import json
import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "-m", "ddbench.cli", *args], capture_output=True, text=True)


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
