"""Sim-to-real check (``ddbench check sim-to-real SIM_RUN REAL_LOGS --out DIR``): does the ranking of the
controllers (methods) measured in simulation carry over to real flights, and how do the forces the
nominal model leaves unexplained compare?

Inputs. Each side is either a results folder written by ``ddbench eval matrix`` (``records.parquet``,
one row per trial, read by :func:`ddbench.report.tables.load_run`; its stored flight logs under
``flights/`` when the task saved any) or a folder of flight logs (:class:`~ddbench.data.flightlog.FlightLog`
Parquet files: ``ddbench data import`` output, ``data collect`` output, a run's ``flights/``). A flight
log's labels come from its metadata: ``method`` (else ``controller``, else "unknown"), ``controller``,
``model`` and the condition labels; its tracking RMSE is sqrt(mean_t ‖p − p_ref‖²) (the true position
when logged, as :func:`ddbench.eval.closed_loop.flight_metrics`) and its prediction RMSE
sqrt(mean_t ‖Ĥ − H‖²) over the steps with a model estimate ``h_hat``.

Trials used. A record counts when its status is ok (not crashed, not failed), its vehicle can hover
(``feasible``) and its RMSE is finite; a flight log when it did not crash. A row that learns nothing
is stored once per training seed (``train_seed_shared``): it is counted once.

Conditions. A condition is the shared labels (trajectory, wind, payload, speed) of a trial
(``--match`` picks a subset; none: one condition holding every trial). Missing labels (a hover
cell's speed) read "—". The ranking compares the rows present on both sides of a condition with at
least one usable trial each.

Kendall τ. Per condition k, over the n_k rows (methods, or controllers with ``by="controller"``)
present on both sides, with x_i, y_i the sim and real mean tracking RMSE of row i, over the
P_k = n_k (n_k − 1) / 2 pairs i < j:

    S_k = Σ_{i<j} sign(x_i − x_j) · sign(y_i − y_j)        (concordant − discordant pairs)
    a_k = #{i<j: x_i ≠ x_j},  b_k = #{i<j: y_i ≠ y_j}       (pairs not tied on each side)
    τ_k = S_k / sqrt(a_k b_k)                                (Kendall's τ-b of the condition)

Pooled τ (pairs counted only within conditions, never across them, so a condition's overall level
— a windy path is harder for every controller — is not mistaken for agreement):

    τ_pooled = Σ_k S_k / sqrt(Σ_k a_k · Σ_k b_k)

the τ-b of the pooled within-condition pairs; without ties it is the pair-weighted mean
Σ_k P_k τ_k / Σ_k P_k of the per-condition τ. Conditions with fewer than two shared rows add no pairs.

Bootstrap CIs (``n_boot`` draws, default 2000, seeded; two-sided percentile ``level``, default 95 %):
each draw resamples, independently for each side and each row × condition cell, that cell's trials
with replacement (the same count), recomputes the cell means and from them every τ_k and τ_pooled.
A cell with one trial does not vary, so the CI then shows only the other cells' spread.

Verdict on τ_pooled [lo, hi]: lo > 0 → "carries over"; hi < 0 → "does not carry over (reversed)";
otherwise (the CI contains 0) → "does not carry over" when hi < :data:`TAU_AGREE` (the CI rules out
even moderate agreement), else "cannot tell (CI contains 0)".

Prediction ranking. When both sides have finite prediction RMSE (``pred_rmse_n``, N) for at least two
shared models, the same τ (per condition, pooled, with CIs) of the models ranked by their mean
prediction RMSE (rows: the ``model`` label); else it is skipped with the reason.

Unexplained force. From the columns every flight log has, per row t (N, world frame):

    F_t = m̄ g ẑ − H_t

with H the log's residual (paper eq. 3, H_t = u_t − m̄ a_{t+1}: the thrust force u minus m̄ times the
estimated acceleration of the period it drives; an imported log may hold a logged force instead,
its ``H_source`` says which) and m̄ the log's nominal mass (``meta["m_bar"]``). So F_t = m̄ (a_{t+1} + g ẑ)
− u_t: the force that moves the vehicle beyond its thrust and weight (drag, wind, payload, thrust-model
and mass errors; zero for a vehicle that is exactly the nominal model). Per side, per axis, the mean
and standard deviation (ddof 1) over all rows of the flights used (in ranking mode the flights of the
rows × conditions compared; with ``forces_only`` every flight), and the ratios sim/real of each. A
mean whose size is below :data:`MEAN_RESOLVED` of its side's spread is flagged: its ratio is then a
ratio of two near-zero numbers. A results folder without stored flights skips the forces with that
reason. The sides' m̄ and sampling rates are reported: a std depends on the bandwidth it is sampled at.

Force-only mode (``forces_only``): real logs from one controller without a reference trajectory
(e.g. the bundled Crazyflie log) have no tracking error to rank; only the force statistics are
compared. :func:`fly_from_logs` makes their simulated counterpart: it flies a vehicle with a
controller (default PID) along each real log's own path, a min-snap path through waypoints every
``spacing`` m of arc length of the logged positions (``{"type": "waypoints"}``,
:mod:`ddbench.trajectories.parametric`), at the mean speed that takes the log's duration and at the
log's own sampling rate.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from ddbench.data.flightlog import META_KEY, FlightLog, list_logs, load_logs
from ddbench.data.residual import unexplained_force as force
from ddbench.errors import DataError, UserError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.matrix import build_controller
from ddbench.io import strict_json, write_json, write_text
from ddbench.metrics.errors import rms, vector_rmse
from ddbench.metrics.stats import infeasible_mask, seed_shared_mask
from ddbench.report.tables import load_run
from ddbench.trajectories import get_trajectory
from ddbench.trajectories.parametric import MIN_START_Z, MIN_Z

CONDITION_KEYS = ("trajectory", "wind", "payload", "speed")
UNITS = ("method", "controller")
N_BOOT = 2000
LEVEL = 0.95
#: a CI containing 0 whose upper end is below this reads "does not carry over" (else "cannot tell")
TAU_AGREE = 0.5
#: a side's mean force on an axis counts as resolved when |mean| >= this fraction of its std
MEAN_RESOLVED = 0.1
JSON_NAME = "sim-to-real.json"
CSV_NAME = "sim-to-real.csv"
CSV_COLUMNS = ("section", "condition", "item", "stat", "sim", "real", "ratio", "tau", "ci_low", "ci_high",
               "n_sim", "n_real", "n_pairs")
MISSING = "—"
AXES = ("x", "y", "z")


# ---- the two sides -----------------------------------------------------------------------------
@dataclass
class Side:
    """One side of the comparison: ``trials`` holds one row per trial (labels, ``rmse_m``,
    ``pred_rmse_n``, ``usable``, ``source``); ``flight_files`` the stored flight logs of a results
    folder (``flights/``) or the logs of a flight-log folder, loaded on demand by :meth:`log`."""

    role: str                     # "SIM_RUN" | "REAL_LOGS"
    path: Path
    kind: str                     # "run" | "logs"
    trials: pd.DataFrame
    flight_files: list[Path] = field(default_factory=list)
    no_reference: list[tuple[str, str]] = field(default_factory=list)   # (file, why)
    keys: tuple[str, ...] = CONDITION_KEYS                              # the condition labels matched
    _logs: dict[Path, Any] = field(default_factory=dict, repr=False)

    def log(self, path: Path):
        if path not in self._logs:
            self._logs[path] = FlightLog.load(path)
        return self._logs[path]

    def describe(self) -> dict[str, Any]:
        ok = self.trials[self.trials["usable"]]
        return {"path": str(self.path), "kind": self.kind, "trials": int(len(self.trials)),
                "usable_trials": int(len(ok)), "methods": sorted(ok["method"].unique().tolist()),
                "controllers": sorted(ok["controller"].unique().tolist()),
                "flight_logs": len(self.flight_files)}


def label(v: Any) -> str:
    """A condition label as text: numbers as ``%g``, a missing value (None, NaN, "") as "—"."""
    if v is None or isinstance(v, bool):
        return MISSING if v is None else str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):g}" if math.isfinite(float(v)) else MISSING
    s = str(v).strip()
    return MISSING if s.lower() in ("", "nan") else s


def condition_key(labels: dict[str, Any], keys: Sequence[str]) -> str:
    return " ".join(f"{k}={label(labels.get(k))}" for k in keys) if keys else "all"


def check_match(match: str | Sequence[str] | None) -> tuple[str, ...]:
    """The condition labels to match (comma-separated text or a list); UserError on an unknown one."""
    if match is None:
        return CONDITION_KEYS
    keys = [k.strip() for k in match.split(",")] if isinstance(match, str) else [str(k).strip() for k in match]
    keys = [k for k in keys if k]
    bad = [k for k in keys if k not in CONDITION_KEYS]
    if bad:
        raise UserError(f"--match: unknown label {bad[0]!r}; expected a comma-separated subset of "
                        f"{', '.join(CONDITION_KEYS)} (or \"\" for one condition)")
    return tuple(dict.fromkeys(keys))


def load_side(path: str | Path, role: str, keys: Sequence[str] = CONDITION_KEYS) -> Side:
    """A results folder (``records.parquet``) or a folder (or file) of flight logs, as a :class:`Side`."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{role} {path}: no such file or folder")
    if path.is_dir() and (path / "records.parquet").is_file():
        return _run_side(path, role, keys)
    return _logs_side(path, role, keys)


