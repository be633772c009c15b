"""Thrust-model identification from flight data (``ddbench data identify``), and its use on import
(``ddbench data import --thrust-model FILE``).

Measured thrust. Newton along the body z axis b₃ = R·ẑ (FLU up), with m the vehicle mass (kg), p̈
the world acceleration (m/s², gravity not included) and g = 9.81 m/s²:

    m·p̈ = T·b₃ − m·g·ẑ + f_ext     =>     T_meas = m · b₃ · (p̈ + g·ẑ)   (N)

i.e. the specific force along body z times the mass; the external force's component along b₃ (rotor
drag, ground effect, wind) is neglected, so fly in still air, away from the ground. Ground contact
breaks the model (the ground, not the rotors, carries the weight: T_meas = m g whatever the motors
do): ULog imports keep the airborne runs of PX4's land detector, which still include about a second
of spin-up and spin-down on the ground; ``min_height`` (drop rows less than that many metres above
the flight's lowest point) and ``trim_s`` (drop that many seconds at each end) remove them. On the
PX4 SITL log the fit goes from R² 0.28 (every airborne row) to 0.99 with ``min_height = 0.5``.

Model, per motor i with command σ_i (the motor commands as the import stores them: ``motor_0…``,
e.g. PWM / pwm_max for a Crazyflie mapping, ``actuator_motors.control[i]`` in 0…1 for a PX4 ULog):

* ``poly`` (degree n):  T = Σ_i f(σ_i),  f(σ) = c_n σⁿ + … + c_1 σ + c_0   (N per motor);
* ``kf``:               T = k_f Σ_i σ_i²  (σ = rotor speed ω in rad/s gives the classic T = k_f ω²;
  stored as the degree-2 polynomial (k_f, 0, 0)).

Both are linear in the coefficients: the design matrix has the columns Σ_i σ_iᵏ (k = n … 1) and the
number of motors (for c_0); the coefficients are the least-squares solution ``scipy.linalg.lstsq``
over every airborne sample with some motor running. Fit error over the same samples:

    RMSE = sqrt(mean_t (T_meas − T̂)²)  (N),     R² = 1 − Σ (T_meas − T̂)² / Σ (T_meas − mean T_meas)²

and, for comparison, the same figures for the thrust the import already used (b₃ · u, from the
mapping's ``[thrust]`` or the ULog hover estimate). The model is written as JSON (:meth:`ThrustModel.save`);
``data import --thrust-model FILE`` then computes T = Σ_i f(σ_i) from the log's motor commands in
place of the mapping's (or ULog's) thrust conversion and records the file and its fit error.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.linalg import lstsq
from scipy.spatial.transform import Rotation

from ddbench import GRAVITY
from ddbench.data.features import motor_columns
from ddbench.errors import DataError, UserError
from ddbench.io import write_json

FORMS = {"poly": "T = sum_i f(s_i), f a polynomial of degree --degree in the motor command s (N per motor)",
         "kf": "T = k_f * sum_i s_i^2 (s = rotor speed or normalised command)"}
MAX_DEGREE = 5
KIND = "ddbench-thrust-model"


@dataclass
class ThrustModel:
    """T = Σ_i f(σ_i), f(σ) = Σ_k coeffs[k] σ^(n−k) (highest power first; N per motor)."""

    form: str
    coeffs: list[float]
    motors: int
    fit: dict[str, Any] = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)
    mass: float | None = None

    @property
    def degree(self) -> int:
        return len(self.coeffs) - 1

    def thrust(self, cmds: np.ndarray, source: str = "thrust model") -> np.ndarray:
        """Collective thrust T (N) of (N, motors) commands."""
        cmds = np.asarray(cmds, dtype=float)
        if cmds.ndim != 2 or cmds.shape[1] != self.motors:
            raise DataError(f"{source}: the thrust model is for {self.motors} motors; the log has "
                            f"{cmds.shape[1] if cmds.ndim == 2 else '?'} motor commands")
        return np.polyval(np.asarray(self.coeffs, dtype=float), cmds).sum(axis=1)

    def equation(self) -> str:
        n = self.degree
        terms = []
        for k, c in enumerate(self.coeffs):
            p = n - k
            if self.form == "kf" and p != 2:
                continue
            terms.append(f"{c:+.6g}" + ("" if p == 0 else " s" if p == 1 else f" s^{p}"))
        return f"T = sum over {self.motors} motors of f(s), f(s) = " + " ".join(terms).lstrip("+") + " N"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": KIND, **asdict(self), "degree": self.degree,
                "coeffs_order": "highest power first, N per motor", "input": "motor commands as imported (motor_i)"}

    def save(self, path: str | Path) -> Path:
        return write_json(Path(path), self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> ThrustModel:
        """Read a file written by :meth:`save`; a one-line DataError naming the file and key otherwise."""
        path = Path(path)
        if not path.is_file():
            raise UserError(f"--thrust-model {path}: no such file (write one with `ddbench data identify ... --out FILE`)")
        try:
            d = json.loads(path.read_text())
        except (OSError, ValueError, UnicodeDecodeError) as err:
            raise DataError(f"{path}: not a JSON thrust model ({type(err).__name__})") from None
        if not isinstance(d, dict) or d.get("kind") != KIND:
            raise DataError(f"{path}: not a thrust model (expected \"kind\": \"{KIND}\", written by `ddbench data identify`)")
        coeffs, motors, form = d.get("coeffs"), d.get("motors"), d.get("form")
        if form not in FORMS:
            raise DataError(f"{path}: form must be one of {', '.join(FORMS)} (got {form!r})")
        if not (isinstance(coeffs, list) and coeffs and all(isinstance(c, (int, float)) and np.isfinite(c)
                                                            for c in coeffs)):
            raise DataError(f"{path}: coeffs must be a non-empty list of finite numbers (highest power first)")
        if not (isinstance(motors, int) and motors >= 1):
            raise DataError(f"{path}: motors must be a whole number >= 1 (got {motors!r})")
        return cls(form=form, coeffs=[float(c) for c in coeffs], motors=motors, fit=dict(d.get("fit") or {}),
                   sources=list(d.get("sources") or []), mass=d.get("mass"))


def measured_thrust(log, mass: float) -> np.ndarray:
    """T_meas = m · b₃ · (p̈ + g ẑ) (N) for every row of a FlightLog (module doc)."""

    q = log.q
    b3 = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).apply([0.0, 0.0, 1.0])
    return float(mass) * np.sum(b3 * (log.vec("a") + np.array([0.0, 0.0, GRAVITY])), axis=1)


def used_thrust(log) -> np.ndarray:
    """The collective thrust the import used, T = b₃ · u (N)."""

    q = log.q
    b3 = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).apply([0.0, 0.0, 1.0])
    return np.sum(b3 * log.vec("u"), axis=1)


def fit_error(y: np.ndarray, yhat: np.ndarray) -> dict[str, float]:
    """RMSE (N), R², mean error (N) of ``yhat`` against ``y``."""
    r = y - yhat
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return {"rmse_n": float(np.sqrt(np.mean(r ** 2))), "r2": float(1 - np.sum(r ** 2) / ss_tot) if ss_tot > 0
            else float("nan"), "bias_n": float(np.mean(yhat - y))}


def identify(logs: Sequence, form: str = "poly", degree: int = 2, mass: float | None = None,
             min_height: float | None = None, trim_s: float = 0.0) -> ThrustModel:
    """Least-squares thrust model over the rows of ``logs`` (FlightLogs with motor columns; module doc).

    ``mass`` (kg): the vehicle's; default each log's ``meta["mass"]`` (the import's vehicle mass), else
    its ``m_bar``. ``min_height`` (m): use only rows at least that high above each flight's lowest
    point; ``trim_s`` (s): drop that long at each end of each flight (both against ground contact)."""

    if form not in FORMS:
        raise UserError(f"--fit: expected one of {', '.join(FORMS)} (got {form!r})")
    if form == "kf":
        degree = 2
    if not (isinstance(degree, int) and 1 <= degree <= MAX_DEGREE):
        raise UserError(f"--degree: expected a whole number 1…{MAX_DEGREE} (got {degree})")
    if mass is not None and not (np.isfinite(mass) and mass > 0):
        raise UserError(f"--mass must be a positive mass in kg (got {mass})")
    if min_height is not None and not (np.isfinite(min_height) and min_height >= 0):
        raise UserError(f"--min-height must be a height >= 0 m (got {min_height})")
    if not (np.isfinite(trim_s) and trim_s >= 0):
        raise UserError(f"--trim must be a duration >= 0 s (got {trim_s})")
    if not logs:
        raise UserError("data identify: no flights to fit")
    cmds, ys, used, sources, masses, n_mot = [], [], [], [], set(), None
    for log in logs:
        src = str(log.meta.get("source") or log.meta.get("name") or "flight")
        cols = motor_columns(log)
        if not cols:
            raise DataError(f"{src}: no motor commands (motor_0, motor_1, …): thrust identification needs them "
                            f"(a mapping [motor] table or motor_polynomial thrust; ULog actuator_motors)")
        if n_mot is not None and len(cols) != n_mot:
            raise DataError(f"{src}: {len(cols)} motor commands, the other flights {n_mot}")
        n_mot = len(cols)
        m = mass if mass is not None else log.meta.get("mass") or log.meta.get("m_bar")
        if m is None:
            raise UserError(f"{src}: no vehicle mass; give --mass KG")
        masses.add(round(float(m), 9))
        s = log.df[cols].to_numpy(dtype=float)
        y = measured_thrust(log, float(m))
        keep = np.isfinite(s).all(axis=1) & np.isfinite(y) & (s > 0).any(axis=1)
        t = log.t
        keep &= (t >= t[0] + trim_s) & (t <= t[-1] - trim_s)
        if min_height is not None:
            z = log.vec("p")[:, 2]
            keep &= z >= z.min() + min_height
        cmds.append(s[keep])
        ys.append(y[keep])
        used.append(used_thrust(log)[keep])
        if src not in sources:
            sources.append(src)
    S, y, t_used = np.concatenate(cmds), np.concatenate(ys), np.concatenate(used)
    powers = [2] if form == "kf" else list(range(degree, 0, -1))
    cols_X = [np.sum(S ** k, axis=1) for k in powers] + ([] if form == "kf" else [np.full(len(S), float(n_mot))])
    X = np.stack(cols_X, axis=1)
    if len(y) < X.shape[1] + 2:
        raise DataError(f"data identify: {len(y)} samples with a motor running; too few for {X.shape[1]} coefficients")
    coef, _, rank, sv = lstsq(X, y)
    if rank < X.shape[1]:
        raise DataError(f"data identify: the motor commands do not vary enough to fit {X.shape[1]} coefficients "
                        f"(rank {rank}); use a lower --degree or --fit kf")
    coeffs = [float(coef[0]), 0.0, 0.0] if form == "kf" else [float(c) for c in coef]
    err = fit_error(y, X @ coef)
    fit = {**err, "samples": int(len(y)), "flights": len(logs), "parameters": int(X.shape[1]),
           "min_height_m": min_height, "trim_s": float(trim_s),
           "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else None,
           "thrust_mean_n": float(y.mean()), "thrust_std_n": float(y.std()),
           "imported_thrust": fit_error(y, t_used)}
    return ThrustModel(form=form, coeffs=coeffs, motors=int(n_mot), fit=fit, sources=sources,
                       mass=masses.pop() if len(masses) == 1 else None)


__all__ = ["FORMS", "ThrustModel", "fit_error", "identify", "measured_thrust", "used_thrust"]
