"""Is the residual H multimodal? Hartigan's dip test per path segment, done honestly (paper App. A).

Procedure (paper Appendix A, Table III), for repeated flights of one path:

1. Path phase ``s`` in [0, 1] per sample: cumulative arc length of the reference ``ref_p`` divided by
   the path length (time normalised by the longest flight's duration for a stationary reference,
   e.g. hover). The reference is the same in every flight, so equal ``s`` means the same place.
2. ``segments`` equal bins of ``s``; the samples of all flights in a bin are pooled.
3. Per segment and axis of H (N): Hartigan's dip test (``diptest.diptest``) -> ``p_raw``.
4. Per axis, the segment p-values are combined with Fisher (X^2 = -2 sum ln p_i, 2S d.o.f.),
   Stouffer (Z = sum Phi^-1(1 - p_i) / sqrt(S)) and Tippett (min p_i, 1 - (1 - p_min)^S), via
   ``scipy.stats.combine_pvalues``.

Honest additions (what the paper's test alone cannot tell apart):

* **Trend removal.** A smooth change of H *along the path inside one segment* (e.g. a swing from
  +A to -A through a turn) makes the pooled histogram U-shaped and the dip test reject although
  nothing is multimodal at any one place. We fit a polynomial in phase (degree ``detrend_degree``,
  default cubic) to the pooled samples of the segment and test the residuals -> ``p_detrended``.
  A function of phase alone cannot remove differences *between flights at the same place*, so true
  flight-to-flight regimes survive it. ``trend_caveat`` marks segments where the raw test rejects
  and the detrended one does not.
* **Aerodynamic part alone** (``p_aero``), where it is known (simulation truth ``f_aero``, else
  ``H_true``), detrended the same way when ``detrend`` is on.
* **Power.** ``power_sep_sigma``: the smallest separation (in sigma of each component) of an equal
  two-Gaussian mixture the dip test detects 80 % of the time at this segment's n (see ``power.py``).
  A non-rejection only rules out modes further apart than this.
* **Second opinion.** 1- vs 2-component Gaussian mixture by BIC (``sklearn.mixture``) on the tested
  values; ``delta_bic = BIC_1 - BIC_2`` (> 0 favours two components), ``bic_k`` the preferred count,
  ``bic_sep_sigma`` = |mu_1 - mu_2| / sqrt(mean component variance) of the 2-component fit.

* **Conditional test** (``conditional = (0, 8, 16)``, :mod:`.conditional`): the dip test on the
  residual of H_{t+k} after a cross-fitted ridge map of the current condition (zeta_t, u_{t-1}), next
  to the marginal test of H_{t+k}, per k: tests ``marginal k=K`` and ``conditional k=K`` in the
  summary, columns ``p_marginal_kK`` / ``p_conditional_kK`` per segment, ``verdict["conditional"]``.

Caveats stated in the verdict: samples within a flight are autocorrelated and segments are not
independent, so the combined p-values are optimistic; the tabulated dip p-values are calibrated
against the uniform distribution and are conservative for peaked unimodal data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import combine_pvalues
from sklearn.mixture import GaussianMixture

from ddbench.analysis import conditional as cond
from ddbench.analysis.figures import pvalue_figure
from ddbench.analysis.phase import path_phase  # noqa: F401 (importable from here too)
from ddbench.analysis.power import min_detectable_separation
from ddbench.data.flightlog import AXES, FlightLog
from ddbench.errors import UserError
from ddbench.io import atomic_path, write_json, write_text
from ddbench.metrics.modality import dip_pvalue

METHODS = ("fisher", "stouffer", "tippett")
METHOD_NAMES = {"fisher": "Fisher", "stouffer": "Stouffer", "tippett": "Tippett"}
TESTS = ("raw", "detrended", "aero")
#: p-values are clipped into [P_CLIP, 1 - P_CLIP] before combining: diptest's table resolves
#: probabilities only down to 1 - 0.99999 = 1e-5 and returns exactly 0 beyond it, where Fisher and
#: Stouffer are undefined (log 0, Phi^-1(0)); treating "p < 1e-5" as 1e-5 is conservative.
P_CLIP = 1e-5


# ------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------
def combine(pvalues: Sequence[float]) -> dict[str, float]:
    """Fisher / Stouffer / Tippett combination of independent p-values (scipy.stats.combine_pvalues)."""
    p = np.clip(np.asarray(pvalues, dtype=float), P_CLIP, 1.0 - P_CLIP)
    p = p[np.isfinite(p)]
    if len(p) == 0:
        return {m: float("nan") for m in METHODS}
    return {m: float(combine_pvalues(p, method=m).pvalue) for m in METHODS}


def detrend_poly(phase: np.ndarray, y: np.ndarray, degree: int = 3) -> np.ndarray:
    """Residuals of y after a least-squares polynomial fit in phase (phase rescaled to [-1, 1])."""
    phase = np.asarray(phase, dtype=float)
    y = np.asarray(y, dtype=float)
    lo, hi = phase.min(), phase.max()
    if hi - lo <= 0 or degree < 1:
        return y - y.mean()
    z = 2.0 * (phase - lo) / (hi - lo) - 1.0
    deg = min(degree, len(np.unique(z)) - 1)
    coef = np.polynomial.polynomial.polyfit(z, y, deg)
    return y - np.polynomial.polynomial.polyval(z, coef)


def bic_components(y: np.ndarray, seed: int = 0) -> tuple[int, float, float]:
    """(preferred k in {1, 2}, BIC_1 - BIC_2, separation of the 2-component fit in sigma units)."""
    y = np.asarray(y, dtype=float).reshape(-1, 1)
    if np.ptp(y) == 0:
        return 1, float("-inf"), 0.0
    reg = 1e-9 * float(np.var(y)) + 1e-12
    # 1-D: start the two components at the quartiles (deterministic; avoids a k-means init per fit)
    g1 = GaussianMixture(1, random_state=seed, reg_covar=reg, init_params="random_from_data",
                         means_init=[[float(np.mean(y))]]).fit(y)
    q1, q3 = np.quantile(y, [0.25, 0.75])
    g2 = GaussianMixture(2, random_state=seed, reg_covar=reg, init_params="random_from_data",
                         means_init=[[float(q1)], [float(q3)]], max_iter=200).fit(y)
    d = float(g1.bic(y) - g2.bic(y))
    mu = g2.means_.ravel()
    var = g2.covariances_.ravel()
    sep = float(abs(mu[0] - mu[1]) / math.sqrt(max(float(np.mean(var)), 1e-300)))
    return (2 if d > 0 else 1), d, sep


# ------------------------------------------------------------------------------------------------
# result
# ------------------------------------------------------------------------------------------------
@dataclass
class MultimodalityResult:
    """per_segment: one row per (segment, axis); summary: Table-III shape (test, method) x axis."""

    per_segment: pd.DataFrame
    summary: pd.DataFrame
    verdict: dict
    meta: dict = field(default_factory=dict)

    def to_markdown(self) -> str:
        axes = list(self.summary.columns)
        lines = [(f"# Multimodality of H: Hartigan's dip test on {self.meta.get('segments')} path segments, "
                 f"{self.meta.get('flights')} flights"), ""]
        for test in self.summary.index.get_level_values(0).unique():
            if " k=" in test:                    # the marginal/conditional pairs: one table below
                continue
            lines += [f"## Combined p-values: {test}", "",
                      "| method | " + " | ".join(f"H_{a}" for a in axes) + " |",
                      "|---|" + "---|" * len(axes)]
            for m in METHODS:
                row = self.summary.loc[(test, METHOD_NAMES[m])]
                lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(_fmt_p(row[a]) for a in axes) + " |")
            lines.append("")
        lines += ["## Per axis", "", ("| axis | segments rejecting (raw) | (detrended) | trend caveats | "
                  "BIC prefers 2 | median detectable separation (sigma) |"), "|---|---|---|---|---|---|"]
        for a in axes:
            v = self.verdict["axes"][a]
            lines.append(f"| {a} | {v['n_reject_raw']} | {v['n_reject_detrended']} | {v['n_trend_caveat']} | "
                         f"{v['frac_bic2']:.0%} | {_fmt_num(v['median_power_sep_sigma'])} |")
        cv = self.verdict.get("conditional")
        if cv:
            dt = cv.get("dt_s")
            lines += ["", "## Marginal vs conditional on (ζ_t, u_{t−1}), H k steps ahead", "",
                      (f"{cv['method']} combination; 'segments' = segments rejecting at alpha = {self.meta.get('alpha')} "
                       f"of those tested; k in outer steps" + (f" ({dt * 1000:.1f} ms each on average)" if dt and np.isfinite(dt) else "")
                       + "."), "",
                      "| k | axis | marginal p | segments | conditional p | segments |", "|---|---|---|---|---|---|"]
            for kk, row in cv["by_k"].items():
                for a in axes:
                    r = row[a]
                    lines.append(f"| {kk} | {a} | {_fmt_p(r['p_marginal'])} | {r['n_reject_marginal']}/{r['n_segments']} | "
                                 f"{_fmt_p(r['p_conditional'])} | {r['n_reject_conditional']}/{r['n_segments']} |")
            lines += ["", cv["sentence"]]
        lines += ["", "## Verdict", ""]
        lines += [f"- {self.verdict['axes'][a]['sentence']}" for a in axes]
        lines += ["", self.verdict["overall"], ""]
        return "\n".join(lines)

    def to_latex(self) -> str:
        axes = list(self.summary.columns)
        out = ["\\begin{table}[t]", "\\centering",
               ("\\caption{Combined p-values of Hartigan's dip statistic "
               f"({self.meta.get('segments', 0)} segments, {self.meta.get('flights', 0)} flights).}}"),
               "\\begin{tabular}{ll" + "c" * len(axes) + "}", "\\hline",
               "Test & Method & " + " & ".join(f"$\\mathcal{{H}}_{a}$" for a in axes) + " \\\\ \\hline"]
        for test in self.summary.index.get_level_values(0).unique():
            for m in METHODS:
                row = self.summary.loc[(test, METHOD_NAMES[m])]
                name = {"fisher": "Fisher's $\\chi$-square"}.get(m, METHOD_NAMES[m] + "'s")
                out.append(f"{test} & {name} & " + " & ".join(_fmt_p(row[a]) for a in axes) + " \\\\")
            out.append("\\hline")
        out += ["\\end{tabular}", "\\end{table}", ""]
        return "\n".join(out)

    def to_csv(self, path: str | Path) -> None:
        """Per-segment table to ``path``; the combined table to ``<stem>_summary.csv`` beside it."""
        path = Path(path)
        with atomic_path(path) as tmp:
            self.per_segment.to_csv(tmp, index=False)
        write_text(path.with_name(path.stem + "_summary.csv"), self.summary.reset_index().to_csv(index=False))

    def to_json(self) -> dict:
        summ = {f"{t}/{m}": {a: _nan_none(v) for a, v in row.items()}
                for (t, m), row in self.summary.iterrows()}
        per = [{k: _nan_none(v) for k, v in r.items()} for r in self.per_segment.to_dict(orient="records")]
        return {"meta": self.meta, "summary": summ, "verdict": self.verdict, "per_segment": per}


def write_multimodality_outputs(result: MultimodalityResult, out_dir: str | Path,
                                stem: str = "multimodality") -> dict[str, Path]:
    """<stem>.md, .tex, .csv (+ _summary.csv), .json and <stem>_pvalues.png under ``out_dir``."""

    out = Path(out_dir)
    paths = {"md": out / f"{stem}.md", "tex": out / f"{stem}.tex", "csv": out / f"{stem}.csv",
             "json": out / f"{stem}.json", "png": out / f"{stem}_pvalues.png"}
    write_text(paths["md"], result.to_markdown())
    write_text(paths["tex"], result.to_latex())
    result.to_csv(paths["csv"])
    write_json(paths["json"], result.to_json())
    pvalue_figure(result, paths["png"])
    return paths


def _fmt_p(p: float) -> str:
    if p is None or not np.isfinite(p):
        return "n/a"
    return f"{p:.4f}" if p >= 1e-4 else f"{p:.1e}"


def _fmt_num(x: float) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.2f}"


def _nan_none(v: Any) -> Any:
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return None if not math.isfinite(v) else v
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


# ------------------------------------------------------------------------------------------------
# analysis
# ------------------------------------------------------------------------------------------------
def analyse(logs: list[FlightLog], segments: int = 100, axes=("x", "y", "z"), alpha: float = 0.05,
            detrend: bool = True, power: bool = True, seed: int = 0, *, detrend_degree: int = 3,
            min_samples: int = 20, min_flights: int = 2, bic_fraction: float = 0.2,
            verdict_method: str = "fisher", conditional: Sequence[int] | None = None, ridge: float = 1e-3,
            guard: int = 15) -> MultimodalityResult:
    """Dip-test multimodality analysis of H over repeated flights of one path (see module doc).

    ``supported`` on an axis requires the combined (``verdict_method``) p-value of the detrended test
    (raw when ``detrend`` is off) below ``alpha`` AND at least ``bic_fraction`` of the segments
    preferring two Gaussian components by BIC. ``conditional`` (steps ahead k, e.g. (0, 8, 16)) adds
    the marginal and conditional tests of H_{t+k} (module doc; ``ridge``, ``guard``: :mod:`.conditional`).
    """
    logs = list(logs)
    axes = tuple(axes)
    _check_args(logs, segments, axes, alpha, min_flights, verdict_method)
    phases = path_phase(logs)

    ks: tuple[int, ...] = ()
    ahead: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if conditional is not None:
        ks = cond.check_ks(conditional)
        cond.check_logs(logs)
        seg_of = [cond.segment_index(ph, segments) for ph in phases]
        for kk in ks:
            mk, rk = cond.cross_fitted_residuals(logs, seg_of, segments, kk, ridge, guard)
            ahead[kk] = (np.concatenate(mk), np.concatenate(rk))

    aero_src = next((n for n in ("f_aero", "H_true") if all(log.has(n) for log in logs)), None)
    H = np.concatenate([log.vec("H") for log in logs])
    A = np.concatenate([log.vec(aero_src) for log in logs]) if aero_src else None
    s = np.concatenate(phases)
    flight = np.concatenate([np.full(len(log), i) for i, log in enumerate(logs)])
    ok = np.isfinite(s) & np.all(np.isfinite(H), axis=1)
    H, s, flight = H[ok], s[ok], flight[ok]
    A = A[ok] if A is not None else None
    ahead = {kk: (mk[ok], rk[ok]) for kk, (mk, rk) in ahead.items()}
    seg = np.minimum((s * segments).astype(int), segments - 1)
    counts = np.bincount(seg, minlength=segments)
    if counts.min() < min_samples:
        worst = int(np.argmin(counts))
        raise UserError(f"need >= {min_samples} samples per segment; have {int(counts.min())} in segment {worst} "
                        f"({len(logs)} flights, {segments} segments): use fewer --segments or more flights")

    rows = []
    for k in range(segments):
        m = seg == k
        n = int(m.sum())
        sep80 = min_detectable_separation(n, alpha, seed=seed) if power else float("nan")
        for a in axes:
            rows.append(_axis_row(a, k, m, n, sep80, H, A, s, flight, ahead, segments, detrend, detrend_degree,
                                  alpha, seed))
    per = pd.DataFrame(rows)

    summary = _combined(per, axes, detrend, A is not None, ks)

    verdict = _verdict(per, summary, axes, alpha, detrend, bic_fraction, verdict_method, aero_src)
    if ks:
        verdict["conditional"] = _conditional_verdict(per, summary, axes, alpha, verdict_method, ks,
                                                      float((logs[0].t[-1] - logs[0].t[0]) / (len(logs[0]) - 1)) if len(logs[0]) > 1 else float("nan"))
    meta = {"segments": segments, "flights": len(logs), "samples": len(H), "alpha": alpha, "detrend": detrend,
                "detrend_degree": detrend_degree, "aero_source": aero_src, "seed": seed,
                "trajectory": logs[0].meta.get("trajectory"), "verdict_method": verdict_method,
                "bic_fraction": bic_fraction, "conditional_k": list(ks), "ridge": ridge if ks else None,
                "guard": guard if ks else None}
    return MultimodalityResult(per, summary, verdict, meta)


def _axis_row(a: str, k: int, m: np.ndarray, n: int, sep80: float, H, A, s, flight, ahead, segments: int,
              detrend: bool, detrend_degree: int, alpha: float, seed: int) -> dict[str, Any]:
    """One (segment ``k``, axis ``a``) row of the per-segment table: the dip tests of H (raw, detrended),
    of the aerodynamic force, of H_{t+k} marginal and conditional, and the BIC mixture fit."""
    j = AXES.index(a)
    y = H[m, j]
    dip, p_raw = dip_pvalue(y)
    yd = detrend_poly(s[m], y, detrend_degree) if detrend else y
    dip_d, p_d = dip_pvalue(yd) if detrend else (dip, p_raw)
    if A is not None:
        ya = A[m, j]
        ya = detrend_poly(s[m], ya, detrend_degree) if detrend else ya
        p_a = dip_pvalue(ya)[1]
    else:
        p_a = float("nan")
    bic_k, dbic, bsep = bic_components(yd, seed)
    extra = {}
    for kk, (mk, rk) in ahead.items():
        for name, src in (("marginal", mk), ("conditional", rk)):
            v = src[m, j]
            fin = np.isfinite(v)
            if fin.sum() < 4:
                extra[f"p_{name}_k{kk}"] = float("nan")
                continue
            v = detrend_poly(s[m][fin], v[fin], detrend_degree) if detrend else v[fin]
            extra[f"p_{name}_k{kk}"] = dip_pvalue(v)[1]
    return {**extra, "segment": k, "axis": a, "n": n, "flights": len(np.unique(flight[m])),
            "phase_lo": k / segments, "phase_hi": (k + 1) / segments,
            "dip": dip, "p_raw": p_raw, "dip_detrended": dip_d, "p_detrended": p_d, "p_aero": p_a,
            "bic_k": bic_k, "delta_bic": dbic, "bic_sep_sigma": bsep, "power_sep_sigma": sep80,
            "trend_caveat": bool(detrend and p_raw < alpha and p_d >= alpha)}


def _combined(per: pd.DataFrame, axes, detrend: bool, has_aero: bool, ks) -> pd.DataFrame:
    """Each test's per-segment p-values combined over the segments, per axis and combination method."""
    tests = ["raw"] + (["detrended"] if detrend else []) + (["aero"] if has_aero else [])
    col = {"raw": "p_raw", "detrended": "p_detrended", "aero": "p_aero"}
    for kk in ks:
        for name in ("marginal", "conditional"):
            tests.append(f"{name} k={kk}")
            col[f"{name} k={kk}"] = f"p_{name}_k{kk}"
    summ_rows, index = [], []
    for t in tests:
        comb = {a: combine(per.loc[per.axis == a, col[t]]) for a in axes}
        for mth in METHODS:
            index.append((t, METHOD_NAMES[mth]))
            summ_rows.append({a: comb[a][mth] for a in axes})
    return pd.DataFrame(summ_rows, index=pd.MultiIndex.from_tuples(index, names=["test", "method"]))


