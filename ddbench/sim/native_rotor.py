"""The inner loop, motors and aerodynamics of one physics step in one C call (``native/rotor.c``).

Why: at B = 1 the three numpy stages cost ≈ 60 µs of a ≈ 77 µs physics step with the linear laws —
a few dozen small numpy operations, each ≈ 1–2 µs of dispatch for a handful of numbers — and the
blade-element stage another ≈ 80 such operations. ``rotor.c`` evaluates the equations of the numpy
stages (:mod:`.inner_loop`, :mod:`.motors`, :mod:`.aero` or :mod:`.bem`; its header lists them) in
the same order in double precision, compiled without FMA contraction; its parameters are read from
the numpy stage objects (one definition), and it is tested against them (linear: equal to rounding;
BEM: to 1e-12 over a flight — numpy's matrix products sum in another order).

The arrays are passed as named fields of a C struct (:class:`IO`, ``dd_rotor_io``), each a
(base, row stride, per-step stride) triple, and the parameters as :class:`Params` /
:class:`BemParams` (``dd_rotor_params``, ``dd_bem_params``). :mod:`.plan` decides at construction
whether the simulator uses it.
"""

from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from ddbench.accel.build import NativeLibrary
from ddbench.sim.bem import BEMStage
from ddbench.sim.stage import StepState

SOURCE = Path(__file__).with_name("native") / "rotor.c"
ABI_VERSION = 6
MAX_ROTORS = 16

_D, _I32, _I64, _P = ctypes.c_double, ctypes.c_int32, ctypes.c_int64, ctypes.c_void_p


class Arr(ctypes.Structure):
    """``dd_arr``: row of trial b at physics step s at base + b*stride + s*step (doubles)."""
    _fields_ = [("base", _P), ("stride", _I64), ("step", _I64)]


class BemParams(ctypes.Structure):
    """``dd_bem_params``: the blade-element rotor of :class:`~ddbench.sim.bem.BEMStage`."""
    _fields_ = [("J", _I32), ("M", _I32), ("n_table", _I32), ("iterations", _I32), ("cold_iterations", _I32),
                ("_pad", _I32), *((k, _D) for k in ("cl_max", "cd0", "cd_k", "eps2", "dv_max", "amp", "inv_2rhoA",
                                                     "two_rhoA")),
                *((k, _P) for k in ("r", "s", "a_sin", "a_cos", "kq", "c4", "cD", "w", "K", "S_h", "H_h"))]


class Params(ctypes.Structure):
    """``dd_rotor_params``: inner loop, motors and linear aero constants; ``bp`` NULL for the linear laws."""
    _fields_ = [("n", _I32), ("bem", _I32), ("ground", _I32), ("body_drag", _I32), ("body_linear", _I32),
                ("_pad", _I32),
                *((k, _D * 3) for k in ("k2", "rate_max", "kp", "ki_dt", "kd_dt", "ilim")),
                *((k, _D) for k in ("t_max", "inv_kf", "a_up", "a_down", "w_max", "k_f", "inv_vloss", "ge_c", "h_min")),
                ("c_body", _D * 3), ("c_lin", _D * 3), ("f_off", _D * 3), *((k, _P) for k in ("mix_T", "mix_M", "Mv", "K", "rT")),
                ("bp", ctypes.POINTER(BemParams))]


#: the per-step inputs (a period stacks them), the StepState arrays read, the rotor state and the outputs
STEP_INPUTS = ("cmd_q", "cmd_thrust", "wind", "thrust_scale", "eta")
STATE_INPUTS = ("q", "omega", "v", "p", "R")
ROTOR_STATE = ("integ", "w_prev", "rotor_omega", "inflow", "inflow_ok")
OUTPUTS = ("omega_cmd", "force_thrust", "force_aero", "torque", "rotor_thrust", "rotor_torque")
WRENCH = ("xfrc_force", "xfrc_torque", "sum_thrust", "sum_other")
#: the StepState arrays a call reads: the state, and with the per-step inputs
_STATE = ("q", "omega", "v", "p", "R", "rotor_omega")
_STATE_AND_INPUTS = (*_STATE, "cmd_q", "cmd_thrust", "wind", "thrust_scale")


