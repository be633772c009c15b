"""Blade-element momentum (BEM) rotor aerodynamics: a Stage that replaces ``aero`` when the vehicle
says ``aero = "bem"``. This numpy stage is the definition; the simulator normally runs the same
equations inside the C rotor pipeline (``native/rotor.c``, :mod:`.native_rotor`), tested against it.

Rotor i (radius R, N_b blades, speed Omega_i >= 0, spin sign d_i = +1 ccw) moves through the air with
the hub airspeed of :class:`~ddbench.sim.aero.AeroStage`, v_i = R^T (v - w_wind) + Omega_body x r_i
(body frame): axial (climb) speed V_c = v_i . z_b and in-plane speed V_p = |v_i - V_c z_b| along the
unit vector e_p. A blade section at radius r and azimuth psi (psi = 90 deg: the advancing blade,
moving along e_p) sees, with the annulus induced velocity v(r) (down through the disc, m/s),

    U_T = Omega r + V_p sin(psi),   U_P = V_c + v,   U^2 = U_T^2 + U_P^2,   phi = atan2(U_P, U_T)
    alpha = theta(r) - alpha_0 - phi,   c_l = clip(a sin(alpha), +-c_l,max),   c_d = c_d0 + k c_l^2
    (a sin(alpha) = (a / U) (sin(theta') U_T - cos(theta') U_P): no arctangent per element; it is a alpha
    to 0.7 % below the stall cap, and it keeps reversed-flow sections, alpha near 180 deg, near zero lift)
    f_T = 1/2 rho c U (c_l U_T - c_d U_P)      thrust per unit span and blade, N/m
    f_Q = 1/2 rho c U (c_l U_P + c_d U_T)      in-plane force against the blade's motion, N/m

(radial flow ignored). Rotor loads are N_b times the azimuth mean of their integrals over r:

    T   = N_b int <f_T> dr                         thrust along z_b (N)
    Q   = N_b int r <f_Q> dr                       aerodynamic torque; the body gets -d Q z_b (N m)
    H   = N_b int <sin(psi) f_Q> dr                H-force, along -e_p (N)
    M_r = N_b int r <sin(psi) f_T> dr              advancing-side rolling moment; body gets -d M_r e_p

The azimuth mean <.> of a function of sin(psi) is (1/pi) int_{-1}^{1} g(s) / sqrt(1 - s^2) ds:
Gauss-Chebyshev nodes s_m = cos((2m - 1) pi / (2M)) with equal weights, exact for polynomials of
degree 2M - 1 in s (M = 3 by default: s = +-0.866, 0 — equivalent to 6 azimuth stations folded by
symmetry). The radial integral uses Gauss-Legendre nodes over [r_hub, R] (8 by default).

Inflow, per annulus (area dA = 2 pi r dr): blade-element thrust = momentum thrust,

    N_b <f_T>(v) = 4 pi rho r v U_m,   U_m = sqrt(V_p^2 + (|v| h(V_c / v))^2)

with h(s) = |1 + s| outside the vortex-ring region (that is Glauert's U_m = sqrt(V_p^2 + (V_c + v)^2),
normal working state s >= 0 and windmill-brake state s <= -2) and, for -2 < s < 0, the h implied by
the empirical axial induced-velocity curve through the vortex-ring state (Leishman, *Principles of
Helicopter Aerodynamics*, 2nd ed., sec. 2.14; Johnson's fit to measured data)

    v / v_h = f(x) = 1 + k1 x + k2 x^2 + k3 x^3 + k4 x^4 + e x,   x = V_c / v_h in [-2, 0]
    k = (-1.125, -1.372, -1.718, -0.655),  e = (1 - P(-2)) / (-2) = -0.0130

(the fit's induced-power factor kappa = 1.15 set to 1 so it meets ideal hover at x = 0, and the small
linear term e so it meets the windmill branch v = v_h at x = -2; the raw fit gives 1.026 there).
Through v = v_h f(x), T = 2 rho A v_h^2 = 2 rho A v U_m gives h(s) = 1 / f(x)^2 at s = x / f(x)
(monotone on [-2, 0]), tabulated. The equation is solved by damped Newton steps on v
(:meth:`BEMRotor.newton`), warm-started from the previous physics step: ``inflow_iterations`` steps
per physics step (1 by default; 30 at the first step). With one step the loads of a physics step use
the inflow of the step before (a 2 ms lag, well inside the ~0.85 R / v_h ~ 20 ms time constant of
real inflow dynamics); warm-started, the residual falls by about 10x per step.

Vortex-ring fluctuation: with the rotor's own v_h = sqrt(|T| / (2 rho A)) and x = V_c / v_h,

    T <- T (1 + A w eta_i(t)),  w = max(1 - (1 + x)^2 - (V_p / v_h)^2, 0)   (-x (2 + x) in axial flow:
                                 the unit disc about (V_c, V_p) = (-v_h, 0), the vortex-ring region)
    eta_i(t) = sum_k a_k sin(2 pi f_k t + phi_k),   a_k >= 0, sum a_k = 1  (so |eta| <= 1)

K = 4 components per rotor, f_k uniform in ``vrs_band_hz``, phases uniform, weights from a flat
Dirichlet — drawn once per trial from its own stream (the simulator's fifth per-trial
SeedSequence child), so a trial's fluctuation does not depend on the batch. |dT/T| <= A
(``vrs_fluctuation``, 0.15 by default: measured VRS thrust fluctuations are 10-20 %).

All loads are multiplied by the per-trial thrust scale s (motor health, air density, battery); the
thrust by the ground-effect ratio of :mod:`.aero`; the body force is :class:`.aero.BodyForce`.

Iris calibration (``vehicles/iris-bem.toml``): an approximate APC-style 10x4.5 planform (c/R 0.12 at
r/R = 0.15, 0.18 at 0.45, 0.06 at the tip; R = 0.128 m, 2 blades, a = 5.7/rad, c_l,max = 1.2,
c_d = 0.02 + 0.02 c_l^2) with its pitch distribution (24 deg at 0.15 R ... 8 deg at the tip) lowered
by 2.1861 deg, solved so that hover thrust equals k_f w^2 (3.789 N at w_h = 805.5 rad/s; T/(k_f w^2) =
1 - 3e-6 at every w, as BEM static thrust scales as w^2). Consequences at w_h: Q/T = 0.01221 m (the
variant's km_over_kf), thrust -40 % in a 5 m/s climb, +13 % at 5 m/s edgewise, H-force slope
0.0123 N/(m/s) per rotor — 11x below the linear model's lambda w_h = 0.141 (no blade flapping here).

Speed: as numpy this stage adds about 80 small numpy operations per physics step; in the C pipeline
(the default) a BEM physics step costs about 1.1x a linear one (``ddbench bench bem``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ddbench.sim.aero import BodyForce, hub_velocity_matrix, rotor_heights, skew, with_ground_effect
from ddbench.sim.stage import Stage, StepState
from ddbench.sim.vehicle import BladeGeometry, Vehicle

#: Leishman / Johnson vortex-ring-state fit v/v_h = kappa + k1 x + ... (kappa replaced by 1, see the docstring)
VRS_K = (-1.125, -1.372, -1.718, -0.655)
N_FLUCT = 4                  # sinusoids per rotor in the VRS fluctuation
_EPS2 = 1e-6                 # (m/s)^2, regularises s = V_c / v at v = 0
_DV_MAX = 3.0                # m/s, largest inflow change of one Newton step
_CHUNK = 256                 # physics steps of VRS fluctuation computed at once


def vrs_curve(x: np.ndarray) -> np.ndarray:
    """Axial induced velocity v/v_h through the vortex-ring state, x = V_c/v_h in [-2, 0] (f(0) = f(-2) = 1)."""
    x = np.asarray(x, dtype=float)
    k1, k2, k3, k4 = VRS_K
    poly = lambda z: 1.0 + k1 * z + k2 * z**2 + k3 * z**3 + k4 * z**4
    e = (1.0 - poly(-2.0)) / -2.0
    return poly(x) + e * x


def _momentum_tables(n: int = 801) -> tuple[np.ndarray, np.ndarray]:
    """(s, h(s)) for np.interp: the vortex-ring curve's h on [-2, 0] and |1 + s| outside, where it is
    linear: one far node on each side makes the linear interpolation exact there
    (|s| <= |V_c| / (2 eps) < 1e6 for any speed below 1 km/s)."""
    x = np.linspace(-2.0, 0.0, n)
    f = vrs_curve(x)
    s, h = x / f, 1.0 / f**2
    if np.any(np.diff(s) <= 0):
        raise AssertionError("vortex-ring curve: s = x / f(x) is not monotone")
    far = 1e6
    return np.concatenate(([-far], s, [far])), np.concatenate(([far - 1.0], h, [1.0 + far]))


class _Tiled:
    """The rotor constants tiled to N rows (numpy ufuncs on equal shapes cost ~1/3 of broadcasting ones
    on arrays this small), and the per-step input map."""

    def __init__(self, rot: BEMRotor, N: int):
        J, JM = rot.J, rot.J * rot.M
        e = lambda row: np.ascontiguousarray(np.broadcast_to(row, (N, row.size)))
        self.kq, self.a_sin, self.a_cos = e(rot.kq), e(rot.a_sin), e(rot.a_cos)
        self.cl_max, self.neg_cl_max = np.full((N, JM), rot.cl_max), np.full((N, JM), -rot.cl_max)
        self.cd0, self.cd_k = np.full((N, JM), rot.cd0), np.full((N, JM), rot.cd_k)
        self.tiny = np.full((N, JM), 1e-24)
        self.c4, self.eps2 = e(rot.c4), np.full((N, J), _EPS2)
        self.dv_max, self.neg_dv_max = np.full((N, J), _DV_MAX), np.full((N, J), -_DV_MAX)
        # [Omega, V_p, V_c, V_p^2] (N, 4) @ X = [U_T (J*M), V_c (J), V_p^2 (J), D = 1/2 N_b rho c a Omega r (J)]
        X = np.zeros((4, JM + 3 * J))
        X[0, :JM], X[1, :JM] = np.repeat(rot.r, rot.M), np.tile(rot.s, J)
        X[2, JM:JM + J], X[3, JM + J:JM + 2 * J], X[0, JM + 2 * J:] = 1.0, 1.0, rot.cD
        self.X = X


class BEMRotor:
    """Precomputed blade geometry and the two vectorised kernels: element loads and a Newton inflow step.

    Rows are rotors (N = trials x rotors); per-annulus arrays are (N, J), element arrays (N, J*M) with
    column j*M + m (annulus j, azimuth node m)."""

    def __init__(self, geom: BladeGeometry, radius: float):
        self.geom, self.radius = geom, float(radius)
        J, M = geom.radial_stations, geom.azimuth_stations
        self.J, self.M = J, M
        rho, a = geom.air_density, geom.lift_slope
        r_hub = geom.r_over_R[0] * radius
        xg, wg = np.polynomial.legendre.leggauss(J)
        r = r_hub + (xg + 1.0) * 0.5 * (radius - r_hub)
        w = wg * 0.5 * (radius - r_hub)                                  # m, sum = R - r_hub
        rr = np.asarray(geom.r_over_R) * radius
        c = np.interp(r, rr, geom.chord)
        theta = np.radians(np.interp(r, rr, geom.twist_deg))
        self.r, self.w, self.c, self.theta = r, w, c, theta
        self.s = np.cos((2 * np.arange(1, M + 1) - 1) * np.pi / (2 * M))    # sin(psi) nodes
        th = theta - np.radians(geom.alpha0_deg)
        el = lambda x: np.repeat(x, M)                                    # per annulus -> per element
        self.a_sin, self.a_cos = el(a * np.sin(th)), el(a * np.cos(th))
        self.cl_max, self.cd0, self.cd_k = geom.cl_max, geom.cd0, geom.cd_k
        self.kq = el(geom.blades * 0.5 * rho * c / M)                    # N_b rho c / 2, azimuth mean folded
        self.c4 = 4.0 * np.pi * rho * r                                     # momentum: 4 pi rho r
        self.cD = geom.blades * 0.5 * rho * c * a * r                        # blade-side d<f_T>/dU_P per Omega
        self.rho, self.area = rho, np.pi * radius**2
        self.E = np.kron(np.eye(J), np.ones((1, M)))                        # (J, J*M): annulus -> elements
        # element (J*M) -> [annulus sums (J), T, M_r] and [Q, H] weights
        self.W_T = np.column_stack([self.E.T, np.repeat(w, M), np.outer(w * r, self.s).ravel()])
        self.W_Q = np.column_stack([np.repeat(w * r, M), np.outer(w, self.s).ravel()])
        self.S_h, self.H_h = _momentum_tables()
        self._tiled: dict[int, _Tiled] = {}

    def tiled(self, N: int) -> _Tiled:
        if N not in self._tiled:
            self._tiled[N] = _Tiled(self, N)
        return self._tiled[N]

    # ---- kernels -------------------------------------------------------------------------------
    def inputs(self, P: _Tiled, Om: np.ndarray, Vp: np.ndarray, Vc: np.ndarray, Vp2: np.ndarray):
        """Per-step, inflow-independent arrays from (N,) Omega, V_p, V_c, V_p^2: U_T, U_T^2 (+1e-24),
        a sin(theta') U_T (N, J*M) and V_c, V_p^2, D (N, J)."""
        JM, J = self.J * self.M, self.J
        Y = np.stack((Om, Vp, Vc, Vp2), axis=1) @ P.X
        UT = Y[:, :JM]
        return (UT, UT * UT + P.tiny, P.a_sin * UT, Y[:, JM:JM + J], Y[:, JM + J:JM + 2 * J],
                Y[:, JM + 2 * J:])

    def evaluate(self, P: _Tiled, UT, UT2, aUT, Vc, v, full: bool):
        """Element loads at inflow v (N, J). Returns A = [annulus N_b<f_T> (J), T, M_r] (N, J + 2) and, if
        ``full``, also [Q, H] (N, 2)."""
        UP = (Vc + v) @ self.E
        U = np.sqrt(UT2 + UP * UP)
        k = U * P.kq                                                      # 1/2 rho c U (N_b / M)
        cl = (aUT - P.a_cos * UP) / U                                     # a sin(alpha)
        cl = np.minimum(np.maximum(cl, P.neg_cl_max), P.cl_max)
        cd = P.cd_k * (cl * cl) + P.cd0
        A = (k * (cl * UT - cd * UP)) @ self.W_T
        if not full:
            return A, None
        return A, (k * (cl * UP + cd * UT)) @ self.W_Q

    def mass_flow(self, P: _Tiled, v, Vc, Vp2):
        """(g = |v| h(V_c / v), U_m = sqrt(V_p^2 + g^2)) of the annulus momentum relation, (N, J) each
        (g = |V_c + v| outside the vortex ring)."""
        s = Vc * v / (v * v + P.eps2)
        g = np.abs(v) * np.interp(s, self.S_h, self.H_h)
        return g, np.sqrt(Vp2 + g * g)

    def newton(self, P: _Tiled, v, fT, D, Vc, Vp2) -> np.ndarray:
        """One Newton step on R(v) = N_b<f_T>(v) - 4 pi rho r v U_m(v) = 0 per annulus, (N, J):
            v <- v + clip(R / (D + 4 pi rho r (U_m + g)), +-3 m/s),  D = 1/2 N_b rho c a Omega r,  g = |v| h,
        D the small-angle blade-side slope -dR/dv and 4 pi rho r (U_m + g) the momentum side's, exact in
        axial flow outside the vortex ring (d(v |V_c + v|)/dv) and larger otherwise (a damped step)."""
        g, Um = self.mass_flow(P, v, Vc, Vp2)
        c4 = P.c4
        dv = (fT - c4 * (v * Um)) / (D + c4 * (Um + g))
        return v + np.minimum(np.maximum(dv, P.neg_dv_max), P.dv_max)

    def initial_inflow(self, Om: np.ndarray, k_f: float) -> np.ndarray:
        """Uniform momentum guess v = sqrt(k_f Omega^2 / (2 rho A)) on every annulus, (N, J) from (N,)."""
        v = np.sqrt(k_f * Om * Om / (2.0 * self.rho * self.area))
        return np.repeat(v[:, None], self.J, axis=1)

    def solve(self, omega, v_axial, v_inplane, iterations: int = 60, v0: np.ndarray | None = None,
              k_f: float = 5.84e-6) -> dict[str, np.ndarray]:
        """Converged (``iterations`` Newton steps) loads of isolated rotors, no fluctuation, ground or thrust
        scale: keys T, Q, H, M_r (N, N m), inflow v (shape + (J,), m/s) and the annulus residual (N/m).
        Inputs broadcast to one shape."""
        Om, Vc, Vp = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (omega, v_axial, v_inplane)))
        shape = Om.shape
        Om, Vc, Vp = np.abs(Om).ravel(), Vc.ravel().copy(), np.abs(Vp).ravel()
        P = self.tiled(Om.size)
        UT, UT2, aUT, Vca, Vp2a, D = self.inputs(P, Om, Vp, Vc, Vp * Vp)
        D = D + 1e-9
        v = self.initial_inflow(Om, k_f) if v0 is None else np.array(v0, dtype=float).reshape(-1, self.J)
        for _ in range(iterations):
            A, _ = self.evaluate(P, UT, UT2, aUT, Vca, v, False)
            v = self.newton(P, v, A[:, :self.J], D, Vca, Vp2a)
        A, QH = self.evaluate(P, UT, UT2, aUT, Vca, v, True)
        Um = self.mass_flow(P, v, Vca, Vp2a)[1]
        out = {"T": A[:, self.J], "M_r": A[:, self.J + 1], "Q": QH[:, 0], "H": QH[:, 1]}
        out = {k: x.reshape(shape) for k, x in out.items()}
        out["v"] = v.reshape(shape + (self.J,))
        out["residual"] = (A[:, :self.J] - P.c4 * v * Um).reshape(shape + (self.J,))  # blade - momentum
        return out


