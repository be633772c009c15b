"""ddbench.report: tables with two-level bootstrap CIs and paired tests, Markdown/LaTeX/CSV, figures."""

import io
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ddbench.data.flightlog import FlightLog
from ddbench.errors import DataError, UserError
from ddbench.metrics.stats import hierarchical_ci
from ddbench.report import (
    make_figures,
    make_tables,
    render,
    tracking_table,
)
from ddbench.report.tables import adaptation_table, crash_table, prediction_table

TRAJ = ["complex_a", "complex_b", "complex_c", "complex_d"]
# true mean RMSE (m) per method and trajectory; GPT-AC is best on D as in the paper
MEANS = {"GP-AC": [0.047, 0.052, 0.039, 0.030], "DNN-AC": [0.032, 0.047, 0.031, 0.025],
         "GPT-AC": [0.031, 0.038, 0.028, 0.018], "DM-AC": [0.022, 0.021, 0.019, 0.023]}
N_BOOT = 500


def synth_records(n_trials=10, means=MEANS, trajectories=TRAJ, sd=0.002, seed=0, **extra):
    """Records with a per-(trajectory, trial) shared disturbance plus small per-method noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for j, traj in enumerate(trajectories):
        shared = rng.normal(0, sd, n_trials)
        for method, mu in means.items():
            own = rng.normal(0, sd / 4, n_trials)
            for k in range(n_trials):
                rows.append(dict(task="t", cell_id=f"{traj}-{method}", trajectory=traj, payload=0.0,
                                 speed=0.4, wind="none", scenario="sim", method=method,
                                 model="", controller="ac", trial=k, seed=k,
                                 rmse_m=mu[j] + shared[k] + own[k], crashed=False,
                                 status="ok", message="", **extra))
    return pd.DataFrame(rows)


def write_run(tmp_path, records, table="generic", pred=None):
    records.to_parquet(tmp_path / "records.parquet")
    if pred is not None:
        pred.to_parquet(tmp_path / "prediction.parquet")
    (tmp_path / "task.json").write_text(json.dumps({"name": "demo", "table": table,
                                                    "reference_method": "DM-AC"}))
    return tmp_path


def test_bold_marks_the_true_best_per_column():
    t = tracking_table(synth_records(), n_boot=N_BOOT)
    labels = [c.label for c in t.columns]
    assert labels == ["A", "B", "C", "D"]
    for j, c in enumerate(t.columns):
        truth = min(MEANS, key=lambda m: MEANS[m][j])
        assert [r for r in t.rows if t.cells[(r, c.key)].best] == [truth]
    md = render(t, "md")
    gpt_row = next(line for line in md.splitlines() if line.startswith("| GPT-AC"))
    d = t.cells[("GPT-AC", t.columns[3].key)]
    text = gpt_row.split("|")[5].strip()                          # column D, in bold
    assert text.startswith("**") and abs(float(text[2:].split(" ± ")[0]) - d.mean) < 1e-3
    assert t.rows[-1] == "DM-AC"                                  # reference last, paper order


def test_ci_contains_mean_and_shrinks_with_more_trials():
    rng = np.random.default_rng(1)
    small, large = rng.normal(0.05, 0.01, 10), rng.normal(0.05, 0.01, 400)
    a, b = hierarchical_ci(small, None, n_boot=N_BOOT, rng=0), hierarchical_ci(large, None, n_boot=N_BOOT, rng=0)
    for ci in (a, b):
        assert ci.ci_low <= ci.mean <= ci.ci_high
    assert (b.ci_high - b.ci_low) < 0.5 * (a.ci_high - a.ci_low)
    assert b.ci_low < 0.05 < b.ci_high
    # seeded: same seed, same interval
    assert hierarchical_ci(small, None, n_boot=N_BOOT, rng=0) == a
    t10 = tracking_table(synth_records(10), n_boot=N_BOOT)
    t80 = tracking_table(synth_records(80), n_boot=N_BOOT)
    key = t10.columns[0].key
    w = [t.cells[("GP-AC", key)].ci_high - t.cells[("GP-AC", key)].ci_low for t in (t10, t80)]
    assert w[1] < w[0]


def test_cells_do_not_depend_on_the_order_of_the_records():
    rec = synth_records()
    a = tracking_table(rec, n_boot=N_BOOT)
    b = tracking_table(rec.sample(frac=1.0, random_state=3), n_boot=N_BOOT)
    assert a.cells.keys() == b.cells.keys()
    for k, c in a.cells.items():
        d = b.cells[k]
        np.testing.assert_array_equal([c.mean, c.ci_low, c.ci_high, c.p, c.p_holm],
                                      [d.mean, d.ci_low, d.ci_high, d.p, d.p_holm])


def test_paired_test_small_for_clearly_better_large_for_identical():
    rec = synth_records()
    twin = rec[rec.method == "DM-AC"].assign(method="TWIN")   # exactly DM-AC's values
    t = tracking_table(pd.concat([rec, twin]), n_boot=N_BOOT)
    col = t.columns[0].key                                    # A: DM-AC clearly best
    # the table's test is the paired bootstrap (ddbench.metrics.stats), Holm-corrected over the table
    assert t.cells[("GP-AC", col)].p_holm < 0.01 and t.cells[("GP-AC", col)].p <= t.cells[("GP-AC", col)].p_holm
    assert t.cells[("GP-AC", col)].n_pairs == 10
    assert t.cells[("TWIN", col)].p == 1.0                    # all differences zero: no raise
    assert np.isnan(t.cells[("DM-AC", col)].p)                # no test against itself


def test_single_trial_nan_and_missing_cells():
    rec = synth_records(10)
    rec.loc[(rec.method == "GP-AC") & (rec.trial > 0), "rmse_m"] = np.nan   # only trial 0 finite
    rec = rec[~((rec.method == "DNN-AC") & (rec.trajectory == "complex_b"))]  # empty cell
    t = tracking_table(rec, n_boot=N_BOOT)
    cell = t.cells[("GP-AC", t.columns[0].key)]
    assert cell.n == 1 and np.isnan(cell.ci_low)
    md = render(t, "md")
    gp_row = next(line for line in md.splitlines() if line.startswith("| GP-AC"))
    assert "n=1" in gp_row and "±" not in gp_row.split("|")[2]
    dnn_row = next(line for line in md.splitlines() if line.startswith("| DNN-AC"))
    assert dnn_row.split("|")[3].strip() == "—"


def test_crash_counts_and_failed_trials():
    rec = synth_records(10)
    hit = rec.index[(rec.method == "GP-AC") & (rec.trajectory == "complex_a")][:3]
    rec.loc[hit, ["crashed", "status"]] = [True, "crashed"]
    rec.loc[hit, "rmse_m"] = 5.0                              # error over the flown part
    fail = rec.index[(rec.method == "DNN-AC") & (rec.trajectory == "complex_a")][:2]
    rec.loc[fail, ["status", "rmse_m"]] = ["failed", 99.0]
    t = tracking_table(rec, n_boot=N_BOOT)
    col = t.columns[0].key
    gp, dnn = t.cells[("GP-AC", col)], t.cells[("DNN-AC", col)]
    # tracking error is over completed flights: crashed trials are counted, not averaged
    assert gp.crashed == 3 and gp.n == 7 and gp.mean < 0.1
    assert dnn.failed == 2 and dnn.n == 8 and dnn.mean < 0.1  # failed trials excluded
    md = render(t, "md")
    assert "3/10 crashed" in md and "2 failed" in md
    assert any("over completed flights" in f for f in t.footnotes)
    csv = pd.read_csv(io.StringIO(render(t, "csv")))
    row = csv[(csv.method == "GP-AC") & (csv.column == "A")].iloc[0]
    assert row.crashed == 3 and row.n == 7
    # the crash rate is its own table, with the Wilson interval
    rate = crash_table(t).cells[("GP-AC", col)]
    assert rate.mean == pytest.approx(0.3) and rate.ci_low == pytest.approx(0.1078, abs=1e-3) \
        and rate.ci_high == pytest.approx(0.6032, abs=1e-3)


def _tabular_rows(tex):
    body = tex.split(r"\toprule")[1].split(r"\bottomrule")[0]
    return [r for r in body.split(r"\\") if r.strip() and r.strip() not in (r"\midrule",)]


def test_latex_booktabs_and_structure(tmp_path):
    rec = synth_records()
    pred = rec.rename(columns={"trial": "flight", "rmse_m": "pred_rmse_n"})[
        ["method", "trajectory", "payload", "speed", "flight", "pred_rmse_n"]].assign(
        model="m", pred_rmse_n=lambda d: d.pred_rmse_n * 3)
    tex = make_tables(write_run(tmp_path, rec, "I", pred), "latex")["table-I"]
    for rule in (r"\toprule", r"\midrule", r"\bottomrule", r"\begin{tabular}", r"\end{tabular}"):
        assert tex.count(rule) == 1, rule
    assert r"\textbf{" in tex and r"$\pm$" in tex and r"\cmidrule" in tex
    assert tex.count("{") - tex.count(r"\{") == tex.count("}") - tex.count(r"\}")
    ncols = len(re.search(r"\\begin\{tabular\}\{(\w+)\}", tex).group(1))
    assert ncols == 1 + 8                                     # method + 4 prediction + 4 tracking
    rows = _tabular_rows(tex)
    data_rows = [r for r in rows if "multicolumn" not in r]
    assert len(data_rows) == 1 + 4                            # header + 4 methods
    for r in data_rows:
        assert r.count("&") - r.count(r"\&") == ncols - 1
    assert (tmp_path / "tables" / "table-I.tex").read_text() == tex


def test_csv_round_trips():
    t = tracking_table(synth_records(), n_boot=N_BOOT)
    df = pd.read_csv(io.StringIO(render(t, "csv")))
    assert len(df) == 16
    assert {"method", "mean", "ci_low", "ci_high", "n", "n_seeds", "crashed", "p", "p_holm"} <= set(df.columns)
    for _, row in df.iterrows():
        cell = t.cell(row.method, row.column)
        assert row["mean"] == cell.mean and row.ci_low == cell.ci_low and row.n == cell.n
        assert (np.isnan(row.p_holm) and np.isnan(cell.p_holm)) or row.p_holm == cell.p_holm
        assert bool(row.best) == cell.best


def test_table_two_shape(tmp_path):
    rows = []
    conds = [(0.4, 0.35, "none"), (0.4, 0.5, "none"), (0.8, 0.35, "none"), (0.8, 0.5, "none"),
             (0.0, np.nan, "fan")]           # hover: no speed (NaN), as the matrix writes it
    base = {"L1": 0.10, "GP-AC": 0.098, "DNN-AC": 0.095, "GPT-AC": 0.086, "DM-AC": 0.074}
    rng = np.random.default_rng(3)
    for p, v, w in conds:
        for m, mu in base.items():
            for k in range(6):
                rows.append({"method": m, "trajectory": "hover" if w != "none" else "double_infinity",
                                 "payload": p, "speed": v, "wind": w, "trial": k, "rmse_m": mu + rng.normal(0, 0.001),
                                 "crashed": False, "status": "ok"})
    out = make_tables(write_run(tmp_path, pd.DataFrame(rows), "II"), "md")
    md = out["table-II"]
    header = md.splitlines()[2]
    assert header.count("|") == 2 + 5
    assert "Payload = 0.4 kg: v = 0.35 m/s" in header and "External wind: fan" in header
    assert header.index("Payload = 0.8") < header.index("External wind")
    assert [line.split("|")[1].strip() for line in md.splitlines()[4:9]] == list(base)
    assert (tmp_path / "tables" / "table-II.md").is_file()


def test_table_two_stress_cell_is_its_own_column_and_infeasible_trials_are_counted(tmp_path):
    rows = []
    for scen, feas in (("multimodal-feasible", [True] * 4), ("multimodal", [True, False, True, False])):
        for m, mu in (("L1", 0.1), ("DM-AC", 0.07)):
            for k in range(4):
                rows.append({"method": m, "trajectory": "double_infinity", "payload": 0.8, "speed": 0.35,
                             "wind": "none", "scenario": scen, "trial": k, "rmse_m": mu + 0.001 * k,
                             "crashed": not feas[k], "status": "crashed" if not feas[k] else "ok",
                             "feasible": feas[k]})
    t = adaptation_table(pd.DataFrame(rows))
    assert [c.group for c in t.columns] == ["Payload = 0.8 kg, multimodal", "Payload = 0.8 kg, multimodal-feasible"]
    stress = t.cells[("DM-AC", t.columns[0].key)]
    # the infeasible trials (which crashed) are excluded and counted apart from the feasible crashes
    assert stress.infeasible == 2 and stress.n == 2 and stress.crashed == 0
    assert "2 infeasible" in render(t, "md")


def test_generic_table_columns_are_varying_axes(tmp_path):
    rec = pd.concat([synth_records(5, trajectories=["complex_a", "complex_b"], seed=i).assign(
        payload=p, scenario=f"load-{p}") for i, p in enumerate((0.2, 0.6))])
    md = make_tables(write_run(tmp_path, rec, "generic"), "md")["tracking"]
    header = md.splitlines()[2]
    # scenario is a function of payload, so it adds no column; speed and wind do not vary
    assert header.split(" | ")[1:] == ["A: payload 0.2 kg", "A: payload 0.6 kg",
                                       "B: payload 0.2 kg", "B: payload 0.6 kg |"]


def test_generic_horizon_study_reuse_columns_and_ete_table(tmp_path):
    rows = []
    for n in (1, 4, 16):
        for k in range(5):
            rows.append({"method": "DM-AC", "trajectory": "hover", "payload": 0.0, "speed": np.nan,
                         "wind": "none", "n_reuse": n, "trial": k, "rmse_m": 0.02 * n ** 0.3,
                         "crashed": n == 16 and k < 2, "status": "crashed" if n == 16 and k < 2 else "ok",
                         "ete": 2.0 / n})
            rows.append({**rows[-1], "method": "PID", "n_reuse": n, "rmse_m": 0.1, "ete": np.nan,
                         "crashed": False, "status": "ok"})
    out = make_tables(write_run(tmp_path, pd.DataFrame(rows), "generic"), "md")
    assert set(out) == {"tracking", "ete", "crash-rate", "verdict", "aggregates"}
    assert "no verdict" in out["verdict"] and "gap unknown" in out["verdict"]   # no oracle row
    header = out["tracking"].splitlines()[2]
    assert header.split(" | ")[1:] == ["reuse 1", "reuse 4", "reuse 16 |"]
    assert "2/5 crashed" in out["tracking"]
    ete_pid = next(line for line in out["ete"].splitlines() if line.startswith("| PID"))
    assert ete_pid.count("—") == 3
    dm = next(line for line in out["ete"].splitlines() if line.startswith("| DM-AC"))
    assert dm.split("|")[2].strip() == "**2.000 ± 0.000**"          # all-equal trials: zero width


def test_prediction_table_coverage_best_is_closest_to_target():
    pred = pd.DataFrame([{"method": m, "trajectory": "complex_a", "flight": k, "pred_rmse_n": 0.1,
                              "coverage90": c} for m, c in [("GP-AC", 0.6), ("DM-AC", 0.88),
                                                          ("GPT-AC", 0.99)] for k in range(4)])
    t = prediction_table(pred, metric="coverage90", n_boot=N_BOOT)
    assert [r for r in t.rows if t.cells[(r, t.columns[0].key)].best] == ["DM-AC"]


def test_several_formats_at_once_write_what_one_call_each_writes(tmp_path):
    """reproduce renders md, latex and csv from one computation of the tables; the files are the
    ones three separate calls write."""
    rec = synth_records()
    (tmp_path / "one").mkdir()
    (tmp_path / "each").mkdir()
    one, each = write_run(tmp_path / "one", rec), write_run(tmp_path / "each", rec)
    first = make_tables(one, ("latex", "md", "csv"), n_boot=N_BOOT)
    for fmt in ("md", "latex", "csv"):
        out = make_tables(each, fmt, n_boot=N_BOOT)
    assert first["tracking"] == make_tables(each, "latex", n_boot=N_BOOT)["tracking"]   # the first format's text
    files = sorted(p.relative_to(one) for p in (one / "tables").iterdir())
    assert files == sorted(p.relative_to(each) for p in (each / "tables").iterdir()) and len(files) >= 5
    for f in files:
        assert (one / f).read_bytes() == (each / f).read_bytes(), f
    assert out
    with pytest.raises(UserError, match="format"):
        make_tables(one, ("md", "html"), n_boot=N_BOOT)


def test_bad_inputs_give_one_line_errors(tmp_path):
    with pytest.raises(DataError, match="records.parquet") as e:
        make_tables(tmp_path)
    assert "\n" not in str(e.value)
    synth_records(2).drop(columns=["rmse_m"]).to_parquet(tmp_path / "records.parquet")
    with pytest.raises(DataError) as e:
        make_tables(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and "records.parquet" in msg and "rmse_m" in msg
    with pytest.raises(UserError, match="format"):
        make_tables(tmp_path, "html")
    synth_records(2).to_parquet(tmp_path / "records.parquet")
    (tmp_path / "task.json").write_text(json.dumps({"table": "III"}))
    with pytest.raises(DataError, match="task.json.*table"):
        make_tables(tmp_path)


def _flight(method, traj, offset, trial=0):
    t = np.arange(0, 3, 1 / 30)
    ref = np.stack([np.cos(t), np.sin(t), np.full_like(t, 1.0)], axis=1)
    z = np.zeros_like(ref)
    return FlightLog.from_arrays(t, meta={"method": method, "trajectory": traj, "trial": trial},
                                 p=ref + offset, v=z, a=z, omega=z, u=z, u_prev=z, H=z,
                                 ref_p=ref, ref_v=z, ref_a=z,
                                 q=np.tile([1.0, 0, 0, 0], (len(t), 1)))


def test_figures_are_written_and_non_empty(tmp_path):
    write_run(tmp_path, synth_records(4), "generic")
    (tmp_path / "flights").mkdir()
    _flight("DM-AC", "complex_a", 0.01).save(tmp_path / "flights" / "dm-a-0.parquet")
    _flight("GP-AC", "complex_a", 0.05).save(tmp_path / "flights" / "gp-a-0.parquet")
    files = make_figures(tmp_path)
    names = sorted(f.name for f in files)
    assert names == ["bars-tracking.png", "error-complex_a.png", "flight-dm-a-0.png",
                     "flight-gp-a-0.png"]
    for f in files:
        assert f.parent == tmp_path / "figures"
        data = f.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not [p for p in (tmp_path / "figures").iterdir() if p.name.startswith(".")]


def test_capped_flight_plots_cover_every_method_before_a_second_seed(tmp_path):
    write_run(tmp_path, synth_records(4), "generic")
    (tmp_path / "flights").mkdir()
    for s in range(3):
        _flight("DM-AC", "complex_a", 0.01).save(tmp_path / "flights" / f"DM-AC-c1-s{s}_t0.parquet")
    _flight("GP-AC", "complex_a", 0.05).save(tmp_path / "flights" / "GP-AC-c1-s0_t0.parquet")
    names = {f.name for f in make_figures(tmp_path, max_flights=2) if f.name.startswith("flight-")}
    assert names == {"flight-DM-AC-c1-s0_t0.png", "flight-GP-AC-c1-s0_t0.png"}


def test_figures_with_nothing_to_plot(tmp_path):
    with pytest.raises(DataError, match="nothing to plot"):
        make_figures(tmp_path)


def test_report_figures_max_flights_flag_caps_the_flight_plots(tmp_path):
    import subprocess
    import sys

    write_run(tmp_path, synth_records(4), "generic")
    (tmp_path / "flights").mkdir()
    for s in range(3):
        _flight("DM-AC", "complex_a", 0.01).save(tmp_path / "flights" / f"DM-AC-c1-s{s}_t0.parquet")
    cmd = [sys.executable, "-m", "ddbench.cli", "report", "figures", str(tmp_path), "--json"]
    r = subprocess.run([*cmd, "--max-flights", "1"], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert sum(Path(f).name.startswith("flight-") for f in json.loads(r.stdout)["files"]) == 1
    r = subprocess.run([*cmd, "--max-flights", "-1"], capture_output=True, text=True, check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--max-flights" in r.stderr
