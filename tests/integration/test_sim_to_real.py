"""``ddbench check sim-to-real``: Kendall τ of the sim and real rankings (per condition, pooled within
conditions, bootstrap CIs), force ratios, verdict, the force-only flow, and one-line exit 2 on bad input.

Fixtures are written by the simulator itself: one tiny task (PID, L1 and AC without a model; hover 4 s
in two winds; 3 trials) run twice with different seeds, one run standing for "sim", the other for "real".
"""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from clirun import run_in_process

from ddbench.analysis.sim_to_real import CSV_COLUMNS, CSV_NAME, JSON_NAME, pair_counts, tau_b

TASK = """
name = "s2r-tiny"
table = "generic"
reference_method = "PID"
trials = 3
seed = {seed}
save_flights = 3
[methods]
"PID" = {{ controller = "pid" }}
"L1" = {{ controller = "l1" }}
"AC0" = {{ controller = "ac" }}
[[matrix]]
trajectories = ["hover"]
duration = 4.0
winds = ["breeze", "constant-5"]
"""

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
CF = DATA / "crazyflie-flight.csv"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from ddbench.eval.matrix import run_matrix

    root = tmp_path_factory.mktemp("s2r")
    for seed in (0, 1):
        task = root / f"task{seed}.toml"
        task.write_text(textwrap.dedent(TASK.format(seed=seed)))
        run_matrix(str(task), root / f"run{seed}", workers=1, cache=root / "cache")
    return root


def cli(capsys, *args):
    """(exit code, stdout, stderr) of ``ddbench ARGS`` run in this process."""
    from ddbench.cli import main

    try:
        main([str(a) for a in args])
        rc = 0
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def check(capsys, sim, real, out, *extra):
    rc, stdout, err = cli(capsys, "check", "sim-to-real", sim, real, "--out", out, "--json", *extra)
    assert rc == 0, err
    return json.loads(stdout)


def copy_run(src: Path, dst: Path, edit=None, flights: bool = True) -> Path:
    shutil.copytree(src, dst, ignore=None if flights else shutil.ignore_patterns("flights"))
    if edit is not None:
        df = pd.read_parquet(dst / "records.parquet")
        edit(df).to_parquet(dst / "records.parquet", index=False)
    return dst


# ---- τ itself ----------------------------------------------------------------------------------
def test_tau_b_matches_scipy_with_ties_and_pooled_is_the_pair_weighted_mean():
    from scipy.stats import kendalltau

    rng = np.random.default_rng(4)
    for _ in range(50):
        x, y = rng.integers(0, 4, 7).astype(float), rng.integers(0, 4, 7).astype(float)
        ref = kendalltau(x, y).statistic
        got = float(tau_b(*pair_counts(x, y)))
        assert (np.isnan(ref) and np.isnan(got)) or got == pytest.approx(ref)
    xs, ys = [rng.normal(size=n) for n in (3, 5)], [rng.normal(size=n) for n in (3, 5)]
    S, a, b = np.sum([pair_counts(x, y) for x, y in zip(xs, ys)], axis=0)
    per = [kendalltau(x, y).statistic for x, y in zip(xs, ys)]
    assert float(tau_b(S, a, b)) == pytest.approx((3 * per[0] + 10 * per[1]) / 13)