class BEMStage(Stage):
    """The ``aero`` stage of a vehicle with ``aero = "bem"``: rotor loads from :class:`BEMRotor`, vectorised
    over trials x rotors x blade elements, plus the body drag and ground effect of :mod:`.aero`.

    ``rngs``: one generator per trial (the VRS fluctuation is drawn from them at construction)."""

    name = "aero"

    def __init__(self, vehicle: Vehicle, rngs: Sequence[np.random.Generator]):
        if vehicle.bem is None:
            raise ValueError(f"vehicle '{vehicle.name}' has no [bem] blade geometry")
        g = vehicle.bem
        self.rotor = BEMRotor(g, vehicle.rotor_radius)
        r = vehicle.rotor_positions
        n = self.n = len(r)
        self.k_f = vehicle.k_f
        self.Mv = hub_velocity_matrix(r)
        self.rT = r.T.copy()
        self.body = BodyForce(vehicle)
        self.ground = vehicle.ground_effect
        self.ge_c = (vehicle.rotor_radius / 4.0) ** 2
        self.h_min = 0.5 * vehicle.rotor_radius
        self.iterations = g.inflow_iterations
        self.amp = g.vrs_fluctuation
        self.inv_2rhoA = 1.0 / (2.0 * self.rotor.rho * self.rotor.area)
        d = vehicle.rotor_dirs
        # features [T, H e_px, H e_py, M_r e_px, M_r e_py, Q] (6 blocks of n) -> body [F (3), M (3)]
        K = np.zeros((6 * n, 6))
        for i, ri in enumerate(r):
            Sk = skew(ri)
            K[i, 3:] = Sk @ np.array([0.0, 0.0, 1.0])          # thrust: its force goes to force_thrust
            for blk, f in ((1, (-1.0, 0.0, 0.0)), (2, (0.0, -1.0, 0.0))):
                K[blk * n + i, :3] = f
                K[blk * n + i, 3:] = Sk @ np.asarray(f)
            K[3 * n + i, 3:] = (-d[i], 0.0, 0.0)
            K[4 * n + i, 3:] = (0.0, -d[i], 0.0)
            K[5 * n + i, 3:] = (0.0, 0.0, -d[i])
        self.K = K
        # VRS fluctuation: per trial, per rotor, N_FLUCT sinusoids (drawn in trial order from its own stream)
        lo, hi = g.vrs_band_hz
        draws = [(gen.dirichlet(np.ones(N_FLUCT), n), gen.uniform(lo, hi, (n, N_FLUCT)),
                  gen.uniform(0.0, 2 * np.pi, (n, N_FLUCT))) for gen in rngs]
        self.fl_a = self.amp * np.array([x[0] for x in draws]).reshape(-1, n, N_FLUCT)   # A a_k
        self.fl_w = 2 * np.pi * np.array([x[1] for x in draws]).reshape(-1, n, N_FLUCT)
        self.fl_phi = np.array([x[2] for x in draws]).reshape(-1, n, N_FLUCT)
        self.v = None
        self._k0, self._dt, self._eta = -_CHUNK, 0.0, None

    def reset(self, st: StepState, rngs) -> None:
        if self.fl_a.shape[0] != st.batch:
            raise ValueError(f"BEMStage: drawn for {self.fl_a.shape[0]} trials, the state has {st.batch}")
        self.v = None                       # inflow solved afresh (cold start) at the next call

    def fluctuation(self, t: float, dt: float) -> np.ndarray:
        """A eta_i(t) (B, n), |eta| <= 1, at t = k dt: read from a block of _CHUNK steps computed at once."""
        k = round(t / dt)
        if not (self._k0 <= k < self._k0 + _CHUNK and dt == self._dt):
            tt = (k + np.arange(_CHUNK)) * dt
            self._eta = (self.fl_a * np.sin(self.fl_w * tt[:, None, None, None] + self.fl_phi)).sum(axis=3)
            self._k0, self._dt = k, dt
        return self._eta[k - self._k0]

    def __call__(self, st: StepState) -> None:
        n, rot, J = self.n, self.rotor, self.rotor.J
        R = st.R
        vb = ((st.v - st.wind)[:, None, :] @ R)[:, 0]                   # R^T (v - w)
        vi = np.concatenate((vb, st.omega), axis=1) @ self.Mv            # (B, 3n) hub airspeeds
        Vc = vi[:, 2 * n:]
        sq = vi[:, :2 * n] * vi[:, :2 * n]
        Vp2 = sq[:, :n] + sq[:, n:]
        Vp = np.sqrt(Vp2)
        Om = st.rotor_omega                                              # >= 0 (the motor stage clips)
        P = rot.tiled(Om.size)
        UT, UT2, aUT, Vca, Vp2a, D = rot.inputs(P, Om.ravel(), Vp.ravel(), Vc.ravel(), Vp2.ravel())
        D += 1e-9
        v = self.v
        if v is None:                                                    # cold start: converge first
            v = rot.initial_inflow(Om.ravel(), self.k_f)
            for _ in range(30):
                v = rot.newton(P, v, rot.evaluate(P, UT, UT2, aUT, Vca, v, False)[0][:, :J], D, Vca, Vp2a)
        for k in range(self.iterations):
            A, QH = rot.evaluate(P, UT, UT2, aUT, Vca, v, k == self.iterations - 1)
            v = rot.newton(P, v, A[:, :J], D, Vca, Vp2a)
        self.v = v
        A, QH = A.reshape(-1, n, J + 2), QH.reshape(-1, n, 2)
        T = A[..., J]
        if self.amp > 0.0 and Vc.min() < 0.0:
            vh2 = np.abs(T) * self.inv_2rhoA + 1e-12
            x1 = Vc / np.sqrt(vh2) + 1.0                                 # 1 + V_c / v_h
            wv = np.maximum(1.0 - x1 * x1 - Vp2 / vh2, 0.0)
            T = T * (wv * self.fluctuation(st.t, st.dt) + 1.0)
        if self.ground:
            T = with_ground_effect(T, rotor_heights(st.p, R, self.rT, self.h_min), self.ge_c)
        iv = 1.0 / (Vp + 1e-12)
        hs, ms = QH[..., 1] * iv, A[..., J + 1] * iv                     # H / V_p, M_r / V_p
        vx, vy = vi[:, :n], vi[:, n:2 * n]
        Z = np.concatenate((T, hs * vx, hs * vy, ms * vx, ms * vy, QH[..., 0]), axis=1)
        Z = (Z.reshape(-1, 6, n) * st.thrust_scale[:, None, :]).reshape(-1, 6 * n)
        W = Z @ self.K
        self.body.add_to(W[:, :3], vb)
        Ts = Z[:, :n]
        st.force_thrust = R[:, :, 2] * Ts.sum(axis=1, keepdims=True)
        out = R @ W.reshape(-1, 2, 3).transpose(0, 2, 1)                  # (B, 3, 2): force, moment
        st.force_aero = out[:, :, 0]
        st.torque = out[:, :, 1]
        st.extra["rotor_thrust"] = Ts
        st.extra["rotor_torque"] = Z[:, 5 * n:]
