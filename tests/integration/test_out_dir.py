"""Every ``--out`` that cannot be created is a one-line error, exit 2, before any work is done."""

from __future__ import annotations

import os
import sys

import pytest

from ddbench.cli import main


def _run(capsys, *args):
    with pytest.raises(SystemExit) as ex:
        main(list(args))
    return ex.value.code, capsys.readouterr().err


@pytest.fixture()
def blocker(tmp_path):
    f = tmp_path / "a-file"
    f.write_text("not a folder\n")
    return f


@pytest.mark.parametrize("argv", [
    ["fly", "--trajectory", "hover", "--duration", "1", "--out", "{bad}"],
    ["data", "collect", "--preset", "quick-train", "--out", "{bad}"],
    ["data", "import", "/work/shared/data/crazyflie-flight.csv", "--format", "csv", "--mapping", "crazyflie",
     "--vehicle", "crazyflie", "--out", "{bad}"],
    ["train", "--model", "gp", "--data", "{tmp}", "--out", "{bad}"],
    ["eval", "prediction", "--models", "{tmp}", "--data", "{tmp}", "--out", "{bad}/scores.csv"],
    ["toy", "--out", "{bad}"],
])
def test_out_under_a_file_is_one_line_exit_2(capsys, tmp_path, blocker, argv):
    bad = blocker / "sub"
    args = [a.format(bad=bad, tmp=tmp_path) for a in argv]
    code, err = _run(capsys, *args)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "--out" in lines[0] and str(blocker) in lines[0], lines[0]
    assert not bad.exists()


@pytest.mark.skipif(sys.platform == "win32" or os.geteuid() == 0, reason="root ignores folder permissions")
def test_out_in_a_read_only_folder_is_one_line_exit_2(capsys, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        code, err = _run(capsys, "fly", "--duration", "1", "--out", str(ro / "flight"))
    finally:
        ro.chmod(0o700)
    assert code == 2 and len(err.strip().splitlines()) == 1 and str(ro) in err, err