def _run_side(path: Path, role: str, keys: Sequence[str]) -> Side:
    rec, _, _ = load_run(path)
    rec = rec.reset_index(drop=True)
    shared = seed_shared_mask(rec)
    if shared.any() and "train_seed" in rec:           # a row that learns nothing: once, not once per seed
        first = rec.loc[shared, "train_seed"].min()
        rec = rec[~shared | (rec["train_seed"] == first)].reset_index(drop=True)
    for c in ("controller", "model"):
        if c not in rec:
            rec[c] = rec["method"] if c == "controller" else ""
    rec["controller"] = rec["controller"].fillna(rec["method"]).astype(str)
    rec["model"] = rec["model"].fillna("").astype(str)
    for k in CONDITION_KEYS:
        if k not in rec:
            rec[k] = None
    if "pred_rmse_n" not in rec:
        rec["pred_rmse_n"] = np.nan
    rmse = pd.to_numeric(rec["rmse_m"], errors="coerce")
    crashed = rec["crashed"].fillna(False).astype(bool)
    usable = (rec["status"].astype(str) == "ok") & ~crashed & ~infeasible_mask(rec) & np.isfinite(rmse)
    trials = pd.DataFrame({
        "method": rec["method"].astype(str), "controller": rec["controller"], "model": rec["model"],
        **{k: rec[k] for k in CONDITION_KEYS},
        "condition": [condition_key(r, keys) for r in rec[list(CONDITION_KEYS)].to_dict("records")],
        "rmse_m": rmse, "pred_rmse_n": pd.to_numeric(rec["pred_rmse_n"], errors="coerce"),
        "usable": usable.to_numpy(), "source": str(path / "records.parquet")})
    flights = path / "flights"
    files = sorted(p for p in flights.glob("*.parquet") if not p.name.startswith(".")) if flights.is_dir() else []
    return Side(role, path, "run", trials, files, keys=tuple(keys))


