"""The explicit choice between the compiled (``native``) and the plain PyTorch (``eager``) paths.

A :class:`Backend` is chosen once, when a model is built (``backend = "native" | "eager" | "auto"``,
a model config key and ``--backend`` on ``train``, ``eval``, ``fly`` and ``bench``), stored on the
object and written into provenance (:meth:`Backend.record`). Each accelerated *part* (the DDPM's
sampler, its training step) is native or eager:

* ``eager``  — every part runs in PyTorch;
* ``native`` — every part runs native; a part that cannot (no C compiler, a failed build, a GPU
  device, a network the native program does not cover) is a one-line error (UserError, exit 2);
* ``auto``   — native where it can; each part that falls back says so once per process and reason
  in one warning line (``warnings.warn``, RuntimeWarning) — never silently.

``DDBENCH_NATIVE=0`` (:mod:`ddbench.accel.build`) makes every library unavailable, i.e. ``auto``
warns and runs eager, ``native`` is an error. The numbers agree to float rounding either way
(tested: native samples equal eager ones to 1e-4 under the same noise, tape gradients equal autograd's).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from ddbench.accel.build import ISAS, cpu_model
from ddbench.errors import UserError

CHOICES = ("native", "eager", "auto")

#: (what, part, reason) already warned about in this process: "once, never silent"
_warned: set[tuple[str, str, str]] = set()


@dataclass(frozen=True)
class Backend:
    """What was requested and what each part runs: ``parts[name]`` is "native" or "eager";
    ``reasons[name]`` says why a part runs eager although native was requested or allowed."""

    requested: str
    parts: Mapping[str, str]
    reasons: Mapping[str, str] = field(default_factory=dict)
    #: the instruction-set build of the native parts (:data:`ddbench.accel.build.ISAS`)
    isa: str = "native"

    def runs(self, part: str) -> str:
        return self.parts[part]

    def native(self, part: str) -> bool:
        return self.parts.get(part) == "native"

    @property
    def name(self) -> str:
        """"native" when every part is, "eager" when none is, else "mixed"."""
        kinds = set(self.parts.values())
        return kinds.pop() if len(kinds) == 1 else "mixed"

    def record(self) -> dict:
        """The provenance entry: requested, what runs, and why any part fell back."""
        out = {"requested": self.requested, "backend": self.name, **{k: v for k, v in self.parts.items()},
               **({"fallback": dict(self.reasons)} if self.reasons else {})}
        if any(v == "native" for v in self.parts.values()):
            out.update(isa=self.isa, isa_flags=" ".join(ISAS.get(self.isa, [])), cpu=cpu_model())
        return out


def check_choice(requested: str, where: str = "backend") -> str:
    if requested not in CHOICES:
        raise UserError(f"{where}: must be one of {', '.join(CHOICES)} (got {requested!r})")
    return requested


def choose(what: str, requested: str, why_not: Mapping[str, Callable[[], str | None]],
           isa: str = "native") -> Backend:
    """Resolve ``requested`` for the parts of ``what`` (e.g. "ddpm"). ``why_not[part]()`` returns None
    when the part can run native, else the reason it cannot (it may build the library to find out;
    it is not called for ``eager``)."""
    check_choice(requested, f"{what}: backend")
    if requested == "eager":
        return Backend("eager", {p: "eager" for p in why_not}, isa=isa)
    parts, reasons = {}, {}
    for part, probe in why_not.items():
        reason = probe()
        if reason is None:
            parts[part] = "native"
            continue
        if requested == "native":
            raise UserError(f"{what}: backend 'native' requested, but its {part} cannot run native ({reason}); "
                            f"use backend 'auto' or 'eager'")
        parts[part], reasons[part] = "eager", reason
        key = (what, part, reason)
        if key not in _warned:
            _warned.add(key)
            warnings.warn(f"{what}: {part} runs eager, not native: {reason}", RuntimeWarning, stacklevel=3)
    return Backend(requested, parts, reasons, isa=isa)