def _check_args(logs, segments, axes, alpha, min_flights, verdict_method) -> None:
    if not isinstance(segments, (int, np.integer)) or segments < 1:
        raise UserError(f"segments must be a positive integer; got {segments!r}")
    bad = [a for a in axes if a not in AXES]
    if bad or not axes:
        raise UserError(f"axes must be a non-empty subset of x, y, z; got {list(axes)}")
    if not 0 < alpha < 1:
        raise UserError(f"alpha must be in (0, 1); got {alpha}")
    if verdict_method not in METHODS:
        raise UserError(f"verdict_method must be one of {', '.join(METHODS)}; got {verdict_method!r}")
    if len(logs) < min_flights:
        raise UserError(f"need >= {min_flights} repeated flights of the same path; got {len(logs)}")
    for i, log in enumerate(logs):
        for name in ("H", "ref_p"):
            if not log.has(name):
                raise UserError(f"flight {i} ({log.meta.get('name', 'unnamed')}): missing columns "
                                f"{name}_x/{name}_y/{name}_z")
    trajs = [log.meta.get("trajectory") for log in logs]
    named = [(i, t) for i, t in enumerate(trajs) if t is not None]
    if named and any(t != named[0][1] for _, t in named):
        i, t = next((i, t) for i, t in named if t != named[0][1])
        raise UserError(f"logs mix paths: meta trajectory {named[0][1]!r} (flight {named[0][0]}) vs {t!r} "
                        f"(flight {i}); analyse repeated flights of one path only")