def log_labels(meta: dict[str, Any]) -> dict[str, Any]:
    method = meta.get("method") or meta.get("controller") or "unknown"
    return {"method": str(method), "controller": str(meta.get("controller") or method),
            "model": str(meta.get("model") or ""), **{k: meta.get(k) for k in CONDITION_KEYS}}


def _no_reference(log) -> str | None:
    """Why ``log`` has no reference trajectory (ref_p is the measured p), or None."""
    src = str(log.meta.get("ref_source", ""))
    if src.startswith("measured"):
        return f"ref_source {src!r}"
    if np.array_equal(log.vec("ref_p"), log.vec("p")):
        return "ref_p equals the measured p in every row"
    return None


def _logs_side(path: Path, role: str, keys: Sequence[str]) -> Side:
    try:
        files = list_logs(path)
    except DataError as err:
        raise DataError(f"{role}: {err} (expected a results folder of `ddbench eval matrix` or a folder of "
                        f"flight logs)") from None
    side = Side(role, path, "logs", pd.DataFrame(), files, keys=tuple(keys))
    rows = []
    for f in files:
        log = side.log(f)
        lab = log_labels(log.meta)
        why = _no_reference(log)
        if why:
            side.no_reference.append((str(f), why))
        pos = log.vec("true_p") if log.has("true_p") else log.vec("p")
        e = np.linalg.norm(pos - log.vec("ref_p"), axis=1)
        rmse = rms(e) if len(e) else float("nan")
        pred = float("nan")
        if log.has("h_hat"):
            hh = log.vec("h_hat")
            ok = np.isfinite(hh).all(axis=1)
            if ok.any():
                pred = vector_rmse(hh[ok] - log.vec("H")[ok])
        crashed = bool(log.meta.get("crashed", False))
        rows.append({**lab, "condition": condition_key(lab, keys), "rmse_m": rmse, "pred_rmse_n": pred,
                     "usable": (not crashed) and math.isfinite(rmse), "source": str(f)})
    side.trials = pd.DataFrame(rows)
    return side


# ---- Kendall τ -----------------------------------------------------------------------------------
def pair_counts(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, a, b) of the module doc for the last axis of ``x`` and ``y`` (..., n): concordant minus
    discordant pairs and the pairs not tied in x resp. y."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    i, j = np.triu_indices(x.shape[-1], 1)
    dx, dy = np.sign(x[..., i] - x[..., j]), np.sign(y[..., i] - y[..., j])
    return (dx * dy).sum(-1), (dx != 0).sum(-1), (dy != 0).sum(-1)


def tau_b(S, a, b) -> np.ndarray:
    """S / sqrt(a b), NaN where a pair count is 0."""
    S, den = np.asarray(S, dtype=float), np.sqrt(np.asarray(a, dtype=float) * np.asarray(b, dtype=float))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, S / np.where(den > 0, den, 1.0), np.nan)


def _ci(draws: np.ndarray, level: float) -> list[float]:
    d = np.asarray(draws, dtype=float)
    d = d[np.isfinite(d)]
    if not len(d):
        return [float("nan"), float("nan")]
    lo, hi = np.quantile(d, [(1 - level) / 2, (1 + level) / 2])
    return [float(lo), float(hi)]


