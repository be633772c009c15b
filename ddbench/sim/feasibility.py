"""Can a drawn trial hover at all? Maximum thrust-to-weight ratio of each trial, before it flies.

A trial's available thrust is s_b(t) T_max with T_max = n k_f w_max^2 (``Vehicle.max_thrust``, N) and
the simulator's thrust scale s_b(t) = eta_b rho_b max(1 - sag t, floor) (motor health x air density x
battery, :class:`ddbench.sim.disturbance.ThrustScaleStage`); its weight is m_b(t) g with
m_b(t) = m_vehicle + payload_b + the payload events applied by t (kg). The trial's

    max_tw = min_t s_b(t) T_max / (m_b(t) g)                                   (dimensionless)

is the worst instant of the flight: s_b falls and m_b is piecewise constant, so the minimum lies at the
end of a constant-mass interval (an event time, or the flight's end). ``feasible = max_tw >= 1.05``:
below that a trial cannot hover with a margin for control (at 0.98-0.997 the `multimodal` 0.8 kg trials
ground in about a second). Aerodynamic thrust loss and ground effect are not counted.

eta_b and rho_b are the simulator's own draws (:func:`ddbench.sim.scenario.draw_thrust_scales` on
:func:`ddbench.sim.scenario.trial_streams`), so for a given seed this is the trial that will fly.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from ddbench import GRAVITY, registry
from ddbench.errors import UserError
from ddbench.sim.bem import BEMRotor
from ddbench.sim.scenario import Scenario, draw_thrust_scales, load_scenario, trial_streams
from ddbench.sim.vehicle import Vehicle, load_vehicle, resolve_vehicle
from ddbench.trajectories import get_trajectory, peak_acceleration, sample

#: a flight's spec, :class:`ddbench.eval.closed_loop.FlightSpec`: named, not imported, so that the simulator
#: does not depend on the experiment layer that uses it
FlightSpec = Any

#: a trial whose max_tw is below this is infeasible (issue 17)
FEASIBLE_TW = 1.05


def thrust_scales(scenario: Scenario | str, seeds: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(eta_b, rho_b), each (B,): the motor efficiency and air-density scale the simulator draws for
    these trial seeds."""
    rng_flight = trial_streams(seeds)[0]
    return draw_thrust_scales(load_scenario(scenario), rng_flight)


def max_thrust_to_weight(vehicle: Vehicle, thrust_scale: np.ndarray | float, payload_kg: np.ndarray | float,
                         events: Sequence[tuple[float, float]] = (), duration: float = 0.0,
                         sag_per_s: float = 0.0, floor: float = 0.7) -> np.ndarray:
    """min over t in [0, duration] of thrust_scale max(1 - sag t, floor) T_max / ((m + payload(t)) g),
    broadcast over trials; ``events`` are (t s, delta kg) payload changes."""
    s0 = np.asarray(thrust_scale, dtype=float)
    pay = np.asarray(payload_kg, dtype=float)
    ev = sorted((float(t), float(d)) for t, d in events if float(t) <= duration)
    ends = [t for t, _ in ev] + [float(duration)]          # end of each constant-mass interval
    worst = None
    for i, t_end in enumerate(ends):
        mass = vehicle.mass + pay + sum(d for _, d in ev[:i])
        if np.any(mass <= 0):
            raise UserError(f"feasibility: the total mass must stay positive (vehicle {vehicle.mass} kg)")
        tw = s0 * max(1.0 - sag_per_s * t_end, floor) * vehicle.max_thrust / (mass * GRAVITY)
        worst = tw if worst is None else np.minimum(worst, tw)
    return np.asarray(worst, dtype=float)


def trial_feasibility(spec: FlightSpec, seeds: Sequence[int],
                      payloads: Sequence[float] | None = None) -> list[dict[str, Any]]:
    """One dict per seed — ``max_tw`` (see the module docstring), ``feasible`` (max_tw >= 1.05) and the
    drawn ``motor_efficiency`` and ``density_scale`` — for the trials ``fly(spec, ..., seeds)`` would fly
    (``payloads`` overrides ``spec.payload`` per trial, as in ``fly``)."""

    seeds = [int(s) for s in seeds]
    sc = load_scenario(spec.scenario)
    eta, rho = thrust_scales(sc, seeds)
    pay = np.full(len(seeds), spec.payload) if payloads is None else np.asarray(payloads, dtype=float)
    duration = get_trajectory(spec.trajectory, speed=spec.speed, duration=spec.duration, scale=spec.scale,
                              a_max=spec.a_max, spec=spec.trajectory_spec).duration + spec.hold
    tw = max_thrust_to_weight(resolve_vehicle(spec.vehicle, spec.vehicle_spec), eta * rho, pay, spec.payload_events, duration,
                              sc.battery_sag_per_s, sc.battery_floor)
    return [{"max_tw": float(t), "feasible": bool(t >= FEASIBLE_TW), "motor_efficiency": float(e),
             "density_scale": float(r)} for t, e, r in zip(tw, eta, rho)]


