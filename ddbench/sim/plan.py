"""How one physics step runs, decided when the simulator is built (and again only when a stage is
replaced or inserted): which stages run in Python, whether the built-in rotor pipeline (inner loop,
motors, aero — linear or BEM) runs as one C call (:mod:`.native_rotor`) or as its numpy stages (the
definition), and whether whole outer periods run inside MuJoCo's loop. Every choice that is not the
fastest carries its reason; a stage replaced by the user that costs the C pipeline warns once.

Each stage is told its path through :meth:`~ddbench.sim.stage.Stage.planned`:

* ``"python-step"`` — called from Python at every physics step;
* ``"c"`` — its equations run inside the C pipeline (its parameters are read at build; ``__call__``
  is not called);
* ``"period-sequence"`` — its ``sequence`` gives the per-step inputs of a whole C period at once
  (and ``__call__`` runs on the periods that must go step by step: a payload event, a crashed trial).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

from ddbench.sim import native_rotor as nr
from ddbench.sim.aero import AeroStage
from ddbench.sim.bem import BEMStage
from ddbench.sim.disturbance import CommandDelayStage, ImpulseStage, ThrustScaleStage, WindStage
from ddbench.sim.inner_loop import InnerLoopStage
from ddbench.sim.motors import MotorStage
from ddbench.sim.stage import Stage, StepState

#: the rotor pipeline: these built-in stages, consecutive, under these names
PIPELINE = (("inner_loop", (InnerLoopStage,)), ("motors", (MotorStage,)), ("aero", (AeroStage, BEMStage)))
#: the stages whose per-step outputs a C period can take stacked ahead (their ``sequence``)
PERIOD_INPUTS = (WindStage, ThrustScaleStage, CommandDelayStage)
_NO_EXT = (*PERIOD_INPUTS, InnerLoopStage, MotorStage, AeroStage, BEMStage)


@dataclass(frozen=True)
class StepPlan:
    before: tuple[Stage, ...]        # Python stages ahead of the C pipeline (all stages when it is off)
    rotor: object | None             # the NativeRotor, or None: the numpy stages
    after: tuple[Stage, ...]         # Python stages after it
    with_ext: bool                   # a stage may set force_ext (impulses, a custom stage)
    apply_in_c: bool                 # nothing after the C call acts: it writes the wrench and the sums
    period: bool                     # whole outer periods inside MuJoCo
    rotor_reason: str | None
    period_reason: str | None
    aero: str                        # "linear", "bem" or the custom aero stage's class
    paths: dict[str, str] = field(default_factory=dict)

    def implementation(self) -> dict:
        """What runs, as recorded in a flight's provenance."""
        return {"rotor": "c" if self.rotor is not None else "numpy", "aero": self.aero,
                "rotor_isa": getattr(self.rotor.lib, "isa", None) if self.rotor is not None else None,
                "period": "c" if self.period else "python", "rotor_reason": self.rotor_reason,
                "period_reason": self.period_reason, "stages": dict(self.paths)}


def _find_pipeline(stages: list[Stage]) -> tuple[int | None, str | None]:
    """(index of the inner loop, None) when the built-in pipeline stages are consecutive, else (None, why)."""
    names = [s.name for s in stages]
    for i in range(len(stages) - 2):
        if all(type(s) in types for s, (_, types) in zip(stages[i:i + 3], PIPELINE)):
            return i, None
    for name, types in PIPELINE:
        if name not in names:
            return None, f"no '{name}' stage"
        s = stages[names.index(name)]
        if type(s) not in types:
            return None, f"stage '{name}' is {type(s).__name__}, not the built-in {types[0].__name__}"
    return None, "a stage sits between inner_loop, motors and aero"


def build_plan(stages: list[Stage], st: StepState, *, native_rotor: bool, native_period: bool,
               blocked_period: str | None, previous: StepPlan | None = None, warn: bool = True,
               stacklevel: int = 2, isa: str = "native") -> StepPlan:
    """The plan for ``stages``; ``isa``: the instruction-set build of the C pipeline
    (:data:`ddbench.accel.build.ISAS`); ``blocked_period``: a reason the model rules the C period out (a cable).
    ``previous``: the plan replaced, whose C pipeline is kept if it drives the same stage objects.
    ``warn``: a one-line warning when the C pipeline is lost to a replaced or inserted stage."""

    aero = next((s for s in stages if s.name == "aero"), None)
    aero_kind = {AeroStage: "linear", BEMStage: "bem"}.get(type(aero), type(aero).__name__ if aero else "none")
    i, reason = _find_pipeline(stages)
    rotor = None
    if not native_rotor:
        reason = "native_rotor=False"
    elif i is not None:
        trio = stages[i:i + 3]
        if st.n_rotors > nr.MAX_ROTORS:
            reason = f"{st.n_rotors} rotors (the C pipeline takes at most {nr.MAX_ROTORS})"
        elif previous is not None and previous.rotor is not None and previous.rotor.matches(*trio):
            rotor = previous.rotor
        elif (lib := nr.load_library(isa)) is None:
            reason = f"no C rotor library: {nr.why_not(isa)}"
        else:
            rotor = nr.NativeRotor(lib, *trio, st)
    if native_rotor and rotor is None and warn:
        warnings.warn(f"simulator: the rotor pipeline runs in numpy, about 2x slower per physics step ({reason})",
                      RuntimeWarning, stacklevel=stacklevel)
    if rotor is None:
        before, after = tuple(stages), ()
    else:
        before, after = tuple(stages[:i]), tuple(stages[i + 3:])
    with_ext = any(type(s) not in _NO_EXT and not (type(s) is ImpulseStage and not s.on) for s in stages)
    apply_in_c = rotor is not None and not with_ext

    def why_no_period() -> str | None:
        if not native_period:
            return "native_period=False"
        if blocked_period:
            return blocked_period
        if rotor is None:
            return f"the rotor pipeline runs in numpy ({reason})"
        if not rotor.has_period:
            return "the rotor library was built without MuJoCo's headers (no control callback)"
        for s in (*before, *after):
            if type(s) is ImpulseStage and s.on:
                return "impulses act between the physics steps (scenario impulses.rate > 0)"
        for s in after:
            if type(s) is not ImpulseStage:
                return f"stage '{s.name}' ({type(s).__name__}) runs after the rotor pipeline at every physics step"
        kinds = [type(s) for s in before]
        for s in before:
            if type(s) not in PERIOD_INPUTS or kinds.count(type(s)) > 1:
                return f"stage '{s.name}' ({type(s).__name__}) runs between the physics steps"
            if type(s) is WindStage and s.model.uses_position:
                return f"the wind ({type(s.model).__name__}) depends on the vehicle's position"
        return None

    period_reason = why_no_period()
    period = period_reason is None
    paths = {}
    for s in stages:
        if rotor is not None and s in rotor.stages:
            paths[s.name] = "c"
        elif period and s in before:
            paths[s.name] = "period-sequence"
        else:
            paths[s.name] = "python-step"
        s.planned(paths[s.name])
    return StepPlan(before, rotor, after, with_ext, apply_in_c, period, reason, period_reason, aero_kind, paths)