def rank_agreement(sim: pd.DataFrame, real: pd.DataFrame, unit: str, value: str, *, n_boot: int = N_BOOT,
                   seed: int = 0, level: float = LEVEL) -> dict[str, Any]:
    """Per-condition and pooled Kendall τ (module doc) of the rows ``unit`` ranked by their mean
    ``value`` on each side, with stratified bootstrap CIs. ``sim``/``real``: one row per usable trial
    with columns ``unit``, ``condition`` and ``value`` (finite)."""
    rng = np.random.default_rng(seed)
    groups = {}
    for name, df in (("sim", sim), ("real", real)):
        groups[name] = {k: g[value].to_numpy(dtype=float) for k, g in df.groupby(["condition", unit], sort=True)}
    conditions, rows = [], []
    S_tot, a_tot, b_tot = 0.0, 0.0, 0.0
    Sb, ab, bb = np.zeros(n_boot), np.zeros(n_boot), np.zeros(n_boot)
    for cond in sorted(set(c for c, _ in groups["sim"]) & set(c for c, _ in groups["real"])):
        units = sorted(set(u for c, u in groups["sim"] if c == cond) & set(u for c, u in groups["real"] if c == cond))
        entry: dict[str, Any] = {"condition": cond, "rows": units, "n_rows": len(units)}
        means, boots, ns = {}, {}, {}
        for side in ("sim", "real"):
            vals = [groups[side][(cond, u)] for u in units]
            means[side] = np.array([v.mean() for v in vals])
            ns[side] = [int(len(v)) for v in vals]
            boots[side] = (np.stack([v[rng.integers(0, len(v), (n_boot, len(v)))].mean(1) for v in vals], 1)
                           if units else np.zeros((n_boot, 0)))
        for k, u in enumerate(units):
            rows.append({"condition": cond, unit: u, f"sim_{value}": float(means["sim"][k]),
                         f"real_{value}": float(means["real"][k]), "n_sim": ns["sim"][k], "n_real": ns["real"][k],
                         "sim_rank": int(_ranks(means["sim"])[k]), "real_rank": int(_ranks(means["real"])[k])})
        entry["sim_order"] = [units[i] for i in np.argsort(means["sim"], kind="stable")]
        entry["real_order"] = [units[i] for i in np.argsort(means["real"], kind="stable")]
        if len(units) < 2:
            entry.update(tau=float("nan"), ci=[float("nan"), float("nan")], n_pairs=0,
                         note="fewer than 2 shared rows: no pairs")
            conditions.append(entry)
            continue
        S, a, b = pair_counts(means["sim"], means["real"])
        Sd, ad, bd = pair_counts(boots["sim"], boots["real"])
        S_tot, a_tot, b_tot = S_tot + S, a_tot + a, b_tot + b
        Sb, ab, bb = Sb + Sd, ab + ad, bb + bd
        entry.update(tau=float(tau_b(S, a, b)), ci=_ci(tau_b(Sd, ad, bd), level), n_pairs=len(units) * (len(units) - 1) // 2,
                     concordant_minus_discordant=int(S), min_trials=int(min(ns["sim"] + ns["real"])))
        conditions.append(entry)
    n_pairs = sum(c["n_pairs"] for c in conditions)
    pooled = {"tau": float(tau_b(S_tot, a_tot, b_tot)) if n_pairs else float("nan"),
              "ci": _ci(tau_b(Sb, ab, bb), level) if n_pairs else [float("nan"), float("nan")],
              "n_pairs": int(n_pairs), "n_conditions": sum(1 for c in conditions if c["n_pairs"]),
              "concordant_minus_discordant": int(S_tot),
              "definition": "tau-b over the concordant/discordant pairs counted only within conditions: "
                            "sum_k S_k / sqrt(sum_k a_k * sum_k b_k) (= the pair-weighted mean of the "
                            "per-condition tau without ties)"}
    return {"unit": unit, "value": value, "conditions": conditions, "pooled": pooled, "rows": rows,
            "n_boot": int(n_boot), "seed": int(seed), "level": float(level),
            "ci_method": "stratified percentile bootstrap: trials resampled within each side x row x condition"}


def _ranks(x: np.ndarray) -> np.ndarray:
    """1 = lowest (best); ties share the lower rank."""
    return np.array([1 + int(np.sum(x < v)) for v in x])


def verdict(pooled: dict[str, Any], what: str = "controller ranking") -> str:
    """One line from the pooled τ and its CI (module doc)."""
    tau, (lo, hi) = pooled["tau"], pooled["ci"]
    fig = f"pooled τ = {tau:.2f} [{lo:.2f}, {hi:.2f}]" if math.isfinite(tau) else "pooled τ undefined"
    if not (math.isfinite(tau) and math.isfinite(lo) and math.isfinite(hi)):
        return f"{what}: cannot tell ({fig})"
    if lo > 0:
        return f"{what} carries over ({fig})"
    if hi < 0:
        return f"{what} does not carry over: reversed ({fig})"
    if hi < TAU_AGREE:
        return f"{what} does not carry over ({fig}; the CI rules out τ ≥ {TAU_AGREE:g})"
    return f"{what}: cannot tell (CI contains 0; {fig})"


# ---- forces --------------------------------------------------------------------------------------
def unexplained_force(log) -> np.ndarray:
    """:func:`ddbench.data.residual.unexplained_force`, rows with a non-finite H dropped (N, world)."""

    F = force(log)
    return F[np.isfinite(F).all(axis=1)]


def _force_stats(side: Side, files: Sequence[Path]) -> dict[str, Any]:
    Fs, m_bars, rates = [], [], []
    for f in files:
        log = side.log(f)
        if log.meta.get("crashed"):
            continue
        F = unexplained_force(log)
        if len(F) < 2:
            continue
        Fs.append(F)
        m_bars.append(log.m_bar)
        rates.append(1.0 / float(np.median(np.diff(log.t))))
    if not Fs:
        return {"flights": 0}
    F = np.concatenate(Fs)
    return {"flights": len(Fs), "samples": int(len(F)), "mean_n": F.mean(0).tolist(), "std_n": F.std(0, ddof=1).tolist(),
            "m_bar_kg": sorted(set(round(m, 6) for m in m_bars)), "rate_hz": float(np.median(rates))}


