"""What ``ddbench list`` shows: every registry of :mod:`ddbench.registry` (models, controllers, trajectories,
winds, vehicles, scenarios), built-ins and plugins alike, with the plugins that cannot be imported marked."""

from __future__ import annotations

from ddbench import registry
from ddbench.errors import UserError


def listing(kind: str = "all") -> dict[str, list[str]]:
    if kind != "all" and kind not in registry.ALL:
        raise UserError(f"unknown list kind '{kind}'; expected one of: all, {', '.join(registry.ALL)}")
    out = {k: r.names() for k, r in registry.ALL.items() if kind in ("all", k)}
    broken = {k: r.broken() for k, r in registry.ALL.items() if k in out and r.broken()}
    if broken:  # plugins that cannot be imported: listed, with the one-line reason
        out["broken"] = broken
    return out


def format_listing(out: dict) -> str:
    """The human form of :func:`listing`: one line per kind, broken components marked."""
    broken = out.get("broken", {})
    lines = []
    for k, names in out.items():
        if k == "broken":
            continue
        lines.append(f"{k}: " + ", ".join(f"{n} [broken: {broken[k][n]}]" if n in broken.get(k, {}) else n
                                          for n in names))
    return "\n".join(lines)
