"""The inner loop, motors and aerodynamics of one physics step in one C call (``native/rotor.c``).

Why: at B = 1 the three numpy stages cost ≈ 60 µs of a ≈ 77 µs physics step — a few dozen small
numpy operations, each ≈ 1–2 µs of dispatch for a handful of numbers. ``rotor.c`` evaluates the
same equations (:mod:`.inner_loop`, :mod:`.motors`, :mod:`.aero`; its header lists them) in the
same order in double precision, compiled without FMA contraction, so states and forces equal the
numpy stages' to rounding (tested).

:class:`QuadSim` uses it when its stage list still holds the built-in ``inner_loop``, ``motors``
and ``aero`` stages next to each other (a replaced or inserted stage there switches back to the
numpy stages), unless ``DDBENCH_NATIVE=0`` or no C compiler is found. When the aero stage is the
blade-element :class:`~ddbench.sim.bem.BEMStage` (``aero = "bem"``, numpy only) the C call runs the
inner loop and motors with its aerodynamics zeroed (:class:`NoAero`) and the BEM stage follows it
(``NativeRotor.width == 2``).
"""

from __future__ import annotations

import ctypes
import threading
from pathlib import Path

import numpy as np

from ddbench.nativebuild import NativeLibrary
from ddbench.sim.aero import AeroStage
from ddbench.sim.bem import BEMStage
from ddbench.sim.inner_loop import InnerLoopStage
from ddbench.sim.motors import MotorStage
from ddbench.sim.stage import StepState

SOURCE = Path(__file__).with_name("native") / "rotor.c"
ABI_VERSION = 4
MAX_ROTORS = 16

def _setup(lib: ctypes.CDLL) -> None:
    I, P = ctypes.c_int, ctypes.c_void_p
    lib.dd_rotor_step.argtypes = [I, I, P, P, P, I]
    lib.dd_rotor_step.restype = ctypes.c_int
    if hasattr(lib, "dd_rotor_cb"):                    # built with MuJoCo's headers (see rotor.c)
        lib.dd_rotor_period_begin.argtypes = [I, I, I, I, P, P, P, P]
        lib.dd_rotor_period_end.argtypes = [P, I]
        lib.dd_rotor_period_begin.restype = lib.dd_rotor_period_end.restype = I
        lib.control_callback = ctypes.CFUNCTYPE(None, P, P)(("dd_rotor_cb", lib))


def _mujoco_include() -> str:
    import mujoco

    return str(Path(mujoco.__file__).parent / "include")


_LIB = NativeLibrary(SOURCE, "ddrotor", ["-ffp-contract=off"], "dd_rotor_abi_version", ABI_VERSION, _setup,
                     optional=["-DDD_WITH_MUJOCO", f"-I{_mujoco_include()}"])
_PERIOD_LOCK = threading.Lock()         # mjcb_control is one process-wide pointer


def load_library() -> ctypes.CDLL | None:
    """The compiled rotor pipeline (built once into the native cache), or None (see :func:`why_not`)."""
    return _LIB.get()


def why_not() -> str | None:
    """Why :func:`load_library` returned None (None when it loaded or was not tried)."""
    return _LIB.reason()


def _params(inner: InnerLoopStage, motors: MotorStage, aero: AeroStage) -> np.ndarray:
    """The parameter block of ``dd_rotor_step`` (layout in rotor.c)."""
    head = np.concatenate([inner.k2, inner.rate_max, inner.kp, inner.ki_dt, inner.kd_dt, inner.ilim,
                           [inner.t_max, inner.inv_kf, motors.a_up, motors.a_down, motors.w_max, aero.k_f,
                            aero.inv_vloss, float(aero.ground), aero.ge_c, aero.h_min, float(aero.body_drag)],
                           np.broadcast_to(aero.c_body, (3,))]).astype(float)
    assert head.size == 32
    return np.ascontiguousarray(np.concatenate([head, inner.mix_T, inner.mix_M.ravel(), aero.Mv.ravel(),
                                                aero.K.ravel(), aero.rT.ravel()]), dtype=float)


