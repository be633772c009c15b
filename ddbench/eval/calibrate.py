"""Calibrate a task's aerodynamics on real force statistics (``ddbench calibrate``; issue 37).

The statistic is the force the thrust command leaves unexplained, in the world frame (N):

    F_t = m̄ g ẑ − H_t = m̄ (â_{t+1} + g ẑ) − u_t,      u_t = R_t [0, 0, T_cmd,t]                  (1)

(:func:`ddbench.data.residual.unexplained_force`, the same as ``check sim-to-real``'s) with m̄ the vehicle's
mass (the calibration flights carry no payload), â the measured acceleration (the flight's IMU-based
estimate, so it carries the sensors' noise as a real log's does) of the period u drives and u the
commanded thrust vector at the measured attitude — what a real log's aerodynamic-force column is
(m a − m g minus the thrust a thrust model gives for the motor commands). It is computed over t >= t_0 + warm-up on flights of the task's
baseline method (``method``, PID) along its figure-8, and summarised per flight as mean F_x, std
F_x and std F_z, averaged over trials (x is the stream's axis); for the modulated fan, as the peak of
F_x's amplitude spectrum A(f) = (2/N) |sum_k (F_x,k − mean) e^(−2πi f t_k)| over 0.05–2 Hz, its
frequency and amplitude.

Fitted (and only these; everything else is the vehicle file's):

* the vehicle's rotor drag λ (linear in airspeed), isotropic quadratic body drag c and still-air force
  offset f_0,x (:class:`ddbench.sim.aero.BodyForce`; its linear term c_1 stays the vehicle file's: the
  rotor drag is the drag linear in airspeed) — by minimising the largest relative error of mean F_x
  over the wind speeds (the criterion is "every statistic within tolerance"): Gauss-Newton steps
  on a finite-difference Jacobian J, each the linear minimax problem min_δ max_i |r_i + (J δ)_i| in a
  trust box, solved as a linear programme (``scipy.optimize.linprog``), halved until max |r| falls;
* per wind speed, the tunnel's turbulence intensity I, isotropic (I_u = I_v = I_w, :class:`ddbench.sim.wind._TunnelSpec`),
  by a secant step on std F_x² ≈ s_0² + k² I², capped at :data:`MAX_INTENSITY` (a statistic that needs
  more is reported missed, not forced);
* the airframe's vertical accelerometer vibration σ_z (``Vehicle.accel_vibration``, m/s²; one value for
  the vehicle, as it does not depend on the wind): from std F_z² ≈ s_turb² + c² σ_z² (a secant step per
  wind), each wind allows an interval of σ_z that puts its std F_z inside its target range, and σ_z is the
  middle between the largest lower end and the smallest upper end (of the intersection, when it exists);
* the modulated fan's modulation depth m, by a secant step on the peak amplitude; its frequency is
  the fan's setting (``modulation_hz``), which the spectrum's peak must then show.

Mean and turbulence interact (the quadratic drag's mean grows with the turbulence), so the two fits
alternate for ``rounds`` rounds. Every flight uses fixed seeds (common random numbers: the objective
is deterministic); the result is then verified on fresh seeds, and each verified statistic must land
within ``tolerance`` (relative) of its figure — of the number, or of the range where the source gives
one (each row also says whether it is inside the range itself).
Nothing here reads a controller ranking or a tracking error.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from pydantic import Field, PositiveFloat
from scipy.optimize import linprog

from ddbench import registry
from ddbench.config import StrictModel, read_toml, validate
from ddbench.data.residual import unexplained_force
from ddbench.errors import ConfigError
from ddbench.eval.closed_loop import FlightSpec, fly
from ddbench.eval.executors import _init_worker
from ddbench.eval.matrix import build_controller
from ddbench.eval.task import load_task
from ddbench.io import save_figure, write_json
from ddbench.provenance import provenance

Target = float | tuple[float, float]
#: the fitted vehicle fields, in the parameter vector's order
VEHICLE_PARAMS = ("rotor_drag", "body_drag", "force_offset_x")


class WindTarget(StrictModel):
    """Statistics of flights at one steady stream; a range [lo, hi] where the source gives one."""

    wind: str = Field(description="the task's defined tunnel wind flown (its intensity is fitted)")
    mean_fx: Target | None = None
    std_fx: Target | None = None
    std_fz: Target | None = None


class ModulatedTarget(StrictModel):
    wind: str = Field(description="the task's defined modulated tunnel wind (its modulation is fitted)")
    peak_hz: PositiveFloat
    amplitude_fx: PositiveFloat


class Start(StrictModel):
    """Where the fit starts (so that its result does not depend on the values pasted from the last one)."""

    rotor_drag: PositiveFloat
    body_drag: float = Field(0.0, ge=0)
    force_offset_x: float = 0.0
    intensity: float = Field(0.05, ge=0, le=1)
    vibration: float = Field(0.5, gt=0, description="vertical accelerometer vibration, m/s^2")
    modulation: float = Field(0.2, gt=0, lt=1)


class ForceTargets(StrictModel):
    """A force-statistics file (``tasks/calibration/*.toml``)."""

    source: str = Field(description="where the figures come from")
    task: str = Field(description="the task whose vehicle, path, rate, warm-up and winds are calibrated")
    trajectory: str
    method: str = Field(description="the task's method that flies the calibration flights (the baseline)")
    tolerance: float = Field(0.15, gt=0, lt=1)
    seeds: list[int] = Field(default_factory=lambda: [0, 1], min_length=1)
    verify_seeds: list[int] = Field(default_factory=lambda: [100, 101, 102], min_length=1)
    rounds: int = Field(2, ge=1, le=5)
    start: Start
    steady: list[WindTarget] = Field(min_length=1)
    modulated: ModulatedTarget | None = None


def target_value(t: Target) -> float:
    """What the fit aims at: the number, or a range's midpoint."""
    return float(np.mean(t)) if isinstance(t, tuple) else float(t)


def target_met(value: float, t: Target, tol: float) -> bool:
    """Within ``tol`` (relative) of the figure: of the number, or of the range [lo, hi] (so inside
    [lo − tol |lo|, hi + tol |hi|]); :func:`inside_range` says whether a value is inside the range itself."""
    if isinstance(t, tuple):
        lo, hi = min(t), max(t)
        return lo - tol * abs(lo) <= value <= hi + tol * abs(hi)
    return abs(value - t) <= tol * abs(t)


def inside_range(value: float, t: Target) -> bool | None:
    """For a range target: whether ``value`` lies in it (None for a number)."""
    return min(t) <= value <= max(t) if isinstance(t, tuple) else None


def load_targets(path: str | Path) -> ForceTargets:
    return validate(ForceTargets, read_toml(Path(path)), str(path))


# ---- one flight's statistics --------------------------------------------------------------------
def spectral_peak(t: np.ndarray, x: np.ndarray, f_lo: float = 0.05, f_hi: float = 2.0) -> tuple[float, float]:
    """(frequency Hz, amplitude) of the largest A(f) = (2/N)|sum (x − x̄) e^(−2πi f t)| on a 1 mHz grid."""
    x = x - x.mean()
    f = np.arange(f_lo, f_hi, 0.001)
    A = 2.0 / len(x) * np.abs(np.exp(-2j * np.pi * np.outer(f, t - t[0])) @ x)
    k = int(np.argmax(A))
    return float(f[k]), float(A[k])


def flight_stats(logs, warmup_s: float) -> dict[str, float]:
    """Mean over trials of each per-flight statistic of F (t >= t_0 + warm-up)."""
    rows = []
    for log in logs:
        keep = log.t >= log.t[0] + warmup_s
        if keep.sum() < 10:                  # crashed during the warm-up: nothing to score
            keep = np.ones(len(log), bool)
        F, t = unexplained_force(log)[keep], log.t[keep]                     # eq. (1)
        peak_hz, amp = spectral_peak(t, F[:, 0])
        z = log.vec("true_p") if log.has("true_p") else log.vec("p")
        tilt = np.degrees(np.arccos(np.clip(log.vec("u")[:, 2] / np.linalg.norm(log.vec("u"), axis=1), -1, 1)))
        rows.append({"mean_fx": F[:, 0].mean(), "mean_fy": F[:, 1].mean(), "mean_fz": F[:, 2].mean(),
                     "std_fx": F[:, 0].std(), "std_fy": F[:, 1].std(), "std_fz": F[:, 2].std(),
                     "peak_hz": peak_hz, "amplitude_fx": amp, "max_tilt_deg": float(tilt[keep].max()),
                     "crashed": float(bool(log.meta.get("crashed"))), "min_z": float(z[:, 2].min())})
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


# ---- flying a candidate ------------------------------------------------------------------------
class Setup:
    """What the flights need from the task: its vehicle file, path, winds, rate, warm-up, method."""

    def __init__(self, targets: ForceTargets):
        self.targets = targets
        cfg = load_task(targets.task)
        self.cfg = cfg
        if targets.trajectory not in cfg.define.trajectory:
            raise ConfigError(f"trajectory: '{targets.trajectory}' is not defined in task '{targets.task}' "
                              f"(defined: {', '.join(cfg.define.trajectory) or 'none'})")
        if targets.method not in cfg.methods:
            raise ConfigError(f"method: '{targets.method}' is not a method of task '{targets.task}'")
        names = [w.wind for w in targets.steady] + ([targets.modulated.wind] if targets.modulated else [])
        for n in names:
            spec = cfg.define.wind.get(n)
            if spec is None or spec.get("type") != "tunnel":
                raise ConfigError(f"wind: '{n}' is not a tunnel wind defined in task '{targets.task}'")
        vehicles = {b.vehicle for b in cfg.matrix if b.vehicle}
        if len(vehicles) != 1:
            raise ConfigError(f"task '{targets.task}': expected one vehicle in its matrix, found {sorted(vehicles)}")
        self.vehicle = vehicles.pop()
        self.winds = {n: dict(cfg.define.wind[n]) for n in names}

    def flight(self, vehicle_file: str, wind: dict[str, Any], seeds: list[int]) -> dict[str, float]:
        ms = self.cfg.methods[self.targets.method]
        spec = FlightSpec(trajectory=self.targets.trajectory, vehicle=vehicle_file, wind="calibration",
                          trajectory_spec=self.cfg.define.trajectory[self.targets.trajectory], wind_spec=wind,
                          rate_hz=self.cfg.rate_hz, warmup_s=self.cfg.warmup_s, hold=0.0)
        res = fly(spec, build_controller(ms.controller, ms.gains, ms.params), None, seeds)
        return flight_stats(res.logs, self.cfg.warmup_s)


def vehicle_overrides(theta: np.ndarray, vibration: float) -> dict[str, Any]:
    """The vehicle fields of the parameter vector (rotor drag, body drag, offset) and vertical vibration."""
    lam, c2, f0 = (float(v) for v in theta)
    return {"rotor_drag": lam, "body_drag": [c2] * 3, "accel_vibration": [0.0, 0.0, float(vibration)],
            "force_offset": [f0, 0.0, 0.0]}


def _toml_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(float(v))


def write_vehicle(base: str, overrides: dict[str, Any], folder: Path) -> str:
    """A vehicle file that extends ``base`` with ``overrides`` (flat keys); returns its path."""

    base_path = registry.toml_path(base, registry.vehicles)
    text = f"extends = {_toml_value(str(base_path))}\n" + "".join(f"{k} = {_toml_value(v)}\n"
                                                                   for k, v in overrides.items())
    fd, path = tempfile.mkstemp(suffix=".toml", dir=folder)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def _fly_job(args):
    targets, vehicle_file, wind, seeds = args
    return Setup(targets).flight(vehicle_file, wind, seeds)


class Flights:
    """Flies batches of (vehicle overrides, wind table) pairs, in ``workers`` processes."""

    def __init__(self, setup: Setup, folder: Path, workers: int = 1, log=print):
        self.setup, self.folder, self.workers, self.log = setup, folder, workers, log
        self.n = 0
        self.pool = None
        if workers > 1:                 # spawned, one thread each, dying with this process (as the matrix's)
            self.pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                            initargs=(1, os.getpid()))

    def run(self, jobs: list[tuple[dict[str, Any], dict[str, Any]]], seeds: list[int]) -> list[dict[str, float]]:
        args = [(self.setup.targets, write_vehicle(self.setup.vehicle, v, self.folder), w, seeds) for v, w in jobs]
        self.n += len(jobs)
        if self.pool is None:
            return [_fly_job(a) for a in args]
        return list(self.pool.map(_fly_job, args))

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()


# ---- the fit -----------------------------------------------------------------------------------
#: the largest turbulence intensity the fit may give (sigma / U): a fan array's stream is a few to ~15 %
#: turbulent; beyond 25 % it would no longer be a stream, so a statistic that needs more is reported missed
MAX_INTENSITY = 0.25
BOUNDS = {"rotor_drag": (0.0, 2e-3), "body_drag": (0.0, 0.5),
          "force_offset_x": (-5.0, 5.0)}


def tunnel(base: dict[str, Any], intensity: float | None = None,
           modulation: float | None = None) -> dict[str, Any]:
    """A tunnel wind table with isotropic turbulence intensity I (I_u = I_v = I_w) and modulation m."""
    out = dict(base)
    if intensity is not None:
        out["intensity"] = [max(0.0, float(intensity))] * 3
    if modulation is not None:
        out["modulation"] = float(modulation)
    return out


def calibrate(targets: ForceTargets, folder: Path, *, workers: int = 1, log=print) -> dict[str, Any]:
    """Fit (module docstring) and verify; returns the calibration record (calibration.json)."""
    setup = Setup(targets)
    fl = Flights(setup, folder, workers, log)
    st = targets.start
    theta = np.array([st.rotor_drag, st.body_drag, st.force_offset_x], float)
    inten = {w.wind: st.intensity if w.std_fx is not None else 0.0 for w in targets.steady}
    vib = st.vibration
    history: list[dict[str, Any]] = []
    for rnd in range(targets.rounds):
        inten, vib = _fit_turbulence(fl, setup, targets, theta, inten, vib, rnd, history, log)
        theta = _fit_mean(fl, setup, targets, theta, inten, vib, rnd, history, log)
    modulation = _fit_modulation(fl, setup, targets, theta, inten, vib, history, log)

    # verification on fresh seeds
    jobs = [(vehicle_overrides(theta, vib), w) for w in _steady_winds(setup, targets.steady, inten)]
    if modulation is not None:
        jobs.append((vehicle_overrides(theta, vib), tunnel(setup.winds[modulation["wind"]],
                                                          modulation["intensity"], modulation["modulation"])))
    verified = fl.run(jobs, targets.verify_seeds)
    fl.close()
    record = calibration_record(targets, setup, theta, vib, inten, modulation, verified)
    record["fit"] = {"flights": fl.n, "history": history}
    return record


def _steady_winds(setup: Setup, steady: list[WindTarget], intens: dict[str, float]) -> list[dict[str, Any]]:
    """The tunnel table of each steady wind with its turbulence intensity ``intens[wind]`` (sigma / U)."""
    return [tunnel(setup.winds[w.wind], intens[w.wind]) for w in steady]


def _fly_steady(fl: Flights, setup: Setup, targets: ForceTargets, theta: np.ndarray, intens: dict[str, float],
                vib: float) -> list[dict[str, float]]:
    """The statistics of the steady winds flown with parameters ``theta`` and vibration ``vib`` (m/s²)."""
    return fl.run([(vehicle_overrides(theta, vib), w) for w in _steady_winds(setup, targets.steady, intens)],
                  targets.seeds)


def _mean_residuals(stats: list[dict[str, float]], steady: list[WindTarget]) -> np.ndarray:
    """Relative errors of mean F_x against the steady winds' targets (those that give one)."""
    return np.array([(s["mean_fx"] - target_value(w.mean_fx)) / max(abs(target_value(w.mean_fx)), 1.0)
                     for s, w in zip(stats, steady) if w.mean_fx is not None])


def _fit_turbulence(fl: Flights, setup: Setup, targets: ForceTargets, theta: np.ndarray,
                    inten: dict[str, float], vib: float, rnd: int, history: list,
                    log) -> tuple[dict[str, float], float]:
    """One round's secant steps on each wind's intensity I (std F_x) and the vibration (m/s², std F_z)."""
    # turbulence I per wind on std F_x and the vibration on std F_z, each a secant step on
    # std^2 = s_0^2 + k^2 x^2 (s_0: the statistic without it), then one check
    steady = targets.steady
    zero = _fly_steady(fl, setup, targets, theta, {w.wind: 0.0 for w in steady}, 0.0)
    for it in range(2):
        quiet = _fly_steady(fl, setup, targets, theta, inten, 0.0)              # the turbulence alone
        cur = _fly_steady(fl, setup, targets, theta, inten, vib)
        new = {}
        for w, s0, s1 in zip(steady, zero, quiet):
            I = inten[w.wind]
            if w.std_fx is None or I <= 0:
                new[w.wind] = I
                continue
            k2 = max(s1["std_fx"] ** 2 - s0["std_fx"] ** 2, 1e-9) / I ** 2
            new[w.wind] = min(MAX_INTENSITY, math.sqrt(max(target_value(w.std_fx) ** 2 - s0["std_fx"] ** 2, 0)
                                                       / k2))
        lo_hi = []                     # per wind: the vibrations that put its std F_z inside its target
        for w, s1, s2 in zip(steady, quiet, cur):
            if w.std_fz is not None and vib > 0:
                c2 = max(s2["std_fz"] ** 2 - s1["std_fz"] ** 2, 1e-9) / vib ** 2
                ends = w.std_fz if isinstance(w.std_fz, tuple) else (w.std_fz, w.std_fz)
                lo_hi.append([math.sqrt(max(x ** 2 - s1["std_fz"] ** 2, 0.0) / c2) for x in sorted(ends)])
        inten = new
        if lo_hi:                      # one airframe, one value: the middle of what every wind allows
            vib = 0.5 * (max(v[0] for v in lo_hi) + min(v[1] for v in lo_hi))
        history.append({"round": rnd, "step": f"turbulence {it}", "intensity": dict(inten), "vibration": vib,
                        "std": [(s["std_fx"], s["std_fz"]) for s in cur]})
        log(f"round {rnd} turbulence {it}: vibration {vib:.3f} m/s^2, "
            + ", ".join(f"{k} I {v:.3f}" for k, v in inten.items()))
    return inten, vib


def _fit_mean(fl: Flights, setup: Setup, targets: ForceTargets, theta: np.ndarray, inten: dict[str, float],
              vib: float, rnd: int, history: list, log) -> np.ndarray:
    """One round's minimax Gauss-Newton steps on the relative errors of mean F_x: the new parameter vector."""
    steady = targets.steady
    lo = np.array([BOUNDS[k][0] for k in VEHICLE_PARAMS])
    hi = np.array([BOUNDS[k][1] for k in VEHICLE_PARAMS])
    scale = np.array([targets.start.rotor_drag, 0.02, 0.5])
    for it in range(3):
        base = _fly_steady(fl, setup, targets, theta, inten, vib)
        r = _mean_residuals(base, steady)
        J = np.empty((len(r), len(theta)))
        probes = []
        for j in range(len(theta)):
            h = np.zeros_like(theta)
            h[j] = 0.2 * max(abs(theta[j]), scale[j])
            if theta[j] + h[j] > hi[j]:
                h[j] = -h[j]
            probes.append(h)
        flat = fl.run([(vehicle_overrides(theta + h, vib), w) for h in probes
                       for w in _steady_winds(setup, steady, inten)], targets.seeds)
        for j, h in enumerate(probes):
            J[:, j] = (_mean_residuals(flat[j * len(steady):(j + 1) * len(steady)], steady) - r) / h[j]
        # a trust region of one scale unit per parameter, then halve the step until the cost falls
        box_lo = np.maximum((lo - theta) / scale, -1.0)
        box_hi = np.minimum((hi - theta) / scale, 1.0)
        step = minimax_step(J * scale, r, box_lo, box_hi) * scale
        for _ in range(4):
            trial = _fly_steady(fl, setup, targets, np.clip(theta + step, lo, hi), inten, vib)
            if (not any(s["crashed"] for s in trial)
                    and np.abs(_mean_residuals(trial, steady)).max() < np.abs(r).max()):
                break
            step = step / 2
        else:
            step = np.zeros_like(step)
        history.append({"round": rnd, "step": f"mean {it}", "theta": theta.tolist(),
                        "mean_fx": [s["mean_fx"] for s in base], "residuals": r.tolist()})
        theta = np.clip(theta + step, lo, hi)
        log(f"round {rnd} mean {it}: max |rel err| {np.abs(r).max():.3f} -> theta "
            + ", ".join(f"{k} {v:.4g}" for k, v in zip(VEHICLE_PARAMS, theta)))
    return theta


def _fit_modulation(fl: Flights, setup: Setup, targets: ForceTargets, theta: np.ndarray,
                    inten: dict[str, float], vib: float, history: list, log) -> dict[str, Any] | None:
    """The modulated fan's depth m by secant steps on the peak amplitude (N): its wind, I and m, or None."""
    if targets.modulated is None:
        return None
    mt = targets.modulated
    m_base = setup.winds[mt.wind]
    ref = next((inten[w.wind] for w in targets.steady if setup.winds[w.wind]["speed"] == m_base["speed"]),
               None)
    m_int = ref if ref is not None else float(m_base.get("intensity", [0.0])[0])
    m = targets.start.modulation
    for it in range(2):
        (s,) = fl.run([(vehicle_overrides(theta, vib), tunnel(m_base, m_int, m))], targets.seeds)
        history.append({"step": f"modulation {it}", "modulation": m, "amplitude_fx": s["amplitude_fx"],
                        "peak_hz": s["peak_hz"]})
        m = min(0.9, m * mt.amplitude_fx / max(s["amplitude_fx"], 1e-6))
        log(f"modulation {it}: amplitude {s['amplitude_fx']:.3f} N at {s['peak_hz']:.3f} Hz -> m {m:.4f}")
    return {"wind": mt.wind, "intensity": m_int, "modulation": m}


def minimax_step(J: np.ndarray, r: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin_x max_i |r_i + (J x)_i| subject to lo <= x <= hi: the linear programme
    min t s.t. -t <= r + J x <= t, over (x, t)."""

    n = J.shape[1]
    c = np.r_[np.zeros(n), 1.0]
    A = np.block([[J, -np.ones((len(r), 1))], [-J, -np.ones((len(r), 1))]])
    b = np.r_[-r, r]
    res = linprog(c, A_ub=A, b_ub=b, bounds=[*zip(lo, hi), (0, None)], method="highs")
    return res.x[:n] if res.success else np.zeros(n)


def calibrated_winds(setup: Setup, intensity: dict[str, float],
                     modulation: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """Each calibrated wind's full table (what the task's ``[define.wind.*]`` must hold)."""
    out = {n: tunnel(setup.winds[n], intensity[n]) for n in intensity}
    if modulation is not None:
        out[modulation["wind"]] = tunnel(setup.winds[modulation["wind"]], modulation["intensity"],
                                         modulation["modulation"])
    return out


def check_targets(targets: ForceTargets, verified: list[dict[str, float]]) -> list[dict[str, Any]]:
    """One row per target: its value, the simulated one, relative error, met."""
    rows = []
    items = [(w.wind, w, s) for w, s in zip(targets.steady, verified)]
    for name, w, s in items:
        for key in ("mean_fx", "std_fx", "std_fz"):
            tg = getattr(w, key)
            if tg is not None:
                tv = target_value(tg)
                rows.append({"wind": name, "statistic": key, "target": list(tg) if isinstance(tg, tuple) else tg,
                             "simulated": s[key], "relative_error": (s[key] - tv) / abs(tv),
                             "met": target_met(s[key], tg, targets.tolerance),
                             "inside_range": inside_range(s[key], tg)})
    if targets.modulated is not None:
        mt, s = targets.modulated, verified[len(targets.steady)]
        for key in ("peak_hz", "amplitude_fx"):
            tv = getattr(mt, key)
            rows.append({"wind": mt.wind, "statistic": key, "target": tv, "simulated": s[key],
                         "relative_error": (s[key] - tv) / tv, "met": target_met(s[key], tv, targets.tolerance)})
    return rows


def calibration_record(targets, setup, theta, vib, inten, modulation, verified) -> dict[str, Any]:
    rows = check_targets(targets, verified)
    return {"source": targets.source, "task": targets.task, "vehicle": setup.vehicle,
            "vehicle_fields": vehicle_overrides(theta, vib), "winds": calibrated_winds(setup, inten, modulation),
            "targets": targets.model_dump(mode="json"), "verify_seeds": targets.verify_seeds,
            "verified": {n: s for n, s in zip([w.wind for w in targets.steady]
                                               + ([modulation["wind"]] if modulation else []), verified)},
            "checks": rows, "all_met": all(r["met"] for r in rows)}


def verify(targets: ForceTargets, record: dict[str, Any], folder: Path, workers: int = 1
           ) -> dict[str, dict[str, float]]:
    """Fly a stored calibration's vehicle fields and winds on its verify seeds: statistics per wind."""
    setup = Setup(targets)
    fl = Flights(setup, folder, workers)
    names = list(record["verified"])
    out = fl.run([(record["vehicle_fields"], record["winds"][n]) for n in names], record["verify_seeds"])
    fl.close()
    return dict(zip(names, out))


def write_outputs(record: dict[str, Any], out: Path) -> dict[str, Path]:
    """calibration.json (with provenance) and calibration.png: simulated vs target per statistic."""

    out.mkdir(parents=True, exist_ok=True)
    files = {"json": write_json(out / "calibration.json", {**record, "provenance": provenance(record["targets"], 0)})}
    rows = record["checks"]
    fig = Figure(figsize=(12, 3.6))
    axes = fig.subplots(1, 3)
    groups = [("mean_fx", "mean F_x (N)"), ("std", "std F_x, F_z (N)"), ("mod", "modulated fan")]
    for ax, (key, title) in zip(axes, groups):
        sel = [r for r in rows if (r["statistic"] == key if key == "mean_fx" else
                                   r["statistic"] in ("std_fx", "std_fz") if key == "std" else
                                   r["statistic"] in ("peak_hz", "amplitude_fx"))]
        for i, r in enumerate(sel):
            t = r["target"]
            tol = record["targets"]["tolerance"]
            lo, hi = (min(t), max(t)) if isinstance(t, list) else (t, t)
            lo, hi = lo - tol * abs(lo), hi + tol * abs(hi)
            ax.add_patch(Rectangle((i - 0.35, lo), 0.7, hi - lo, color="0.85", zorder=0))
            if isinstance(t, list):
                ax.add_patch(Rectangle((i - 0.35, min(t)), 0.7, max(t) - min(t), color="0.7", zorder=0))
            ax.plot([i - 0.35, i + 0.35], [target_value(tuple(t) if isinstance(t, list) else t)] * 2, "k-", lw=1)
            ax.plot(i, r["simulated"], "o", color="C0" if r["met"] else "C3")
        ax.set_xticks(range(len(sel)), [f"{r['wind']}\n{r['statistic']}" for r in sel], fontsize=7)
        ax.set_title(title, fontsize=9)
    fig.suptitle("simulated (dots; red: missed) vs real figure (line; dark grey: the source's range; light grey: "
                 "within the tolerance)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "calibration.png", dpi=120)
    files["png"] = out / "calibration.png"
    return files