# ---- sim vs sim ----------------------------------------------------------------------------------
def test_sim_vs_sim_other_seed_carries_over_and_forces_agree(runs, capsys, tmp_path):
    out = tmp_path / "o"
    res = check(capsys, runs / "run0", runs / "run1", out)
    rk = res["ranking"]
    # per-trial spread (≤ 1 mm between seeds) is far below the gaps between the three controllers in
    # both winds (≥ 0.1 m), so every resample keeps the order: τ = 1 with a CI of [1, 1]
    assert rk["pooled"]["tau"] == 1.0 and rk["pooled"]["ci"] == [1.0, 1.0]
    assert rk["pooled"]["n_pairs"] == 6 and len(rk["conditions"]) == 2
    assert all(c["tau"] == 1.0 for c in rk["conditions"])
    assert res["verdict"].startswith("method ranking carries over (pooled τ = 1.00 [1.00, 1.00])")
    f = res["forces"]
    assert f["sim"]["flights"] == f["real"]["flights"] == 18
    for ax, a in f["axes"].items():
        assert a["std_ratio"] == pytest.approx(1.0, abs=0.05), (ax, a)
        if a["mean_resolved"]:
            assert a["mean_ratio"] == pytest.approx(1.0, abs=0.05), (ax, a)
    assert f["axes"]["x"]["mean_resolved"]          # the wind's drag: a resolved mean on x
    assert "skipped" in res["prediction"]
    saved = json.loads((out / JSON_NAME).read_text())
    assert saved["ranking"]["pooled"] == rk["pooled"] and saved["verdict"] == res["verdict"]
    csv = pd.read_csv(out / CSV_NAME)
    assert tuple(csv.columns) == CSV_COLUMNS
    assert csv[(csv["section"] == "rmse tau") & (csv["condition"] == "pooled")]["tau"].tolist() == [1.0]
    assert len(csv[csv["section"] == "force"]) == 6
    assert sorted(p.name for p in out.iterdir()) == sorted([CSV_NAME, JSON_NAME])


def test_a_flight_log_folder_as_real_logs_gives_the_same_answer(runs, capsys, tmp_path):
    run = check(capsys, runs / "run0", runs / "run1", tmp_path / "a")
    logs = check(capsys, runs / "run0", runs / "run1" / "flights", tmp_path / "b")
    assert logs["real"]["kind"] == "logs" and logs["real"]["usable_trials"] == 18
    assert logs["ranking"]["pooled"]["tau"] == 1.0
    assert [c["real_order"] for c in logs["ranking"]["conditions"]] == \
           [c["real_order"] for c in run["ranking"]["conditions"]]
    assert logs["forces"]["axes"] == run["forces"]["axes"]


def test_shuffled_method_labels_give_a_ci_that_contains_0(runs, capsys, tmp_path):
    def shuffle(df):
        rng = np.random.default_rng(0)
        for _, g in df.groupby("wind"):           # method labels permuted over the trials of a condition
            perm = rng.permutation(g.index.to_numpy())
            df.loc[g.index, ["method", "controller"]] = df.loc[perm, ["method", "controller"]].to_numpy()
        return df

    real = copy_run(runs / "run1", tmp_path / "shuffled", shuffle)
    res = check(capsys, runs / "run0", real, tmp_path / "o")
    lo, hi = res["ranking"]["pooled"]["ci"]
    assert lo <= 0 <= hi, res["ranking"]["pooled"]
    assert "carries over" not in res["verdict"] and ("cannot tell" in res["verdict"]
                                                    or "does not carry over" in res["verdict"])


def test_prediction_ranking_when_both_sides_have_it_and_forces_skipped_without_flights(runs, capsys, tmp_path):
    def models(df):        # stand-in models: each method's row carries a model and a prediction RMSE
        df["model"] = df["method"].map({"PID": "m-a", "L1": "m-b", "AC0": "m-c"})
        df["pred_rmse_n"] = 10 * df["rmse_m"]
        return df

    sim = copy_run(runs / "run0", tmp_path / "sim", models, flights=False)
    real = copy_run(runs / "run1", tmp_path / "real", models)
    res = check(capsys, sim, real, tmp_path / "o")
    pr = res["prediction"]
    assert pr["unit"] == "model" and pr["pooled"]["tau"] == 1.0 and pr["verdict"].startswith(
        "prediction-model ranking carries over")
    assert "save_flights = 0" in res["forces"]["skipped"] and "SIM_RUN" in res["forces"]["skipped"]


# ---- bad input: one line, exit 2 -----------------------------------------------------------------
def _rename_methods(df):
    df["method"] = "X-" + df["method"]
    return df


def _rename_winds(df):
    df["wind"] = "storm-" + df["wind"]
    return df


def _only_pid(df):
    return df[df["method"] == "PID"]


def _log_folder(src: Path, dst: Path, how: str) -> Path:
    from ddbench.data.flightlog import FlightLog, vec_cols

    log = FlightLog.load(next(iter(sorted((src / "flights").glob("*.parquet")))))
    dst.mkdir()
    if how == "no-ref-columns":
        log.df = log.df.drop(columns=vec_cols("ref_p"))
    else:                                         # an imported log without set-points: ref = measured p
        for name in ("p", "v", "a"):
            log.df[vec_cols(f"ref_{name}")] = log.df[vec_cols(name)].to_numpy()
        log.meta["ref_source"] = "measured (mapping has no [reference])"
    log.save(dst / "flight.parquet")
    return dst