def force_comparison(sim: Side, real: Side, cells: set[tuple[str, str]] | None, unit: str) -> dict[str, Any]:
    """Force statistics of both sides and their ratios per axis (module doc); ``cells``: the (row,
    condition) pairs whose flights count (None: every flight). {"skipped": why} when a side has none."""
    picked = {}
    for side in (sim, real):
        if not side.flight_files:
            why = ("no stored flight logs (flights/ is empty or absent: the task's save_flights = 0)"
                   if side.kind == "run" else "no flight logs")
            return {"skipped": f"{side.role} {side.path}: {why}; the force statistics need flight logs"}
        files = side.flight_files
        if cells is not None:
            files = [f for f in files if _cell_of(side, f, unit) in cells]
        picked[side.role] = files
    st = {"sim": _force_stats(sim, picked[sim.role]), "real": _force_stats(real, picked[real.role])}
    for name, side in (("sim", sim), ("real", real)):
        if not st[name]["flights"]:
            return {"skipped": f"{side.role} {side.path}: no usable flight log among the rows and conditions "
                               f"compared (crashed, or not stored)"}
    axes = {}
    for i, ax in enumerate(AXES):
        sm, rm = st["sim"]["mean_n"][i], st["real"]["mean_n"][i]
        ss, rs = st["sim"]["std_n"][i], st["real"]["std_n"][i]
        axes[ax] = {"sim_mean_n": sm, "real_mean_n": rm, "mean_ratio": sm / rm if rm != 0 else float("nan"),
                    "sim_std_n": ss, "real_std_n": rs, "std_ratio": ss / rs if rs > 0 else float("nan"),
                    "mean_diff_n": sm - rm, "mean_diff_over_real_std": (sm - rm) / rs if rs > 0 else float("nan"),
                    "mean_resolved": bool(abs(rm) >= MEAN_RESOLVED * rs and abs(sm) >= MEAN_RESOLVED * ss)}
    notes = []
    unresolved = [ax for ax, a in axes.items() if not a["mean_resolved"]]
    if unresolved:
        notes.append(f"mean force near 0 against its spread on {', '.join(unresolved)} "
                     f"(|mean| < {MEAN_RESOLVED:g} std on a side): that mean ratio compares two near-zero numbers")
    ms, mr = st["sim"]["m_bar_kg"], st["real"]["m_bar_kg"]
    if ms and mr and abs(np.mean(ms) / np.mean(mr) - 1) > 0.01:
        notes.append(f"nominal masses differ (sim m̄ {', '.join(map(str, ms))} kg, real {', '.join(map(str, mr))} kg): "
                     f"forces scale with mass")
    rs_, rr = st["sim"]["rate_hz"], st["real"]["rate_hz"]
    if abs(rs_ / rr - 1) > 0.1:
        notes.append(f"sampling rates differ (sim {rs_:.4g} Hz, real {rr:.4g} Hz): a std depends on the bandwidth")
    return {"definition": "F_t = m_bar * g * z - H_t = m_bar (a_(t+1) + g z) - u_t (N, world frame); "
                          "mean and std (ddof 1) over all rows of the flights used",
            "sim": st["sim"], "real": st["real"], "axes": axes, "notes": notes}


def _cell_of(side: Side, f: Path, unit: str) -> tuple[str, str]:
    """(row label, condition key) of the flight log ``f``, read from its metadata."""

    if f in side._logs:
        meta = side._logs[f].meta
    else:        # a results folder's flight: its labels without reading its rows
        raw = (pq.read_schema(f).metadata or {}).get(META_KEY)
        meta = json.loads(raw) if raw else {}
    lab = log_labels(meta)
    return lab[unit], condition_key(lab, side.keys)


# ---- the whole check -----------------------------------------------------------------------------
def _names(xs: Sequence[str], k: int = 6) -> str:
    xs = sorted(map(str, xs))
    return (", ".join(xs[:k]) + (f" (+{len(xs) - k} more)" if len(xs) > k else "")) or "none"


def check_options(by: str = "method", match: Any = None, n_boot: int = N_BOOT, level: float = LEVEL) -> tuple[str, ...]:
    """UserError on a bad option; the condition labels to match (:func:`check_match`)."""
    if by not in UNITS:
        raise UserError(f"--by: expected method or controller (got {by!r})")
    if n_boot < 100:
        raise UserError(f"--n-boot: expected at least 100 draws (got {n_boot})")
    if not 0 < level < 1:
        raise UserError(f"--level: expected a probability between 0 and 1 (got {level})")
    return check_match(match)


