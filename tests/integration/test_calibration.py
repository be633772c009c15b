"""`ddbench calibrate` (issue 37): the wind-tunnel task's aerodynamics fitted to real force statistics.

The stored calibration (results/wind-tunnel/calibration.json) must reproduce itself: its vehicle fields
and winds, flown again on its verification seeds, give the statistics it stored, and the shipped
vehicle file and task hold exactly those values (one definition, pasted from the fit).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from clirun import run_in_process

from ddbench.eval import calibrate as cal

ROOT = Path(__file__).resolve().parents[2]
RECORD = ROOT / "results" / "wind-tunnel" / "calibration.json"
TARGETS = ROOT / "tasks" / "calibration" / "wind-tunnel.toml"


def _record() -> dict:
    return json.loads(RECORD.read_text())


def test_spectral_peak_finds_a_sinusoid_in_noise():
    rng = np.random.default_rng(0)
    t = np.arange(0, 35, 0.02)
    x = 3.0 + 4.3 * np.sin(2 * np.pi * 0.159 * t + 0.4) + 0.5 * rng.standard_normal(len(t))
    f, a = cal.spectral_peak(t, x)
    assert f == pytest.approx(0.159, abs=0.002) and a == pytest.approx(4.3, rel=0.03)


def test_minimax_step_equalises_the_largest_errors():
    # r + J x with J = [1, 1, 1]^T: the best constant shift centres the residuals' range
    x = cal.minimax_step(np.ones((3, 1)), np.array([0.3, -0.1, 0.1]), np.array([-1.0]), np.array([1.0]))
    assert x[0] == pytest.approx(-0.1, abs=1e-9)
    x = cal.minimax_step(np.ones((3, 1)), np.array([0.3, -0.1, 0.1]), np.array([0.0]), np.array([1.0]))
    assert x[0] == pytest.approx(0.0, abs=1e-9)          # the trust box binds


def test_targets_are_met_within_tolerance_of_the_number_or_of_the_range():
    assert cal.target_met(-3.4, -3.15, 0.15) and not cal.target_met(-3.7, -3.15, 0.15)
    assert cal.target_met(2.0, (1.6, 2.6), 0.15) and cal.inside_range(2.0, (1.6, 2.6))
    assert cal.target_met(2.9, (1.6, 2.6), 0.15) and cal.inside_range(2.9, (1.6, 2.6)) is False
    assert not cal.target_met(3.1, (1.6, 2.6), 0.15) and not cal.target_met(1.3, (1.6, 2.6), 0.15)
    assert cal.inside_range(2.0, 2.0) is None


def test_the_shipped_vehicle_and_task_hold_the_calibrated_values():
    from ddbench.eval.task import load_task
    from ddbench.sim.vehicle import load_vehicle

    rec = _record()
    veh = load_vehicle(rec["vehicle"])
    for k, v in rec["vehicle_fields"].items():
        assert np.allclose(getattr(veh, k), v, rtol=1e-6), k
    cfg = load_task(rec["task"])
    for name, table in rec["winds"].items():
        got = cfg.define.wind[name]
        assert got.keys() == table.keys(), name
        for k, v in table.items():
            assert np.allclose(got[k], v, rtol=1e-6) if not isinstance(v, str) else got[k] == v, (name, k)


@pytest.mark.heavy
def test_the_calibration_reproduces_itself(tmp_path):
    rec = _record()
    targets = cal.load_targets(TARGETS)
    assert rec["targets"] == targets.model_dump(mode="json")     # fitted to the shipped statistics
    again = cal.verify(targets, rec, tmp_path)
    for name, stats in rec["verified"].items():
        for k, v in stats.items():
            assert again[name][k] == pytest.approx(v, rel=1e-6, abs=1e-9), (name, k)
    order = [w.wind for w in targets.steady] + [targets.modulated.wind]
    rows = cal.check_targets(targets, [again[n] for n in order])
    assert [r["met"] for r in rows] == [r["met"] for r in rec["checks"]]


def test_a_bad_targets_file_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "t.toml"
    bad.write_text(TARGETS.read_text().replace('wind = "tunnel-4.2"', 'wind = "tunnel-4"'))
    r = run_in_process("calibrate", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "tunnel-4" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "o").exists()
