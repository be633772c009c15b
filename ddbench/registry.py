"""Registries of named components: one :class:`Registry` per kind (models, controllers, trajectories,
winds, vehicles, scenarios), one mechanism for all of them, and ``ddbench list`` reads them (:mod:`ddbench.catalog`).

A registry's names come from three sources, looked up in this order:

1. **Built-ins** given as data (trajectories, wind presets, vehicle and scenario files): a
   ``"module:function"`` that returns ``{name: object}``, imported the first time a name is asked for
   (the registry sits below the modules that define them, so it names them rather than importing them).
2. Components added at run time with :meth:`Registry.register` (tests, notebooks).
3. Python **entry points** of the registry's group. ddbench's own models and controllers register
   through them, in its own pyproject.toml, exactly as a plugin does.

A third-party package adds a model by declaring, in its own pyproject.toml::

    [project.entry-points."ddbench.models"]
    my-model = "my_pkg.module:MyResidualModel"

and the name is then usable everywhere (``train``, ``eval``, task files) exactly like the built-ins,
which register through the same groups in ddbench's own pyproject.toml. ``register()`` adds an
entry at run time (tests, notebooks).

The entry-point name is the component's name. A class that carries a ``name`` attribute (models:
it is written into checkpoints and looked up again on load) must carry that same name; a mismatch is
refused when the entry point is loaded, with an error naming both. An entry point that cannot be
imported is *broken*: ``ddbench list`` shows it with its one-line reason, and any use of it (task
validation, ``train``, ``eval``) is a one-line :class:`~ddbench.errors.UserError` (exit 2).
"""

from __future__ import annotations

import importlib
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

from ddbench.errors import ConfigError, UserError
from ddbench.plugins import component_info


class Registry:
    def __init__(self, group: str, kind: str, builtins: str | None = None):
        """``group``: the entry-point group; ``kind``: the word in messages; ``builtins``: ``"module:function"``
        returning the built-in ``{name: object}`` (or None: built-ins are entry points too)."""
        self.group = group
        self.kind = kind
        self._builtins_spec = builtins
        self._builtins: dict[str, Any] | None = None
        self._eps: dict[str, metadata.EntryPoint] | None = None
        self._runtime: dict[str, Any] = {}
        self._loaded: dict[str, Any] = {}
        self._broken: dict[str, str] = {}

    def builtins(self) -> dict[str, Any]:
        """The built-in ``{name: object}`` given as data (empty for a registry without them)."""
        if self._builtins is None:
            if self._builtins_spec is None:
                self._builtins = {}
            else:
                module, _, func = self._builtins_spec.partition(":")
                self._builtins = dict(getattr(importlib.import_module(module), func)())
        return self._builtins

    def is_builtin(self, name: str) -> bool:
        return name in self.builtins()

    def _entry_points(self) -> dict[str, metadata.EntryPoint]:
        if self._eps is None:
            self._eps = {ep.name: ep for ep in metadata.entry_points(group=self.group)}
        return self._eps

    def names(self) -> list[str]:
        return sorted(set(self.builtins()) | set(self._entry_points()) | set(self._runtime))

    def register(self, name: str, obj: Any) -> Any:
        if self.is_builtin(name):
            raise UserError(f"{self.kind} '{name}' is built in: register it under another name")
        self._check_name(name, obj, "register()")
        self._runtime[name] = obj
        self._loaded.pop(name, None)
        self._broken.pop(name, None)
        return obj

    def unregister(self, name: str) -> None:
        self._runtime.pop(name, None)
        self._loaded.pop(name, None)
        self._broken.pop(name, None)

    def _check_name(self, name: str, obj: Any, where: str) -> None:
        own = getattr(obj, "name", None) if isinstance(obj, type) else None
        if isinstance(own, str) and own != name:
            raise UserError(f"{self.kind} '{name}' ({where}) is class {obj.__module__}.{obj.__qualname__} whose "
                            f"name is '{own}': the class's name must equal the registered name (set "
                            f"name = '{name}' in the class or register it as '{own}')")

    def broken(self) -> dict[str, str]:
        """name -> one-line reason, for every entry point that cannot be loaded (loads them all)."""
        for name in self._entry_points():
            if name not in self._runtime and name not in self._loaded and name not in self._broken:
                try:
                    self.get(name)
                except UserError:
                    pass
        return {n: r for n, r in sorted(self._broken.items()) if n not in self._runtime}

    def info(self, name: str) -> dict[str, Any]:
        """Distribution, version and source hash of the component (see :mod:`ddbench.plugins`)."""

        obj = self.get(name)
        ep = None if self.is_builtin(name) or name in self._runtime else self._entry_points().get(name)
        return component_info(obj, ep)

    def __contains__(self, name: str) -> bool:
        return name in self.builtins() or name in self._runtime or name in self._entry_points()

    def get(self, name: str) -> Any:
        if name in self.builtins():
            return self._builtins[name]
        if name in self._runtime:
            return self._runtime[name]
        if name in self._loaded:
            return self._loaded[name]
        eps = self._entry_points()
        if name not in eps:
            raise UserError(f"unknown {self.kind} '{name}'; known {self.kind}s: {', '.join(self.names())}")
        if name in self._broken:
            raise UserError(self._broken_message(name))
        ep = eps[name]
        try:
            obj = ep.load()
            self._check_name(name, obj, f"entry point {ep.value}")
        except UserError as err:
            self._broken[name] = str(err)
            raise
        except Exception as err:  # noqa: BLE001 — any failure while importing a plugin makes it broken
            self._broken[name] = f"cannot import {ep.value} ({type(err).__name__}: {err})".splitlines()[0]
            raise UserError(self._broken_message(name)) from None
        self._loaded[name] = obj
        return obj

    def _broken_message(self, name: str) -> str:
        reason = self._broken[name]
        if reason.startswith(f"{self.kind} '{name}'"):
            return reason
        return f"{self.kind} '{name}' is broken: {reason}"


models = Registry("ddbench.models", "model")
controllers = Registry("ddbench.controllers", "controller")
#: name -> factory(speed=None, duration=None) -> Trajectory
trajectories = Registry("ddbench.trajectories", "trajectory", "ddbench.trajectories.library:builtin_trajectories")
#: name -> a wind spec table, a WindModel, or a callable returning either
winds = Registry("ddbench.winds", "wind", "ddbench.sim.wind:builtin_winds")
#: name -> path of a vehicle TOML file
vehicles = Registry("ddbench.vehicles", "vehicle", "ddbench.sim.vehicle:builtin_vehicles")
#: name -> path of a scenario TOML file
scenarios = Registry("ddbench.scenarios", "scenario", "ddbench.sim.scenario:builtin_scenarios")

ALL: dict[str, Registry] = {"models": models, "controllers": controllers, "trajectories": trajectories,
                            "winds": winds, "vehicles": vehicles, "scenarios": scenarios}


def toml_path(name_or_path: str | Path, reg: Registry) -> Path:
    """A registered TOML file (vehicles, scenarios) by name, or a TOML file by path; an unknown name is a
    ConfigError listing the registered ones."""
    s = str(name_or_path)
    if s.endswith(".toml") or Path(s).is_file():
        return Path(s)
    if s not in reg:
        raise ConfigError(f"unknown {reg.kind} '{s}'; known {reg.kind}s: {', '.join(reg.names())} "
                          "(or give a path to a .toml file)")
    return Path(reg.get(s))


def component(registry: Registry, name: str) -> Callable[[Any], Any]:
    """Decorator form of ``registry.register(name, obj)``."""

    def deco(obj):
        registry.register(name, obj)
        return obj

    return deco
