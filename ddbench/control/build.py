"""``build_controller``: a registered controller, built the way every flight builds it (``fly``, a task
matrix, ``tune``, the task checks)."""

from __future__ import annotations

from typing import Any

from ddbench import registry
from ddbench.signature import construct


def build_controller(controller: str, gains: str = "spec", params: dict[str, Any] | None = None,
                     has_model: bool = False):
    """Controller ``controller`` of the registry at gain preset ``gains`` with keyword ``params`` (each must be
    a constructor parameter: a one-line UserError otherwise)."""

    cls = registry.controllers.get(controller)
    kw = dict(params or {})
    # offered where the constructor takes them; ``params`` keys must all be accepted.
    # Ĥ = 0 leaves no gravity term in the paper's law (H holds −m g_v): with no model, add the
    # nominal m_v g so that "AC without a model" is a meaningful baseline, not a free fall.
    offered = {"preset": gains, "gravity_feedforward": True if getattr(cls, "uses_model", False) and not has_model
               else None}
    offered = {k: v for k, v in offered.items() if k not in kw}
    return construct(cls, "controller", controller, offered, kw, "parameters")