# ---- can the vehicle fly the reference at all? (agile tasks) ------------------------------------
#: a reference needing more than this fraction of the available thrust is infeasible (the rest is the
#: feedback's and the turbulence's headroom)
FEASIBLE_THRUST_FRACTION = 0.85
#: ... or a tilt above this (deg): 5 deg below the position loop's 35 deg attitude-command limit
#: (:func:`ddbench.control.attitude.force_to_attitude`)
FEASIBLE_TILT_DEG = 30.0


#: the (V_c, V_p) grid (m/s) of the BEM load tables; speeds beyond it are clipped to its edge
_VC = np.linspace(-12.0, 12.0, 49)
_VP = np.linspace(0.0, 30.0, 31)


@lru_cache(maxsize=8)
def _bem_tables_cached(key: str):
    vehicle = Vehicle.model_validate_json(key)
    rot = BEMRotor(vehicle.bem, vehicle.rotor_radius)
    Vc, Vp = np.meshgrid(_VC, _VP, indexing="ij")
    H = rot.solve(np.full(Vc.shape, vehicle.hover_omega), Vc, Vp, k_f=vehicle.k_f)["H"]
    T = rot.solve(np.full(Vc.shape, vehicle.omega_max), Vc, Vp, k_f=vehicle.k_f)["T"]
    return (RegularGridInterpolator((_VC, _VP), H), RegularGridInterpolator((_VC, _VP), T))


def _bem_tables(vehicle: Vehicle):
    """Per-rotor H-force at w_h and thrust at w_max (N) as functions of (V_c, V_p) (m/s): converged
    :meth:`ddbench.sim.bem.BEMRotor.solve` on the grid ``_VC`` x ``_VP``, bilinear in between."""
    return _bem_tables_cached(vehicle.model_dump_json())