class NoAero:
    """The aerodynamics parameters of ``dd_rotor_step`` set to zero (no thrust, drag or moment): the C
    call then runs only the inner loop and motors, for a numpy aero stage that follows it."""

    def __init__(self, n: int):
        self.k_f = self.inv_vloss = self.ge_c = self.h_min = 0.0
        self.ground = self.body_drag = False
        self.c_body = np.zeros(3)
        self.Mv, self.K, self.rT = np.zeros((6, 3 * n)), np.zeros((3 * n, 6)), np.zeros((3, n))


class NativeRotor:
    """Drives ``dd_rotor_step`` for the stages (inner, motors, aero) on a StepState. ``width``: how many
    of them the C call replaces — 3, or 2 when ``aero`` is a numpy stage run after it (C aero zeroed)."""

    def __init__(self, lib: ctypes.CDLL, inner: InnerLoopStage, motors: MotorStage, aero, st: StepState):
        self.lib, self.stages = lib, (inner, motors, aero)
        self.B, self.n = st.batch, st.n_rotors
        self.width = 3 if type(aero) is AeroStage else 2
        self.P = _params(inner, motors, aero if self.width == 3 else NoAero(self.n))
        self.omega_cmd = np.zeros((self.B, self.n))
        self.force_thrust = np.zeros((self.B, 3))
        self.force_aero = np.zeros((self.B, 3))
        self.torque = np.zeros((self.B, 3))
        self.rotor_thrust = np.zeros((self.B, self.n))
        self.ptr = np.zeros(21, dtype=np.int64)
        self.stride = np.zeros(22, dtype=np.int64)
        self._cache: list = [None] * 21        # the arrays the pointers were taken from
        self._keep: list = [None] * 21         # and what they point into (a copy, if one was needed)
        self._P, self._ptr, self._stride = self.P.ctypes.data, self.ptr.ctypes.data, self.stride.ctypes.data
        self._sstride = np.zeros(22, dtype=np.int64)    # per-physics-step strides of a period's inputs
        self._ids = np.arange(self.B, dtype=np.int32)

    def matches(self, inner, motors, aero) -> bool:
        return self.stages == (inner, motors, aero)

    def _set(self, i: int, a: np.ndarray) -> None:
        """Point slot i at the rows of ``a`` ((B,) or (B, ...) float64, each row contiguous; copied
        otherwise, e.g. a broadcast wind)."""
        src = a
        ok = a.dtype == np.float64 and a.strides[0] != 0 and (a.ndim == 1 or a[0].flags.c_contiguous)
        if not ok:
            if i >= 9:                         # written by the C call: a copy would lose the writes
                raise ValueError(f"native rotor: state array {i} must be float64 with contiguous rows")
            a = np.ascontiguousarray(a, dtype=np.float64)
        self.ptr[i] = a.ctypes.data
        self.stride[i] = a.strides[0] // 8
        self._cache[i] = src
        self._keep[i] = a

    def target(self, xf: np.ndarray, xm: np.ndarray, sum_t: np.ndarray, sum_a: np.ndarray) -> None:
        """Where ``__call__(st, apply=True)`` writes the wrench (MuJoCo's xfrc_applied force and torque
        rows) and accumulates F_thrust and F_aero; all (B, 3) with contiguous rows."""
        for i, a in zip(range(17, 21), (xf, xm, sum_t, sum_a)):
            if self._cache[i] is not a:
                self._set(i, a)                # written to: must not need a copy (_set raises)

    @property
    def has_period(self) -> bool:
        """Whether the library can run a whole outer period inside MuJoCo (:meth:`period`)."""
        return hasattr(self.lib, "control_callback")

    def period(self, mj, st: StepState, inputs: dict[int, np.ndarray], nsub: int, stage: int) -> None:
        """``nsub`` physics steps of every trial in one ``mj.step(nstep=nsub)`` call, this pipeline
        running inside MuJoCo as its control callback (rotor.c) and applying the wrench itself.

        ``inputs`` maps the per-step input slots (1 cmd_q, 2 cmd_thrust, 5 wind, 8 thrust_scale) to
        stacks (nsub, B, …) or (1, B, …) (the same at every step). The caller checked that nothing
        else acts between the steps: no other stage, impulse, payload event or crash, and no other
        control callback installed. Requires the model's userdata[0] to hold each trial's index."""
        import mujoco

        inner = self.stages[0]
        for i, a in ((9, inner.integ), (10, inner.w_prev), (11, st.rotor_omega), (12, self.omega_cmd),
                     (13, self.force_thrust), (14, self.force_aero), (15, self.torque), (16, self.rotor_thrust)):
            if self._cache[i] is not a:
                self._set(i, a)
        sstride = self._sstride
        for i, a in inputs.items():
            self._set(i, a[0])
            self._cache[i] = None              # a temporary: re-point at the next step-by-step call
            sstride[i] = a.strides[0] // 8 if a.shape[0] > 1 else 0
        ts = inputs[8][0]
        self.stride[21] = 1 if ts.ndim > 1 and ts.shape[1] > 1 else 0
        lib = self.lib
        with _PERIOD_LOCK:
            if mujoco.get_mjcb_control() is not None:
                raise RuntimeError("native rotor: another MuJoCo control callback is installed")
            rc = lib.dd_rotor_period_begin(self.B, self.n, nsub, 1, self._P, self._ptr, self._stride,
                                           sstride.ctypes.data)
            if rc:
                raise RuntimeError(f"native rotor: period set-up failed (code {rc})")
            mujoco.set_mjcb_control(lib.control_callback)
            try:
                mj.step(nstep=nsub, stage=stage)
            finally:
                mujoco.set_mjcb_control(None)
                rc = lib.dd_rotor_period_end(self._ids.ctypes.data, self.B)
        sstride[:] = 0
        if rc:
            raise RuntimeError(f"native rotor: the physics steps inside MuJoCo went wrong (code {rc})")
        self._publish(st)

    def __call__(self, st: StepState, apply: bool = False) -> None:
        inner = self.stages[0]
        ts = st.thrust_scale
        arrays = (st.q, st.cmd_q, st.cmd_thrust, st.omega, st.v, st.wind, st.p, st.R, ts, inner.integ, inner.w_prev,
                  st.rotor_omega, self.omega_cmd, self.force_thrust, self.force_aero, self.torque, self.rotor_thrust)
        cache = self._cache
        for i, a in enumerate(arrays):
            if cache[i] is not a:
                self._set(i, a)
        self.stride[21] = 1 if ts.ndim > 1 and ts.shape[1] > 1 else 0
        rc = self.lib.dd_rotor_step(self.B, self.n, self._P, self._ptr, self._stride, 1 if apply else 0)
        if rc:
            raise RuntimeError(f"native rotor pipeline failed (code {rc})")
        self._publish(st)

    def _publish(self, st: StepState) -> None:
        """Point the step state's outputs at the arrays the C code wrote."""
        st.omega_cmd = self.omega_cmd
        st.force_thrust = self.force_thrust
        st.force_aero = self.force_aero
        st.torque = self.torque
        st.extra["rotor_thrust"] = self.rotor_thrust


def fused_for(stages: list, st: StepState, current: NativeRotor | None) -> tuple[int, NativeRotor] | None:
    """(index of the inner-loop stage, a NativeRotor) when ``stages`` holds the built-in inner loop,
    motors and aero (linear, or BEM: then the C call covers the first two) stages consecutively and
    the library is available; else None."""
    for i in range(len(stages) - 2):
        a, b, c = stages[i:i + 3]
        if type(a) is InnerLoopStage and type(b) is MotorStage and type(c) in (AeroStage, BEMStage):
            if current is not None and current.matches(a, b, c):
                return i, current
            if st.n_rotors > MAX_ROTORS:
                return None
            lib = load_library()
            return (i, NativeRotor(lib, a, b, c, st)) if lib is not None else None
    return None
