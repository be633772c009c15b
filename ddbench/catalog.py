"""What ``ddbench list`` shows: registered models, controllers, trajectories, winds, vehicles, scenarios."""

from __future__ import annotations

from pathlib import Path

from ddbench import registry
from ddbench.errors import UserError

_HERE = Path(__file__).resolve().parent


def vehicle_names() -> list[str]:
    return sorted(p.stem for p in (_HERE / "sim" / "vehicles").glob("*.toml"))


def scenario_names() -> list[str]:
    return sorted(p.stem for p in (_HERE / "scenarios").glob("*.toml"))


def listing(kind: str = "all") -> dict[str, list[str]]:
    kinds = {
        "models": lambda: registry.models.names(),
        "controllers": lambda: registry.controllers.names(),
        "trajectories": _trajectory_names,
        "winds": _wind_names,
        "vehicles": vehicle_names,
        "scenarios": scenario_names,
    }
    if kind == "all":
        return {k: f() for k, f in kinds.items()}
    if kind not in kinds:
        raise UserError(f"unknown list kind '{kind}'; expected one of: all, {', '.join(kinds)}")
    return {kind: kinds[kind]()}


def _trajectory_names() -> list[str]:
    try:
        from ddbench.trajectories import names
    except ImportError:
        return registry.trajectories.names()
    return sorted(set(names()) | set(registry.trajectories.names()))


def _wind_names() -> list[str]:
    try:
        from ddbench.sim.wind import wind_names
    except ImportError:
        return registry.winds.names()
    return sorted(set(wind_names()) | set(registry.winds.names()))