class IO(ctypes.Structure):
    """``dd_rotor_io``: every array of one call, by name (the order of rotor.c's struct)."""
    _fields_ = [(k, Arr) for k in ("q", "cmd_q", "cmd_thrust", "omega", "v", "wind", "p", "R", "thrust_scale", "eta",
                                   *ROTOR_STATE, *OUTPUTS, *WRENCH)] + [("ts_per_rotor", _I32), ("apply", _I32)]


@dataclass
class PeriodInputs:
    """The per-step inputs of one outer period, each stacked (nsub, B, …) or (1, B, …) (the same at every
    step), as the stages ahead of the rotor pipeline would set them (their ``sequence`` methods)."""
    cmd_q: np.ndarray
    cmd_thrust: np.ndarray
    wind: np.ndarray
    thrust_scale: np.ndarray
    eta: np.ndarray


def _setup(lib: ctypes.CDLL) -> None:
    I, P = ctypes.c_int, ctypes.c_void_p
    lib.dd_rotor_step.argtypes = [I, P, P]
    lib.dd_rotor_step.restype = I
    if hasattr(lib, "dd_rotor_cb"):                    # built with MuJoCo's headers (see rotor.c)
        lib.dd_rotor_period_begin.argtypes = [I, I, I, P, P]
        lib.dd_rotor_period_end.argtypes = [P, I]
        lib.dd_rotor_period_begin.restype = lib.dd_rotor_period_end.restype = I
        lib.control_callback = ctypes.CFUNCTYPE(None, P, P)(("dd_rotor_cb", lib))


def _mujoco_include() -> str:
    return str(Path(mujoco.__file__).parent / "include")


_LIB = NativeLibrary(SOURCE, "ddrotor", ["-ffp-contract=off"], "dd_rotor_abi_version", ABI_VERSION, _setup,
                     optional=["-DDD_WITH_MUJOCO", f"-I{_mujoco_include()}"])
_PERIOD_LOCK = threading.Lock()         # mjcb_control is one process-wide pointer


def load_library(isa: str = "native") -> ctypes.CDLL | None:
    """The rotor pipeline compiled for the instruction-set build ``isa`` (:data:`ddbench.accel.build.ISAS`;
    built once into the native cache), or None (see :func:`why_not`)."""
    return _LIB.get(isa)


def why_not(isa: str = "native") -> str | None:
    """Why :func:`load_library` returned None for ``isa`` (None when it loaded or was not tried)."""
    return _LIB.reason(isa)


def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


