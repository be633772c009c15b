"""Registries of named components, filled from Python entry points.

A third-party package adds a model by declaring, in its own pyproject.toml::

    [project.entry-points."ddbench.models"]
    my-model = "my_pkg.module:MyResidualModel"

and the name is then usable everywhere (``train``, ``eval``, task files) exactly like the built-ins,
which register through the same groups in ddbench's own pyproject.toml. ``register()`` adds an
entry at run time (tests, notebooks).
"""

from __future__ import annotations

from importlib import metadata
from typing import Any, Callable

from ddbench.errors import UserError


class Registry:
    def __init__(self, group: str, kind: str):
        self.group = group
        self.kind = kind
        self._eps: dict[str, metadata.EntryPoint] | None = None
        self._runtime: dict[str, Any] = {}
        self._loaded: dict[str, Any] = {}

    def _entry_points(self) -> dict[str, metadata.EntryPoint]:
        if self._eps is None:
            self._eps = {ep.name: ep for ep in metadata.entry_points(group=self.group)}
        return self._eps

    def names(self) -> list[str]:
        return sorted(set(self._entry_points()) | set(self._runtime))

    def register(self, name: str, obj: Any) -> Any:
        self._runtime[name] = obj
        self._loaded.pop(name, None)
        return obj

    def unregister(self, name: str) -> None:
        self._runtime.pop(name, None)
        self._loaded.pop(name, None)

    def __contains__(self, name: str) -> bool:
        return name in self._runtime or name in self._entry_points()

    def get(self, name: str) -> Any:
        if name in self._runtime:
            return self._runtime[name]
        if name in self._loaded:
            return self._loaded[name]
        eps = self._entry_points()
        if name not in eps:
            raise UserError(f"unknown {self.kind} '{name}'; known {self.kind}s: {', '.join(self.names())}")
        obj = eps[name].load()
        self._loaded[name] = obj
        return obj


models = Registry("ddbench.models", "model")
controllers = Registry("ddbench.controllers", "controller")
trajectories = Registry("ddbench.trajectories", "trajectory")
winds = Registry("ddbench.winds", "wind")

ALL: dict[str, Registry] = {"models": models, "controllers": controllers,
                            "trajectories": trajectories, "winds": winds}


def component(registry: Registry, name: str) -> Callable[[Any], Any]:
    """Decorator form of ``registry.register(name, obj)``."""

    def deco(obj):
        registry.register(name, obj)
        return obj

    return deco