def _drag_and_available(vehicle: Vehicle, n: np.ndarray, v_air: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static drag force on the vehicle (N, world, (N, 3)) and available thrust (N, (N,)) with the
    disc normal ``n`` (N, 3) in air-relative velocity ``v_air`` (N, 3), rotors at hover speed w_h for the
    drag and at w_max for the available thrust.

    Axial speed V_c = v_air . n (climb), in-plane velocity v_p = v_air - V_c n (|v_p| = V_p).
    Linear aero: D = -n_r lambda w_h v_p, T_avail = n_r k_f w_max^2 clip(1 - |V_c| / v_loss, 0, 1).
    BEM: D = -n_r H(w_h, V_c, V_p) v_p / V_p, T_avail = n_r T(w_max, V_c, V_p) (converged
    :meth:`ddbench.sim.bem.BEMRotor.solve`). Both add the body drag -(c_1 + c |v|) (c_x v_p + c_z V_c n)
    (quadratic and linear terms alike) with c_x = max(c_bx, c_by), the body axes approximated by (v_p, n)."""
    nr = vehicle.n_rotors
    Vc = np.sum(v_air * n, axis=1)
    vp = v_air - Vc[:, None] * n
    Vp = np.linalg.norm(vp, axis=1)
    ep = vp / np.maximum(Vp, 1e-9)[:, None]
    if vehicle.aero == "bem":
        H, T1 = _bem_tables(vehicle)
        pts = np.column_stack([np.clip(Vc, _VC[0], _VC[-1]), np.clip(Vp, _VP[0], _VP[-1])])
        drag = -nr * H(pts)[:, None] * ep
        T_av = nr * T1(pts)
    else:
        drag = -nr * vehicle.rotor_drag * vehicle.hover_omega * vp
        T_av = vehicle.max_thrust * np.clip(1.0 - np.abs(Vc) / vehicle.thrust_loss_speed, 0.0, 1.0)
    cb = np.asarray(vehicle.body_drag, dtype=float)
    speed = np.linalg.norm(v_air, axis=1)
    drag = drag - speed[:, None] * (max(cb[0], cb[1]) * vp + cb[2] * Vc[:, None] * n)
    cl = np.asarray(vehicle.body_drag_linear, dtype=float)
    if np.any(cl > 0):
        drag = drag - (max(cl[0], cl[1]) * vp + cl[2] * Vc[:, None] * n)
    return drag, T_av


def path_feasibility(vehicle: Vehicle | str, traj, wind_mean=(0.0, 0.0, 0.0), payload_kg: float = 0.0,
                     sample_hz: float = 100.0) -> dict[str, Any]:
    """Quasi-static demands of a reference on a vehicle, sampled at ``sample_hz`` over the trajectory (a
    check of the path, not the outer-loop rate):

        F(t) = m (a_ref + g z) - D(v_ref - w),   tilt = angle(F, z),   thrust = |F|

    (m = vehicle + payload, kg; w the mean wind, m/s; D the drag of :func:`_drag_and_available` at the
    disc normal F / |F|, two fixed-point passes). Returns ``peak_acc`` (max |a_ref|, m/s^2),
    ``peak_tilt_deg``, ``peak_thrust_n`` (N), ``thrust_fraction`` = max_t |F| / T_avail(t), and
    ``feasible``: thrust_fraction <= 0.85 and peak_tilt_deg <= 30. Transients of the feedback, the
    turbulence and the rotor inertia are not counted; the margins stand for them."""

    veh = load_vehicle(vehicle) if isinstance(vehicle, str) else vehicle
    m = veh.mass + float(payload_kg)
    _, ref = sample(traj, sample_hz)
    a = np.atleast_2d(ref.a)
    v_air = np.atleast_2d(ref.v) - np.asarray(wind_mean, dtype=float)[None, :]
    F0 = m * (a + np.array([0.0, 0.0, GRAVITY]))
    F = F0
    for _ in range(2):
        n = F / np.linalg.norm(F, axis=1, keepdims=True)
        drag, T_av = _drag_and_available(veh, n, v_air)
        F = F0 - drag
    n = F / np.linalg.norm(F, axis=1, keepdims=True)
    _, T_av = _drag_and_available(veh, n, v_air)
    thrust = np.linalg.norm(F, axis=1)
    tilt = np.degrees(np.arccos(np.clip(n[:, 2], -1.0, 1.0)))
    frac = float(np.max(thrust / np.maximum(T_av, 1e-9)))
    out = {"peak_acc": peak_acceleration(traj), "peak_tilt_deg": float(tilt.max()),
           "peak_thrust_n": float(thrust.max()), "thrust_fraction": frac}
    out["feasible"] = bool(frac <= FEASIBLE_THRUST_FRACTION and out["peak_tilt_deg"] <= FEASIBLE_TILT_DEG)
    return out


def wind_mean(wind: str | dict) -> np.ndarray:
    """The largest mean air velocity (m/s, (3,)) of a wind preset name or spec table: ``constant`` its
    velocity, ``dryden`` its mean, ``sum`` the sum of its parts, ``hmm`` / ``markov`` the largest of its
    regimes. Other kinds (gusts, sinusoids, fans) raise UserError: they have no single mean."""

    spec = registry.winds.get(wind) if isinstance(wind, str) and wind in registry.winds else wind
    if not isinstance(spec, dict):
        raise UserError(f"feasibility: wind {wind!r} is not a registered wind table; give its spec table")
    kind = spec.get("type")
    if kind == "constant":
        return np.asarray(spec["velocity"], dtype=float)
    if kind == "dryden":
        return np.asarray(spec.get("mean", (0.0, 0.0, 0.0)), dtype=float)
    if kind == "sum":
        return sum((wind_mean(p) for p in spec["parts"]), np.zeros(3))
    if kind == "hmm":
        return max((np.asarray(m, dtype=float) for m in spec["means"]), key=np.linalg.norm)
    if kind == "markov":
        return max((wind_mean(r) for r in spec["regimes"]), key=np.linalg.norm)
    raise UserError(f"feasibility: wind kind {kind!r} has no single mean velocity")


def spec_feasibility(spec: FlightSpec) -> dict[str, Any]:
    """:func:`path_feasibility` of the trajectory ``fly(spec, ...)`` flies (speed, scale / a_max) on the
    spec's vehicle with its payload in its wind's largest mean (:func:`wind_mean`), plus ``path_scale``
    (the enlargement s, 1 for an unscaled path)."""

    traj = get_trajectory(spec.trajectory, speed=spec.speed, duration=spec.duration, scale=spec.scale,
                          a_max=spec.a_max)
    out = path_feasibility(spec.vehicle, traj, wind_mean(spec.wind_spec or spec.wind), spec.payload)
    return {**out, "path_scale": float(getattr(traj, "scale", 1.0))}