class NativeRotor:
    """Drives ``dd_rotor_step`` for the built-in stages (inner, motors, aero) on a StepState; ``aero`` is
    an :class:`~ddbench.sim.aero.AeroStage` or a :class:`~ddbench.sim.bem.BEMStage`."""

    def __init__(self, lib: ctypes.CDLL, inner, motors, aero, st: StepState):
        self.lib, self.stages = lib, (inner, motors, aero)
        B, n = self.B, self.n = st.batch, st.n_rotors
        self.bem = aero if isinstance(aero, BEMStage) else None
        keep = self._keep_params = []                   # arrays the parameter pointers point into

        def ptr(a):
            a = _c(a)
            keep.append(a)
            return a.ctypes.data

        P = self.params = Params(n=n, bem=int(self.bem is not None), ground=int(aero.ground),
                                 body_drag=int(aero.body.body_drag), body_linear=int(aero.body.linear), t_max=inner.t_max, inv_kf=inner.inv_kf,
                                 a_up=motors.a_up, a_down=motors.a_down, w_max=motors.w_max, k_f=aero.k_f,
                                 inv_vloss=getattr(aero, "inv_vloss", 0.0), ge_c=aero.ge_c, h_min=aero.h_min)
        for k in ("k2", "rate_max", "kp", "ki_dt", "kd_dt", "ilim"):
            setattr(P, k, (_D * 3)(*np.broadcast_to(getattr(inner, k), (3,))))
        P.c_body = (_D * 3)(*np.broadcast_to(aero.body.c_body, (3,)))
        P.c_lin = (_D * 3)(*np.broadcast_to(aero.body.c_lin, (3,)))
        P.f_off = (_D * 3)(*np.broadcast_to(aero.body.f_offset, (3,)))
        P.mix_T, P.mix_M, P.Mv, P.rT = ptr(inner.mix_T), ptr(inner.mix_M), ptr(aero.Mv), ptr(aero.rT)
        P.K = ptr(aero.K)
        self.io = io = IO()
        self._bound: dict[str, object] = {}
        self.omega_cmd, self.force_thrust, self.force_aero, self.torque = (np.zeros((B, k)) for k in (n, 3, 3, 3))
        self.rotor_thrust, self.rotor_torque = np.zeros((B, n)), np.zeros((B, n))
        self.inflow_ok = np.zeros(B)
        if self.bem is not None:
            rot, bem = self.bem.rotor, self.bem
            J = rot.J
            self.bp = BemParams(J=J, M=rot.M, n_table=len(rot.S_h), iterations=bem.iterations, cold_iterations=30,
                                cl_max=rot.cl_max, cd0=rot.cd0, cd_k=rot.cd_k, eps2=1e-6, dv_max=3.0, amp=bem.amp,
                                inv_2rhoA=bem.inv_2rhoA, two_rhoA=2.0 * rot.rho * rot.area)
            for k, a in (("r", rot.r), ("s", rot.s), ("a_sin", rot.a_sin), ("a_cos", rot.a_cos), ("kq", rot.kq),
                         ("c4", rot.c4),
                         ("cD", rot.cD), ("w", rot.w), ("K", bem.K), ("S_h", rot.S_h), ("H_h", rot.H_h)):
                setattr(self.bp, k, ptr(a))
            P.bp = ctypes.pointer(self.bp)
            self.inflow = np.zeros((B, n * J))
            self._inflow_view = self.inflow.reshape(B * n, J)        # BEMStage.v, as the C call updates it
            self._eta0 = np.zeros((B, n))
        else:
            self.inflow = np.zeros((B, 1))
            self._eta0 = np.zeros((B, 1))
        for k in ("omega_cmd", "force_thrust", "force_aero", "torque", "rotor_thrust", "rotor_torque", "inflow",
                  "inflow_ok"):
            self._bind(k, getattr(self, k))
        self._bind("eta", self._eta0)
        self._P, self._io = ctypes.byref(P), ctypes.byref(io)
        self._ids = np.arange(B, dtype=np.int32)
        self._ids_ptr = self._ids.ctypes.data
        #: per-step input buffers of :meth:`period`, (capacity, B, …) each, grown on demand
        self._period_buffers: dict[str, np.ndarray] = {}

    def matches(self, inner, motors, aero) -> bool:
        return self.stages == (inner, motors, aero)

    def _bind(self, name: str, a: np.ndarray, step: int = 0) -> None:
        """Point field ``name`` at the rows of ``a`` ((B,) or (B, ...) float64, each row contiguous; copied
        otherwise, e.g. a broadcast wind — but not an array the call writes)."""
        src = a
        if not (a.dtype == np.float64 and a.strides[0] != 0 and (a.ndim == 1 or a[0].flags.c_contiguous)):
            if name not in STEP_INPUTS and name not in STATE_INPUTS:
                raise ValueError(f"native rotor: {name} must be float64 with contiguous rows")
            a = _c(a)
        f = getattr(self.io, name)
        f.base, f.stride, f.step = a.ctypes.data, a.strides[0] // 8, step
        self._bound[name] = (src, a)

    def _bind_state(self, st: StepState, inputs: bool = True) -> None:
        """Point the call at the step state's arrays (re-binding only those replaced since the last
        call); ``inputs=False`` leaves the per-step inputs to the caller (:meth:`period`)."""
        bound = self._bound
        inner = self.stages[0]
        for k in (_STATE_AND_INPUTS if inputs else _STATE):
            a = getattr(st, k)
            if bound.get(k, (None,))[0] is not a:
                self._bind(k, a)
        for k in ("integ", "w_prev"):
            a = getattr(inner, k)
            if bound.get(k, (None,))[0] is not a:
                self._bind(k, a)
        ts = st.thrust_scale
        self.io.ts_per_rotor = int(ts.ndim > 1 and ts.shape[1] > 1)
        if self.bem is not None:
            bem = self.bem
            if bem.v is not self._inflow_view:                 # reset (None: cold start) or solved by numpy
                if bem.v is None:
                    self.inflow_ok[:] = 0.0
                else:
                    self.inflow[:] = bem.v.reshape(self.B, -1)
                    self.inflow_ok[:] = 1.0
                bem.v = self._inflow_view
            if bem.amp > 0.0:
                self._bind("eta", bem.fluctuation(st.t, st.dt))

    def target(self, xf: np.ndarray, xm: np.ndarray, sum_t: np.ndarray, sum_a: np.ndarray) -> None:
        """Where a call with ``apply`` writes the wrench (MuJoCo's xfrc_applied force and torque rows) and
        accumulates F_thrust and F_aero; all (B, 3) with contiguous rows."""
        for k, a in zip(WRENCH, (xf, xm, sum_t, sum_a)):
            if self._bound.get(k, (None,))[0] is not a:
                self._bind(k, a)

    @property
    def has_period(self) -> bool:
        """Whether the library can run a whole outer period inside MuJoCo (:meth:`period`)."""
        return hasattr(self.lib, "control_callback")

    def __call__(self, st: StepState, apply: bool = False) -> None:
        self._bind_state(st)
        self.io.apply = int(apply)
        rc = self.lib.dd_rotor_step(self.B, self._P, self._io)
        if rc:
            raise RuntimeError(f"native rotor pipeline failed (code {rc})")
        self._publish(st)

    def period(self, mj, st: StepState, inputs: PeriodInputs, nsub: int, stage: int) -> None:
        """``nsub`` physics steps of every trial in one ``mj.step(nstep=nsub)`` call, this pipeline
        running inside MuJoCo as its control callback (rotor.c) and applying the wrench itself.

        The caller (:class:`~ddbench.sim.sim.QuadSim`, on its plan) checked that nothing else acts
        between the steps: no other stage, impulse, payload event or crash, and no other control
        callback installed. Requires the model's userdata[0] to hold each trial's index."""

        self._bind_state(st, inputs=False)
        io, bound, bufs = self.io, self._bound, self._period_buffers
        for k in STEP_INPUTS:                # copied into buffers bound once (a pointer costs more than a copy)
            a = getattr(inputs, k)
            m = a.shape[0]
            buf = bufs.get(k)
            if buf is None or buf.shape[1:] != a.shape[1:] or buf.shape[0] < m:
                buf = bufs[k] = np.empty((max(m, 32),) + a.shape[1:])
            buf[:m] = a
            if bound.get(k, (None,))[0] is not buf:
                self._bind(k, buf[0])
                bound[k] = (buf, buf)
            getattr(io, k).step = buf.strides[0] // 8 if m > 1 else 0
        ts = inputs.thrust_scale[0]
        io.ts_per_rotor = int(ts.ndim > 1 and ts.shape[1] > 1)
        lib = self.lib
        with _PERIOD_LOCK:
            if mujoco.get_mjcb_control() is not None:
                raise RuntimeError("native rotor: another MuJoCo control callback is installed")
            rc = lib.dd_rotor_period_begin(self.B, nsub, 1, self._P, self._io)
            if rc:
                raise RuntimeError(f"native rotor: period set-up failed (code {rc})")
            mujoco.set_mjcb_control(lib.control_callback)
            try:
                mj.step(nstep=nsub, stage=stage)
            finally:
                mujoco.set_mjcb_control(None)
                rc = lib.dd_rotor_period_end(self._ids_ptr, self.B)
        for k in STEP_INPUTS:
            getattr(self.io, k).step = 0
        if rc:
            raise RuntimeError(f"native rotor: the physics steps inside MuJoCo went wrong (code {rc})")
        self._publish(st)

    def eta_sequence(self, times: np.ndarray, st: StepState) -> np.ndarray:
        """The VRS fluctuation inputs of the physics steps at ``times``, (len, B, n) or (1, B, …) when none."""
        bem = self.bem
        if bem is None or bem.amp == 0.0:
            return self._eta0[None]
        return np.stack([bem.fluctuation(float(t), st.dt) for t in times])

    def _publish(self, st: StepState) -> None:
        """Point the step state's outputs at the arrays the C code wrote."""
        st.omega_cmd = self.omega_cmd
        st.force_thrust = self.force_thrust
        st.force_aero = self.force_aero
        st.torque = self.torque
        st.extra["rotor_thrust"] = self.rotor_thrust
        if self.bem is not None:
            st.extra["rotor_torque"] = self.rotor_torque