def _conditional_verdict(per, summary, axes, alpha, method, ks, dt) -> dict:
    """Per k and axis: combined marginal and conditional p, rejections, segments rejecting."""
    M = METHOD_NAMES[method]
    out: dict[str, Any] = {"method": M, "k": list(ks), "dt_s": dt, "by_k": {}}
    rejects: dict[str, list[int]] = {a: [] for a in axes}
    for kk in ks:
        row = {}
        for a in axes:
            d = per[per.axis == a]
            pm = float(summary.loc[(f"marginal k={kk}", M), a])
            pc = float(summary.loc[(f"conditional k={kk}", M), a])
            row[a] = {"p_marginal": pm, "p_conditional": pc, "rejects_marginal": bool(pm < alpha),
                      "rejects_conditional": bool(pc < alpha),
                      "n_reject_marginal": int((d[f"p_marginal_k{kk}"] < alpha).sum()),
                      "n_reject_conditional": int((d[f"p_conditional_k{kk}"] < alpha).sum()),
                      "n_segments": int(d[f"p_conditional_k{kk}"].notna().sum())}
            if pc < alpha:
                rejects[a].append(kk)
        out["by_k"][str(kk)] = row
    out["rejects_at_k"] = rejects
    parts = [f"H_{a}: k = {', '.join(map(str, r))}" if r else f"H_{a}: none" for a, r in rejects.items()]
    out["sentence"] = (f"Conditional dip test ({M}, alpha = {alpha}) on H_(t+k) after a cross-fitted ridge map of "
                       f"(zeta_t, u_(t-1)) rejects unimodality at " + "; ".join(parts) + ".")
    return out


