"""The per-physics-step pipeline: a list of named stages acting on one shared :class:`StepState`.

Each stage reads and writes arrays of the state in place; the simulator then applies
``force_thrust + force_aero + force_ext`` and ``torque`` (world frame, at the CoM) through MuJoCo's
``xfrc_applied``. Stages can be replaced or inserted by name (``QuadSim.replace_stage``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class StepState:
    """Batched physics-step state (B trials). World ENU, body FLU, SI units."""

    batch: int
    n_rotors: int
    dt: float
    t: float = 0.0
    p: np.ndarray = None          # (B, 3) position, m
    v: np.ndarray = None          # (B, 3) velocity, m/s (world)
    R: np.ndarray = None          # (B, 3, 3) body -> world
    q: np.ndarray = None          # (B, 4) quaternion (w, x, y, z)
    omega: np.ndarray = None      # (B, 3) body rate, rad/s
    wind: np.ndarray = None       # (B, 3) air velocity, m/s
    cmd_thrust: np.ndarray = None  # (B,) collective thrust command reaching the inner loop, N
    cmd_q: np.ndarray = None      # (B, 4) attitude command reaching the inner loop
    omega_cmd: np.ndarray = None  # (B, n) rotor speed commands, rad/s
    rotor_omega: np.ndarray = None  # (B, n) rotor speeds, rad/s
    thrust_scale: np.ndarray = None  # (B,) or (B, n) true thrust / nominal k_f w^2 (health, density, battery)
    force_thrust: np.ndarray = None  # (B, 3) rotor thrust force, world N
    force_aero: np.ndarray = None    # (B, 3) rotor drag + body drag, world N
    force_ext: np.ndarray = None     # (B, 3) external disturbance forces (impulses), world N
    torque: np.ndarray = None        # (B, 3) total torque about the CoM, world N m
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        B, n = self.batch, self.n_rotors
        z3 = lambda: np.zeros((B, 3))
        self.p, self.v, self.omega, self.wind = z3(), z3(), z3(), z3()
        self.R = np.broadcast_to(np.eye(3), (B, 3, 3)).copy()
        self.q = np.tile([1.0, 0, 0, 0], (B, 1))
        self.cmd_thrust = np.zeros(B)
        self.cmd_q = np.tile([1.0, 0, 0, 0], (B, 1))
        self.omega_cmd = np.zeros((B, n))
        self.rotor_omega = np.zeros((B, n))
        self.thrust_scale = np.ones((B, 1))
        self.force_thrust, self.force_aero, self.force_ext, self.torque = z3(), z3(), z3(), z3()


class Stage:
    """A named step of the physics pipeline. ``reset`` at the start of a flight, ``__call__`` each step.

    The simulator tells every stage how it will run when it builds its plan (:mod:`.plan`), through
    :meth:`planned`: ``"python-step"`` (``__call__`` at every physics step; every custom stage),
    ``"c"`` (a built-in stage whose equations run in the C rotor pipeline) or ``"period-sequence"``
    (a built-in stage evaluated ahead for a whole C period)."""

    name: str = "stage"
    path: str | None = None

    def planned(self, path: str) -> None:
        """Told by the simulator how this stage runs (see the class docstring); override to react."""
        self.path = path

    def reset(self, st: StepState, rngs) -> None:
        pass

    def __call__(self, st: StepState) -> None:
        raise NotImplementedError