@pytest.mark.parametrize("case, words", [
    ("no-shared-method", ["share no method", "AC0", "X-AC0", "--by controller"]),
    ("no-shared-condition", ["share no condition", "wind=storm-breeze", "--match"]),
    ("single-method", ["share a single method (PID)", "at least 2", "--forces-only"]),
    ("no-ref-columns", ["missing columns ref_p_x, ref_p_y, ref_p_z", "flight.parquet"]),
    ("no-reference", ["flight.parquet", "no reference trajectory", "--forces-only"]),
    ("unfinished", ["unfinished run", "--resume"]),
    ("missing", ["REAL_LOGS", "no such file or folder"]),
    ("bad-match", ["--match", "'colour'"]),
])
def test_bad_input_is_one_line_exit_2(runs, capsys, tmp_path, case, words):
    real, extra = tmp_path / "real", []
    if case == "no-shared-method":
        copy_run(runs / "run1", real, _rename_methods)
    elif case == "no-shared-condition":
        copy_run(runs / "run1", real, _rename_winds)
    elif case == "single-method":
        copy_run(runs / "run1", real, _only_pid)
    elif case in ("no-ref-columns", "no-reference"):
        _log_folder(runs / "run1", real, case)
    elif case == "unfinished":
        copy_run(runs / "run1", real)
        (real / "records.parquet").unlink()
    elif case == "bad-match":
        real, extra = runs / "run1", ["--match", "wind,colour"]
    out = tmp_path / "o"
    rc, stdout, err = cli(capsys, "check", "sim-to-real", runs / "run0", real, "--out", out, *extra)
    assert rc == 2, (case, err)
    line = err.strip()
    assert len(line.splitlines()) == 1 and line.startswith("error: ") and "Traceback" not in err, line
    for w in words:
        assert w in line, (case, w, line)
    assert stdout == "" and not out.exists()      # nothing written, no empty --out left behind


def test_bad_input_exits_2_from_the_console_script(runs, tmp_path):
    r = run_in_process("check", "sim-to-real", str(runs / "run0"),
                        str(runs / "run0"), "--out", str(tmp_path / "o"), "--by", "pilot")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--by" in r.stderr, r.stderr


# ---- force-only mode (issue 38 item 7) -----------------------------------------------------------
@pytest.mark.skipif(not CF.is_file(), reason="shared/data Crazyflie log not present")
def test_forces_only_flies_the_crazyflie_along_the_logs_path(capsys, tmp_path):
    from ddbench.data.importers import import_log, save_logs

    real = tmp_path / "cf"
    save_logs(import_log(CF, "csv", mapping="crazyflie", vehicle="crazyflie", rate_hz=None), CF, real)
    rc, _, err = cli(capsys, "check", "sim-to-real", real, real, "--out", tmp_path / "x")    # no ranking
    assert rc == 2 and "no reference trajectory" in err and "--forces-only" in err
    res = check(capsys, tmp_path / "sim", real, tmp_path / "o", "--fly-sim-from-log", "--trials", "2")
    assert res["mode"] == "forces-only" and "ranking" not in res
    assert sorted(p.name for p in (tmp_path / "sim").iterdir()) == ["crazyflie-flight-sim-t0.parquet",
                                                                    "crazyflie-flight-sim-t1.parquet"]
    f = res["forces"]
    assert f["sim"]["flights"] == 2 and f["real"]["flights"] == 1 and f["sim"]["m_bar_kg"] == f["real"]["m_bar_kg"]
    assert abs(f["sim"]["rate_hz"] / f["real"]["rate_hz"] - 1) < 0.05          # flown at the log's rate
    assert all(0 < a["std_ratio"] < 10 for a in f["axes"].values()), f["axes"]
    assert res["verdict"].startswith("forces only: sim/real force std ratio x ")
    again = check(capsys, tmp_path / "sim", real, tmp_path / "o2", "--forces-only")   # the flights, reread
    assert again["forces"]["axes"] == f["axes"]