def _verdict(per, summary, axes, alpha, detrend, bic_fraction, method, aero_src) -> dict:
    test = "detrended" if detrend else "raw"
    out: dict[str, Any] = {"axes": {}, "test": test, "method": METHOD_NAMES[method]}
    supported_axes = []
    for a in axes:
        d = per[per.axis == a]
        p = float(summary.loc[(test, METHOD_NAMES[method]), a])
        frac = float((d.bic_k == 2).mean())
        sup = bool(p < alpha and frac >= bic_fraction)
        n_raw = int((d.p_raw < alpha).sum())
        n_det = int((d.p_detrended < alpha).sum())
        n_cav = int(d.trend_caveat.sum())
        med_pow = float(np.nanmedian(d.power_sep_sigma)) if d.power_sep_sigma.notna().any() else float("nan")
        seps = d.loc[d.bic_k == 2, "bic_sep_sigma"]
        why = (f"combined {test} p ({METHOD_NAMES[method]}) = {_fmt_p(p)} {'<' if p < alpha else '>='} {alpha}, "
               f"{frac:.0%} of {len(d)} segments prefer two Gaussian components by BIC "
               f"({'>=' if frac >= bic_fraction else '<'} {bic_fraction:.0%} needed)")
        extra = []
        if n_cav:
            extra.append(f"{n_cav} segment(s) reject only before detrending (a trend along the path, not modes)")
        if np.isfinite(med_pow):
            extra.append(f"at these sample sizes the dip test detects two equal modes only when they are "
                         f"≥ {med_pow:.1f} sigma apart")
        if len(seps):
            extra.append(f"median separation of the 2-component fits {float(seps.median()):.1f} sigma")
        sentence = (f"H_{a}: multimodality {'SUPPORTED' if sup else 'NOT supported'}: {why}"
                    + ("; " + "; ".join(extra) if extra else "") + ".")
        out["axes"][a] = {"supported": sup, "p_combined": p, "frac_bic2": frac, "n_reject_raw": n_raw,
                              "n_reject_detrended": n_det, "n_trend_caveat": n_cav, "median_power_sep_sigma": med_pow,
                              "sentence": sentence}
        if sup:
            supported_axes.append(a)
    if supported_axes:
        overall = (f"Multimodality is supported on axis {', '.join(supported_axes)}"
                   + (f" and not on {', '.join(a for a in axes if a not in supported_axes)}"
                      if len(supported_axes) < len(axes) else "") + ".")
    else:
        overall = "Multimodality is not supported on any axis tested."
    overall += (" Caveat: samples within a flight are autocorrelated and neighbouring segments are not"
                " independent, so the combined p-values are optimistic.")
    if aero_src:
        out["aero_source"] = aero_src
    out["overall"] = overall
    out["supported_axes"] = supported_axes
    return out