def compare(sim_path: str | Path, real_path: str | Path, *, by: str = "method", match: Any = None,
            n_boot: int = N_BOOT, seed: int = 0, level: float = LEVEL, forces_only: bool = False) -> dict[str, Any]:
    """The sim-to-real comparison of the module doc as one JSON-ready dict (UserError on bad input)."""
    keys = check_options(by, match, n_boot, level)
    sim = load_side(sim_path, "SIM_RUN", keys)
    real = load_side(real_path, "REAL_LOGS", keys)
    out: dict[str, Any] = {"sim": sim.describe(), "real": real.describe(), "by": by, "match": list(keys),
                           "mode": "forces-only" if forces_only else "ranking"}
    if forces_only:
        out["forces"] = force_comparison(sim, real, None, by)
        if "skipped" in out["forces"]:
            raise UserError(f"--forces-only: nothing to compare: {out['forces']['skipped']}")
        out["verdict"] = force_verdict(out["forces"])
        return out
    for side in (sim, real):
        if side.no_reference:
            f, why = side.no_reference[0]
            more = f" (and {len(side.no_reference) - 1} more)" if len(side.no_reference) > 1 else ""
            raise DataError(f"{side.role} {f}: no reference trajectory ({why}){more}: ranking by tracking RMSE "
                            f"needs the reference columns ref_p_x, ref_p_y, ref_p_z; --forces-only compares the "
                            f"force statistics alone")
    s_ok, r_ok = sim.trials[sim.trials["usable"]], real.trials[real.trials["usable"]]
    for side, ok in ((sim, s_ok), (real, r_ok)):
        if ok.empty:
            raise DataError(f"{side.role} {side.path}: no usable trial (every one crashed, failed or has no finite "
                            f"tracking RMSE)")
    what = "method" if by == "method" else "controller"
    shared_units = set(s_ok[by]) & set(r_ok[by])
    if not shared_units:
        raise UserError(f"SIM_RUN and REAL_LOGS share no {what}: sim has {_names(set(s_ok[by]))}; real has "
                        f"{_names(set(r_ok[by]))}" + (" (--by controller compares controllers)" if by == "method" else ""))
    shared_conds = set(s_ok["condition"]) & set(r_ok["condition"])
    if not shared_conds:
        raise UserError(f"SIM_RUN and REAL_LOGS share no condition ({', '.join(keys) or 'none'} must agree): sim has "
                        f"{_names(set(s_ok['condition']), 3)}; real has {_names(set(r_ok['condition']), 3)} "
                        f"(--match picks the labels that must agree)")
    if len(shared_units) == 1:
        raise UserError(f"SIM_RUN and REAL_LOGS share a single {what} ({next(iter(shared_units))}): a ranking needs "
                        f"at least 2; --forces-only compares the force statistics alone")
    s_use = s_ok[s_ok[by].isin(shared_units) & s_ok["condition"].isin(shared_conds)]
    r_use = r_ok[r_ok[by].isin(shared_units) & r_ok["condition"].isin(shared_conds)]
    ranking = rank_agreement(s_use, r_use, by, "rmse_m", n_boot=n_boot, seed=seed, level=level)
    if not ranking["pooled"]["n_pairs"]:
        raise UserError(f"SIM_RUN and REAL_LOGS: no condition has 2 or more {what}s with usable trials on both sides "
                        f"(shared {what}s {_names(shared_units)}; shared conditions {_names(shared_conds, 3)})")
    out["ranking"] = ranking
    out["verdict"] = verdict(ranking["pooled"], f"{what} ranking")
    out["prediction"] = _prediction(s_ok, r_ok, shared_conds, n_boot, seed, level)
    cells = {(r[by], r["condition"]) for r in ranking["rows"]}
    out["forces"] = force_comparison(sim, real, cells, by)
    return out


def _prediction(s_ok, r_ok, conds, n_boot, seed, level) -> dict[str, Any]:
    sides = {}
    for name, df in (("sim", s_ok), ("real", r_ok)):
        d = df[(df["model"] != "") & np.isfinite(df["pred_rmse_n"]) & df["condition"].isin(conds)]
        if d.empty:
            return {"skipped": f"{'SIM_RUN' if name == 'sim' else 'REAL_LOGS'} has no finite prediction RMSE "
                               f"(pred_rmse_n) of a model in the shared conditions"}
        sides[name] = d
    models = set(sides["sim"]["model"]) & set(sides["real"]["model"])
    if len(models) < 2:
        return {"skipped": f"fewer than 2 models with a prediction RMSE on both sides (shared: {_names(models)})"}
    res = rank_agreement(sides["sim"][sides["sim"]["model"].isin(models)],
                         sides["real"][sides["real"]["model"].isin(models)], "model", "pred_rmse_n",
                         n_boot=n_boot, seed=seed + 1, level=level)
    if not res["pooled"]["n_pairs"]:
        return {"skipped": "no condition has 2 or more models with a prediction RMSE on both sides"}
    res["verdict"] = verdict(res["pooled"], "prediction-model ranking")
    return res


def force_verdict(forces: dict[str, Any]) -> str:
    if "skipped" in forces:
        return f"forces only: cannot compare ({forces['skipped']})"
    a = forces["axes"]
    return ("forces only: sim/real force std ratio " + ", ".join(f"{ax} {a[ax]['std_ratio']:.2f}" for ax in AXES)
            + "; mean ratio " + ", ".join(f"{ax} {a[ax]['mean_ratio']:.2f}" + ("" if a[ax]["mean_resolved"] else "*")
                                          for ax in AXES)
            + (" (* mean near 0)" if any(not a[ax]["mean_resolved"] for ax in AXES) else ""))


