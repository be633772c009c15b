"""Acceleration-based incremental nonlinear dynamic inversion (INDI) position control.

After Smeur, de Croon & Chu (2016/2018, "Cascaded incremental nonlinear dynamic inversion for MAV
disturbance rejection") and Tal & Karaman (2021, "Accurate tracking of aggressive quadrotor trajectories
using INDI and differential flatness"). Instead of a model of the forces on the vehicle, INDI measures
their sum: the acceleration the current thrust produces. The runner's convention (ENU, z up;
:mod:`ddbench.eval.closed_loop`) is m p̈ = u − m g ẑ + f_ext with u the thrust force, so that
H = u − m p̈ = m g ẑ − f_ext is the force the thrust does not explain. Per outer step k (period dt):

    ν_k   = a_ref + K_p (p_ref − p̂) + K_d (v_ref − v̂)                    desired acceleration, m/s²
    a_f,k = LPF(â_k)                                                       measured acceleration, m/s²
    u_f,k = LPF(ū_k),   ū_k = ½ (ẑ_k + ẑ_{k−1}) T̂_k                        realised thrust force, N
    u_k   = u_f,k + m (ν_k − a_f,k)                                        world force command, N

* â: the Kalman acceleration of the state estimate (``est.a``; world frame, gravity removed, from the
  accelerometer averaged over the last period). p̂, v̂: estimated position (m) and velocity (m/s).
* ẑ_k: the measured body z axis (from ``est.q``); ½ (ẑ_k + ẑ_{k−1}) is its mean over the last period,
  the period â averages over.
* T̂: the actuator model, a first-order lag of the collective thrust: T̂_k is the period mean of
  τ T' = T_{k−1} − T (exact for the zero-order hold of T over the period), T_{k−1} (N) the thrust the
  previous command asked for after :func:`ddbench.control.attitude.force_to_attitude`'s tilt limit and
  thrust clip. τ = ``tau_act`` (s), by default the vehicle's motor time constant, the mean of its
  spin-up and spin-down constants ((τ_up + τ_down)/2 = 18.75 ms on the Iris): the thrust command moves
  both ways about hover, and for small changes T = k_f w² lags as w does.
* LPF: the same second-order Butterworth low-pass (cut-off ``filter_hz``, bilinear with pre-warping) on
  both signals, so that the increment ν − a_f is formed from synchronised signals — the classic INDI
  synchronisation: h_k = u_f,k − m a_f,k is a low-passed estimate of H, and u_k = m ν_k + h_k.
* m: the nominal vehicle mass (kg) given to :meth:`INDIController.reset`; K_p (1/s²) and K_d (1/s) are per
  kilogram. No integrator is needed: h tracks any slowly varying f_ext, so in steady state p → p_ref.

With h = H exactly the error dynamics are the specification's ë + K_d ė + K_p e = 0; h lags H by the
filter only, whatever the source (wind, payload, mass error, drag). The model estimate ``h_hat`` is
ignored (``uses_model = False``). The thrust direction is measured, not modelled: the attitude loop's
response is second order and saturates under large tilts, so a linear model of it desynchronises u_f
from a_f exactly when a disturbance is large; real flight stacks (both papers above) take the direction
from the attitude estimate and model only the thrust (the measurements behind this choice:
docs/controllers.md).

Gains: preset ``spec`` (the default, the only one): K_p = ω², K_d = 2ζω from the vehicle's
``[position_loop]`` (:func:`ddbench.control.spec.pd_per_kg`, the same error dynamics as every controller's
``spec`` preset), ``filter_hz`` = 5 Hz (a sixth of the 30 Hz outer rate; below 30 Hz, a sixth of the
outer rate; the sweep behind it: docs/controllers.md). ``tau_act`` as above. Keyword overrides ``kp``, ``kd``
(a number or 3 numbers > 0), ``filter_hz`` (Hz, below the Nyquist rate), ``tau_act`` (s, >= 0; 0: no lag)
always win; any other key is a one-line UserError.

Diagnostics (logged per step): ``indi_h_x``, ``indi_h_y``, ``indi_h_z`` = h = u_f − m a_f (N, world), the
controller's filtered estimate of H (= m g ẑ − f_ext), comparable with the log's ``H`` column.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.control.attitude import force_to_attitude
from ddbench.control.base import Controller, check_reset
from ddbench.control.gains import DEFAULT_PRESET, check_preset_and_keys
from ddbench.control.sliding import broadcast_ref
from ddbench.control.spec import pd_per_kg
from ddbench.errors import UserError
from ddbench.types import RefSample, State

E3 = np.array([0.0, 0.0, 1.0])
GAIN_KEYS = ("kp", "kd", "filter_hz", "tau_act")
PRESETS: dict[str, dict[str, Any]] = {"spec": {}}
#: Hz, the ``spec`` preset's low-pass cut-off (at most a sixth of the outer rate)
DEFAULT_FILTER_HZ = 5.0


def _positive_vec3(name: str, v: Any) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise UserError(f"indi: gain {name} must be a number or 3 numbers > 0, got {v!r}")
    return arr


def _number(name: str, v: Any, positive: bool) -> float:
    ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and np.isfinite(v)
    if not ok or (v <= 0 if positive else v < 0):
        raise UserError(f"indi: gain {name} must be a number {'>' if positive else '>='} 0, got {v!r}")
    return float(v)


class Butterworth2:
    """Second-order Butterworth low-pass at ``fc`` Hz for period ``dt`` s (bilinear transform, pre-warped),
    direct form II transposed, on arrays shaped like ``x0``; starts at rest at ``x0`` (unit DC gain)."""

    def __init__(self, fc: float, dt: float, x0: np.ndarray):
        k = np.tan(np.pi * fc * dt)
        n = 1.0 / (1.0 + np.sqrt(2.0) * k + k * k)
        self.b0 = k * k * n
        self.b1 = 2.0 * self.b0
        self.b2 = self.b0
        self.a1 = 2.0 * (k * k - 1.0) * n
        self.a2 = (1.0 - np.sqrt(2.0) * k + k * k) * n
        x0 = np.array(x0, dtype=float)
        self.y = x0.copy()
        self.z1 = (1.0 - self.b0) * x0
        self.z2 = (self.b2 - self.a2) * x0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = self.b0 * x + self.z1
        self.z1 = self.b1 * x - self.a1 * y + self.z2
        self.z2 = self.b2 * x - self.a2 * y
        self.y = y
        return y


class INDIController(Controller):
    """u = u_f + m (ν − a_f); see the module docstring for the law, its units and its defaults."""

    name: ClassVar[str] = "indi"
    uses_model: ClassVar[bool] = False

    def __init__(self, preset: str = DEFAULT_PRESET, **gains: Any):
        check_preset_and_keys("indi", preset, PRESETS, gains, GAIN_KEYS)
        super().__init__(preset, **gains)
        g = {**PRESETS[preset], **gains}
        self._kp = None if g.get("kp") is None else _positive_vec3("kp", g["kp"])
        self._kd = None if g.get("kd") is None else _positive_vec3("kd", g["kd"])
        self._filter_hz = None if g.get("filter_hz") is None else _number("filter_hz", g["filter_hz"], True)
        self._tau = None if g.get("tau_act") is None else _number("tau_act", g["tau_act"], False)
        #: resolved at :meth:`reset` (per kg: 1/s², 1/s; Hz; s)
        self.kp = self.kd = self.filter_hz = self.tau_act = None
        self._batch: int | None = None

    # ---- contract -----------------------------------------------------------------------------
    def reset(self, batch: int, vehicle, dt: float) -> None:
        check_reset("indi", batch, dt)
        self.dt = float(dt)
        fc = min(DEFAULT_FILTER_HZ, 1.0 / (6.0 * self.dt)) if self._filter_hz is None else self._filter_hz
        if fc >= 0.5 / self.dt:
            raise UserError(f"indi: filter_hz {fc:g} Hz must be below the Nyquist rate {0.5 / self.dt:g} Hz "
                            f"of the {1.0 / self.dt:g} Hz outer loop")
        B = self._batch = int(batch)
        self.mass = float(vehicle.mass)
        self.max_thrust = float(vehicle.max_thrust)
        self.max_tilt = float(vehicle.max_tilt_rad)
        kp, kd = pd_per_kg(vehicle.position_loop)
        self.kp = kp if self._kp is None else self._kp
        self.kd = kd if self._kd is None else self._kd
        self.filter_hz = fc
        self.tau_act = motor_time_constant(vehicle) if self._tau is None else self._tau
        # first-order lag, exact for a zero-order hold: state T ← α T + (1 − α) T_cmd, and its period
        # mean c T + (1 − c) T_cmd (α = e^{−dt/τ}, c = τ (1 − α) / dt; no lag: α = c = 0)
        if self.tau_act > 0:
            self._alpha = float(np.exp(-self.dt / self.tau_act))
            self._c_mean = self.tau_act * (1.0 - self._alpha) / self.dt
        else:
            self._alpha = self._c_mean = 0.0
        hover_T = self.mass * GRAVITY
        hover = np.tile(hover_T * E3, (B, 1))
        self._T_state = np.full(B, hover_T)              # the actuator model's thrust, N
        self._T_cmd = np.full(B, hover_T)                # the thrust the previous command asked for, N
        self._z_prev: np.ndarray | None = None           # the body z axis measured at the previous step
        self._lpf_u = Butterworth2(fc, self.dt, hover)
        self._lpf_a = Butterworth2(fc, self.dt, np.zeros((B, 3)))
        self.h_f = hover.copy()                          # u_f − m a_f, N (world)
        self._u_last = hover.copy()

    def command(self, t: float, est: State, ref: RefSample, h_hat: np.ndarray | None) -> np.ndarray:
        if self._batch is None:
            raise UserError("indi: call reset(batch, vehicle, dt) before command()")
        B = self._batch
        if np.shape(est.p) != (B, 3):
            raise UserError(f"indi: state batch {np.shape(est.p)} differs from reset batch {B}")
        ref = broadcast_ref(ref, B)
        # the realised thrust force over the last period: measured direction, modelled magnitude
        z = est.body_z()
        ok = np.isfinite(z).all(axis=1)
        if not ok.all():                                 # a non-finite attitude: the last measured axis
            z = np.where(ok[:, None], z, E3 if self._z_prev is None else self._z_prev)
        z_mean = z if self._z_prev is None else 0.5 * (z + self._z_prev)
        self._z_prev = z
        T_mean = self._c_mean * self._T_state + (1.0 - self._c_mean) * self._T_cmd
        self._T_state = self._alpha * self._T_state + (1.0 - self._alpha) * self._T_cmd
        u_f = self._lpf_u(z_mean * T_mean[:, None])
        a = np.asarray(est.a, dtype=float)
        if not np.isfinite(a).all():
            a = np.where(np.isfinite(a), a, self._lpf_a.y)
        a_f = self._lpf_a(a)
        nu = ref.a + self.kp * (ref.p - est.p) + self.kd * (ref.v - est.v)
        self.h_f = u_f - self.mass * a_f
        u = self.h_f + self.mass * nu
        good = np.isfinite(u).all(axis=1)
        if not good.all():                               # a non-finite estimate: keep the last command
            u = np.where(good[:, None], u, self._u_last)
        self._u_last = u
        self._T_cmd = force_to_attitude(u, 0.0, self.max_thrust, self.max_tilt)[0]
        return u

    def diagnostics(self) -> dict[str, np.ndarray]:
        if not self._batch:
            return {}
        return {f"indi_h_{ax}": self.h_f[:, i].copy() for i, ax in enumerate("xyz")}


def motor_time_constant(vehicle) -> float:
    """The actuator model's τ (s): the mean of the vehicle's motor spin-up and spin-down constants."""
    return 0.5 * (float(vehicle.tau_up) + float(vehicle.tau_down))
