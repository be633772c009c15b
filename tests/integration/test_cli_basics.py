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


def test_bench_bad_requests_are_one_line_exit_2(tmp_path):
    for args, word in ((("bench", "warp-drive"), "warp-drive"), (("bench", "few-step"), "--model"),
                       (("bench", "few-step", "--model", str(tmp_path), "--data", str(tmp_path)), str(tmp_path))):
        r = run(*args)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and word in r.stderr, (args, r.stderr)