# ---- output --------------------------------------------------------------------------------------
def csv_rows(res: dict[str, Any]) -> pd.DataFrame:
    rows = []
    for sec, key in (("rmse", "ranking"), ("prediction", "prediction")):
        r = res.get(key)
        if not r or "skipped" in r:
            continue
        unit, value = r["unit"], r["value"]
        for row in r["rows"]:
            rows.append({"section": sec, "condition": row["condition"], "item": row[unit], "stat": f"mean {value}",
                         "sim": row[f"sim_{value}"], "real": row[f"real_{value}"],
                         "ratio": row[f"sim_{value}"] / row[f"real_{value}"] if row[f"real_{value}"] else np.nan,
                         "n_sim": row["n_sim"], "n_real": row["n_real"]})
        for c in r["conditions"]:
            rows.append({"section": f"{sec} tau", "condition": c["condition"], "item": unit, "stat": "kendall tau-b",
                         "tau": c["tau"], "ci_low": c["ci"][0], "ci_high": c["ci"][1], "n_pairs": c["n_pairs"]})
        p = r["pooled"]
        rows.append({"section": f"{sec} tau", "condition": "pooled", "item": unit, "stat": "pooled tau-b",
                     "tau": p["tau"], "ci_low": p["ci"][0], "ci_high": p["ci"][1], "n_pairs": p["n_pairs"]})
    f = res.get("forces") or {}
    if "axes" in f:
        for ax, a in f["axes"].items():
            for stat in ("mean", "std"):
                rows.append({"section": "force", "condition": "all", "item": ax, "stat": f"{stat} F (N)",
                             "sim": a[f"sim_{stat}_n"], "real": a[f"real_{stat}_n"], "ratio": a[f"{stat}_ratio"],
                             "n_sim": f["sim"]["samples"], "n_real": f["real"]["samples"]})
    df = pd.DataFrame(rows, columns=list(CSV_COLUMNS))
    return df.astype({c: "Int64" for c in ("n_sim", "n_real", "n_pairs")})


def write_outputs(res: dict[str, Any], out: str | Path) -> list[Path]:
    """``sim-to-real.json`` and ``sim-to-real.csv`` in ``out``, each written atomically."""

    out = Path(out)
    return [write_json(out / JSON_NAME, strict_json(res)), write_text(out / CSV_NAME, csv_rows(res).to_csv(index=False))]


def _f(v, d=3) -> str:
    return f"{v:.{d}f}" if v is not None and isinstance(v, (int, float)) and math.isfinite(v) else "—"


def format_report(res: dict[str, Any]) -> str:
    s, r = res["sim"], res["real"]
    lines = [f"sim: {s['path']} ({s['kind']}, {s['usable_trials']}/{s['trials']} usable trials)",
             f"real: {r['path']} ({r['kind']}, {r['usable_trials']}/{r['trials']} usable trials)"]
    rk = res.get("ranking")
    if rk:
        lines.append(f"Kendall τ of the {rk['unit']}s ranked by mean tracking RMSE, {rk['level']:.0%} CI "
                     f"({rk['n_boot']} bootstrap draws, seed {rk['seed']}):")
        lines += _tau_lines(rk)
    pr = res.get("prediction")
    if pr is not None:
        if "skipped" in pr:
            lines.append(f"prediction-model ranking: skipped ({pr['skipped']})")
        else:
            lines.append("Kendall τ of the models ranked by mean prediction RMSE (N):")
            lines += _tau_lines(pr)
    fc = res.get("forces") or {}
    if "skipped" in fc:
        lines.append(f"forces: skipped ({fc['skipped']})")
    elif fc:
        lines.append(f"unexplained force F = m̄ g ẑ − H (N): sim {fc['sim']['flights']} flights "
                     f"({fc['sim']['samples']} rows, {fc['sim']['rate_hz']:.4g} Hz), real {fc['real']['flights']} flights "
                     f"({fc['real']['samples']} rows, {fc['real']['rate_hz']:.4g} Hz)")
        lines.append("  axis   sim mean  real mean  ratio    sim std  real std  ratio")
        for ax, a in fc["axes"].items():
            lines.append(f"  {ax}    {a['sim_mean_n']:+9.4f} {a['real_mean_n']:+9.4f}  {_f(a['mean_ratio'], 2):>6}"
                         f"{'' if a['mean_resolved'] else '*'}  {a['sim_std_n']:8.4f}  {a['real_std_n']:8.4f}  "
                         f"{_f(a['std_ratio'], 2):>5}")
        lines += [f"  note: {n}" for n in fc["notes"]]
    lines.append(f"verdict: {res['verdict']}")
    return "\n".join(lines)


