"""Named inline definitions a task or a collect spec may carry: ``[define.trajectory.NAME]`` and
``[define.wind.NAME]`` and ``[define.vehicle.NAME]``.

A definition is a table (a trajectory of :mod:`ddbench.trajectories.parametric`, a wind spec of
:func:`ddbench.sim.wind.make_wind`) or the path of a TOML file holding one (relative to the file that
names it). Files are read when the task is loaded, so every flight condition carries the table itself
(``FlightSpec.trajectory_spec`` / ``wind_spec`` / ``vehicle_spec``): a condition id hashes the content, a run is
reproducible from its records, and a moved file cannot change a stored result. Names are then used
wherever a built-in name is (matrix blocks, collect specs); a definition may not reuse a built-in name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field

from ddbench import registry
from ddbench.config import StrictModel, read_toml
from ddbench.errors import ConfigError, UserError
from ddbench.sim.vehicle import vehicle_from_table
from ddbench.sim.wind import make_wind
from ddbench.trajectories.parametric import check_spec


class Definitions(StrictModel):
    """``trajectory``: name -> trajectory table; ``wind``: name -> wind table (each validated on load)."""

    trajectory: dict[str, dict[str, Any]] = Field(default_factory=dict)
    wind: dict[str, dict[str, Any]] = Field(default_factory=dict)
    #: name -> vehicle table (the keys of a vehicle file; ``extends`` a built-in or a file)
    vehicle: dict[str, dict[str, Any]] = Field(default_factory=dict)

    def trajectory_spec(self, name: str) -> dict[str, Any] | None:
        return self.trajectory.get(name)

    def wind_spec(self, name: str) -> dict[str, Any] | None:
        return self.wind.get(name)

    def vehicle_spec(self, name: str) -> dict[str, Any] | None:
        return self.vehicle.get(name)

    def merged(self, other: "Definitions") -> "Definitions":
        """These definitions with ``other``'s added (``other`` wins on a shared name)."""
        return Definitions(trajectory={**self.trajectory, **other.trajectory}, wind={**self.wind, **other.wind},
                           vehicle={**self.vehicle, **other.vehicle})


def read_definitions(raw: Any, base_dir: Path, source: str) -> dict[str, Any]:
    """The raw ``define`` table with every file path (a string) replaced by the table in that file."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: define: expected a table with 'trajectory', 'wind' and/or 'vehicle' tables")
    out: dict[str, Any] = {}
    for kind, entries in raw.items():
        if not isinstance(entries, dict):
            out[kind] = entries              # the model's validation names the problem
            continue
        out[kind] = {}
        for name, val in entries.items():
            if isinstance(val, str):
                path = Path(val) if Path(val).is_absolute() else base_dir / val
                if not path.is_file():
                    raise ConfigError(f"{source}: define.{kind}.{name}: {val}: no such file "
                                      f"(expected a {kind} table or a TOML file holding one)")
                val = read_toml(path)
            if isinstance(val, dict) and "type" not in val and val and all(isinstance(v, dict) for v in val.values()):
                raise ConfigError(f"{source}: define.{kind}.{name}: holds only tables ({', '.join(val)}); a name "
                                  f"with a dot needs quotes: [define.{kind}.\"{name}.{next(iter(val))}\"]")
            out[kind][name] = val
    return out


def check_definitions(defs: Definitions, source: str) -> None:
    """Each definition builds (one line naming ``define.<kind>.<name>.<key>`` otherwise) and none shadows
    a built-in name."""

    builtin_traj = set(registry.trajectories.names()) | {"primitives", "complex"}
    for name, spec in defs.trajectory.items():
        if name in builtin_traj:
            raise ConfigError(f"{source}: define.trajectory.{name}: shadows a built-in trajectory; choose another name")
        check_spec(spec, f"{source}: define.trajectory.{name}")

    for name, spec in defs.vehicle.items():
        if name in registry.vehicles:
            raise ConfigError(f"{source}: define.vehicle.{name}: shadows a built-in vehicle; choose another name")
        vehicle_from_table(spec, f"{source}: define.vehicle.{name}")
    for name, spec in defs.wind.items():
        if name in registry.winds:
            raise ConfigError(f"{source}: define.wind.{name}: shadows a built-in wind; choose another name")
        try:
            make_wind(spec, f"{source}: define.wind.{name}")
        except UserError as e:
            raise ConfigError(str(e)) from None