def _tau_lines(rk: dict[str, Any]) -> list[str]:
    out = []
    for c in rk["conditions"]:
        out.append(f"  {c['condition']}: τ = {_f(c['tau'], 2)} [{_f(c['ci'][0], 2)}, {_f(c['ci'][1], 2)}], "
                   f"{c['n_rows']} {rk['unit']}s; sim {' < '.join(c['sim_order'])}; real {' < '.join(c['real_order'])}")
    p = rk["pooled"]
    out.append(f"  pooled within conditions: τ = {_f(p['tau'], 2)} [{_f(p['ci'][0], 2)}, {_f(p['ci'][1], 2)}] "
               f"({p['n_pairs']} pairs in {p['n_conditions']} conditions)")
    return out


# ---- force-only mode: fly the simulated counterpart of real logs ---------------------------------
def path_waypoints(p: np.ndarray, spacing: float) -> tuple[np.ndarray, list[str]]:
    """Waypoints every ``spacing`` m of arc length of the positions ``p`` (T, 3), the first and last
    position included (an intermediate one closer than spacing/2 to the last is dropped), heights
    raised to the waypoint files' floors (notes say so)."""

    p = np.asarray(p, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if s[-1] < spacing:
        raise UserError(f"the logged path is {s[-1]:.3f} m long, shorter than --spacing {spacing:g} m: "
                        f"nothing to follow")
    marks = np.arange(spacing, s[-1] - spacing / 2, spacing)
    wp = np.vstack([p[:1], p[np.searchsorted(s, marks)], p[-1:]])
    notes = []
    low = wp[:, 2] < MIN_Z
    if low.any() or wp[0, 2] < MIN_START_Z:
        notes.append(f"waypoint heights raised to >= {MIN_Z} m (first >= {MIN_START_Z} m)")
        wp[:, 2] = np.maximum(wp[:, 2], MIN_Z)
        wp[0, 2] = max(wp[0, 2], MIN_START_Z)
    return wp, notes


def fly_from_logs(real_path: str | Path, out_dir: str | Path, *, vehicle: str | None = None,
                  controller: str = "pid", trials: int = 3, wind: str = "none", spacing: float = 0.25,
                  seed: int = 0, log: Callable[[str], None] = lambda s: None) -> list[Path]:
    """Fly ``trials`` simulated counterparts of each flight log under ``real_path`` (module doc) and
    save them as flight logs ``<stem>-sim-t<k>.parquet`` in ``out_dir``; returns their paths."""

    if trials < 1:
        raise UserError(f"--trials: expected at least 1 (got {trials})")
    if not spacing > 0:
        raise UserError(f"--spacing: expected a distance > 0 m (got {spacing})")
    real_path, out_dir = Path(real_path), Path(out_dir)
    if (out_dir / "records.parquet").is_file():
        raise UserError(f"SIM_RUN {out_dir}: a results folder; --fly-sim-from-log writes the simulated flights to "
                        f"SIM_RUN, give a new or empty folder")
    if (real_path / "records.parquet").is_file():
        raise UserError(f"REAL_LOGS {real_path}: a results folder; --fly-sim-from-log flies along the paths of "
                        f"flight logs: give a folder of imported flight logs")
    files = list_logs(real_path)
    stems = [f.stem for f in files]
    ours = {f"{st}-sim-t{k}.parquet" for st in stems for k in range(trials)}
    if out_dir.is_dir():
        foreign = [p.name for p in out_dir.glob("*.parquet") if p.name not in ours and not p.name.startswith(".")]
        if foreign:
            raise UserError(f"SIM_RUN {out_dir}: holds other flight logs ({_names(foreign, 3)}); --fly-sim-from-log "
                            f"writes the simulated flights there, give a new or empty folder")
    paths = []
    for f, real in zip(files, load_logs(real_path)):
        veh = vehicle or real.meta.get("vehicle")
        if not veh:
            raise UserError(f"REAL_LOGS {f}: its metadata names no vehicle; give --vehicle NAME|TOML")
        wp, notes = path_waypoints(real.vec("p"), spacing)
        name = f"log-{f.stem}"
        tspec = {"type": "waypoints", "waypoints": wp.tolist()}
        duration = float(real.t[-1] - real.t[0])
        length = get_trajectory(name, speed=1.0, spec=tspec).length()
        speed = length / duration
        rate = min(500.0, 1.0 / float(np.median(np.diff(real.t))))
        spec = FlightSpec(trajectory=name, trajectory_spec=tspec, speed=speed, vehicle=str(veh), wind=wind,
                          hold=0.0, rate_hz=rate)
        ctrl = build_controller(controller, "spec", None, has_model=False)
        meta = {"method": controller, "sim_from_log": str(f), "waypoints": len(wp), "waypoint_spacing_m": spacing,
                "notes": notes}
        res = fly(spec, ctrl, None, [seed + k for k in range(trials)], meta=meta)
        for k, lg in enumerate(res.logs):
            paths.append(lg.save(out_dir / f"{f.stem}-sim-t{k}.parquet"))
        log(f"flew {trials} × {controller} on {veh} along {f.name}: {len(wp)} waypoints every {spacing:g} m, "
            f"{length:.2f} m at {speed:.3f} m/s, {rate:.4g} Hz, tracking RMSE "
            f"{np.mean([m['rmse_m'] for m in res.metrics]):.3f} m" + (f" ({'; '.join(notes)})" if notes else ""))
    return paths
