"""Task files (the built-ins are ``tasks/*.toml``, shipped as package data ``ddbench.tasks``, addressed by name): a
training set, models with presets, methods (controller + model) and the evaluation axes,
validated by pydantic; every error names the file, the key path and the allowed values.

Example::

    name = "quick"
    table = "generic"                # "I" | "II" | "generic": the report shape
    trials = 3
    [training]
    collect = "quick-train"          # a `data collect` preset, or a spec TOML path; or dataset = "DIR"
    [models.ddpm]
    preset = "tiny"
    [methods]
    "DM-AC" = { controller = "ac", model = "ddpm" }
    "L1" = { controller = "l1" }
    [[matrix]]                       # each block is a cross product; cells = union of blocks × methods
    trajectories = ["complex-a"]
    speeds = [0.4]

Several training sets (the distribution-shift comparison of Table II)::

    [training]
    collect = "paper-train"          # the default set: every model without ``training = ...``
    label = "shifted"                # its label in records and tables
    [training_sets.indist]           # an extra named set: same fields as [training], plus
    collect = "paper-adaptation-indist"
    label = "in-dist"
    reference_method = "DM-AC in-dist"   # this block's reference (default: the task's)
    [models.ddpm-indist]
    type = "ddpm"
    training = "indist"              # trained on [training_sets.indist]
    [methods]
    "DM-AC in-dist" = { controller = "ac", model = "ddpm-indist" }

A method's training set is its model's; records carry its label as ``training_set`` ("" for a method
without a model or with a data-free one — nominal, indi, oracle — which stands in every block), and
the reports show one block per label, each with its own tests, verdict and aggregates.
"""

from __future__ import annotations

import itertools
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator

from ddbench import OUTER_RATE_HZ, registry
from ddbench.config import StrictModel, read_toml, validate
from ddbench.control.tuned import TRAIN_SEED_FIELD, method_gains
from ddbench.data.collect import PRESETS, CollectSpec
from ddbench.definitions import Definitions, check_definitions, read_definitions
from ddbench.errors import ConfigError, UserError
from ddbench.eval.validate import GAIN_PRESETS, check_task, optional_condition
from ddbench.models.base import exposes_features, no_feature_layer
from ddbench.models.estimate import EstimateSpec
from ddbench.provenance import config_hash
from ddbench.sim.vehicle import load_vehicle


def builtin_tasks_dir() -> Path:
    """The folder of the built-in task files: ``tasks/`` at the top of the source tree, installed as the
    package data ``ddbench.tasks`` (pyproject.toml maps it, so an installed wheel has it too; the one
    definition of the built-in tasks)."""
    return Path(str(resources.files("ddbench.tasks")))


def builtin_tasks(matrix_only: bool = True) -> dict[str, Path]:
    """name -> path of each built-in task file (``matrix_only``: the ``eval matrix`` ones, not toy)."""
    return {q.stem: q for q in sorted(builtin_tasks_dir().glob("*.toml"))
            if not matrix_only or "[[matrix]]" in q.read_text()}


class TrainingSpec(StrictModel):
    collect: str | dict[str, Any] | None = Field(
        None, description="data-collect preset name, spec TOML path, or an inline collect table (it inherits "
                          "the task's [define] tables and rate_hz)")
    dataset: str | None = Field(None, description="existing flight-log directory")
    horizon: int = Field(16, ge=1, le=256)
    context: int = Field(20, ge=0, le=256)
    label: str | None = Field(None, min_length=1, max_length=40,
                              description="the set's label in records and tables (required beside "
                                          "[training_sets]); not part of any cache key")


class TrainingSetSpec(TrainingSpec):
    """An extra named training set ``[training_sets.NAME]``: the fields of ``[training]``, a required
    ``label``, and the reference method of its report block."""

    label: str = Field(min_length=1, max_length=40)
    reference_method: str | None = Field(None, description="the reference method of this set's report "
                                                           "block (default: the task's reference_method)")


class ModelSpec(StrictModel):
    type: str | None = Field(None, description="registered model name (default: the table key)")
    preset: Literal["paper", "cpu", "tiny"] = "tiny"
    horizon: int | None = Field(None, ge=1, le=256)
    config: dict[str, Any] = Field(default_factory=dict)
    seed: int = 0
    linear_head: bool = Field(False, description="learn H minus a ridge map of the condition "
                                                 "(ddbench.models.linear_head); give it to all models or none")
    training: str | None = Field(None, description="name of a [training_sets] entry to train on "
                                                   "(default: [training])")


class MethodSpec(StrictModel):
    controller: str
    model: str | None = None
    gains: str = "spec"                  # gain preset (ddbench.control.gains): spec | paper | …
    params: dict[str, Any] = Field(default_factory=dict, description="controller keyword overrides")
    latency_ms: float | Literal["measured"] | None = Field(
        None, description="apply each model estimate only once it would be ready: a fixed compute time "
                          "(ms, >= 0) or \"measured\" (the model call's wall time; ddbench.eval.latency)")

    adapt: Literal["none", "rls", "kalman"] = Field(
        "none", description="adapt the model's estimate online in flight: a last layer over its output, "
                            "updated from the measured residual (ddbench.models.online)")
    adapt_basis: Literal["output", "features"] = Field(
        "output", description="what adapt adapts: a 4×3 layer over the model's output (any model), or the "
                              "model's own last layer over its features (ridge, sn-dnn, gpt, linear_head)")
    estimate: EstimateSpec | None = Field(
        None, description="how the model is queried in flight: the mean / median of several draws, or "
                          "another sampler (ddbench.models.estimate); the trained model is the same")

    @field_validator("latency_ms")
    @classmethod
    def _latency(cls, v):
        if isinstance(v, float) and not v >= 0:
            raise ValueError("latency_ms must be >= 0 ms or \"measured\"")
        return v


class MatrixBlock(StrictModel):
    trajectories: list[str] = Field(min_length=1)
    payloads: list[float] = Field(default_factory=lambda: [0.0], min_length=1)
    speeds: list[float | None] = Field(default_factory=lambda: [None], min_length=1)
    winds: list[str] = Field(default_factory=lambda: ["none"], min_length=1)
    scenarios: list[str] = Field(default_factory=lambda: ["nominal"], min_length=1)
    reuse: list[int] = Field(default_factory=lambda: [1], min_length=1)
    duration: float | None = Field(None, gt=0, description="hover duration, s")
    payload_events: list[tuple[float, float]] = Field(default_factory=list)
    methods: list[str] | None = Field(None, description="subset of methods for this block (default all)")
    vehicle: str = Field("iris", description="vehicle file name or path (ddbench/sim/vehicles)")
    a_max: float | None = Field(None, gt=0, description="speed-scaled paths: enlarge each path so that its "
                                                        "peak acceleration is <= a_max, m/s^2 "
                                                        "(ddbench.trajectories.path_scale)")


class PredictionSpec(StrictModel):
    collect: str | dict[str, Any] | None = None
    dataset: str | None = None
    n_samples: int = Field(16, ge=1, le=1000)


class TaskConfig(StrictModel):
    @field_validator("train_seeds", mode="before")
    @classmethod
    def _seed_count(cls, v):
        if isinstance(v, int) and not isinstance(v, bool):
            if v < 1:
                raise ValueError("a count of training seeds must be >= 1")
            return list(range(v))
        if isinstance(v, (list, tuple)) and not v:
            raise ValueError("expected at least one training seed: a list of distinct integers or a count "
                             ">= 1")
        return v

    @field_validator("train_seeds")
    @classmethod
    def _distinct(cls, v):
        if len(set(v)) != len(v):
            raise ValueError("training seeds must be distinct")
        return v

    name: str
    description: str = ""
    table: Literal["I", "II", "generic"] = "generic"
    reference_method: str = "DM-AC"
    trials: int = Field(10, ge=1, le=1000)
    seed: int = 0
    train_seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=100,
                                   description="training seeds: every learned model is trained once per seed "
                                               "(an integer N means 0..N-1); records carry train_seed")
    save_flights: int = Field(1, ge=0, description="flight logs saved per cell (first trials)")
    lockstep: bool = Field(True, description="fly a cell's trials as one batch (one model call per control "
                                             "step for all); false flies them one by one, so that model_ms "
                                             "and ETE are one vehicle's latency, not a batch's")
    training: TrainingSpec = Field(default_factory=TrainingSpec)
    training_sets: dict[str, TrainingSetSpec] = Field(default_factory=dict,
                                                      description="extra named training sets (see the module doc)")
    models: dict[str, ModelSpec] = Field(default_factory=dict)
    methods: dict[str, MethodSpec] = Field(min_length=1)
    matrix: list[MatrixBlock] = Field(min_length=1)
    prediction: PredictionSpec | None = None
    #: named inline trajectories and winds (ddbench.definitions), usable wherever a built-in name is
    define: Definitions = Field(default_factory=Definitions)
    rate_hz: float = Field(OUTER_RATE_HZ, gt=0, le=500.0, description="outer-loop (controller and model) rate of every "
                                                             "flight and of inline-collected data, Hz")
    warmup_s: float = Field(0.0, ge=0, description="time from take-off not scored by any RMSE, s")


def resolve_task_path(task: str | Path) -> Path:
    """A task file path, or the name of a built-in task (``quick``, ``paper-sim``, …)."""
    p = Path(task)
    if p.is_file():
        return p
    cand = builtin_tasks_dir() / (p.name if p.suffix == ".toml" and p.parent == Path(".") else f"{task}.toml")
    if cand.is_file():
        return cand
    raise UserError(f"{task}: task file not found (built-in tasks: {', '.join(builtin_tasks())})")


def load_task(task: str | Path) -> TaskConfig:
    """Read, validate and cross-check a task file. Relative ``dataset`` folders and collect-spec
    paths (``[training]``, ``[prediction]``) are resolved against the task file's folder, so a task
    runs the same from any working directory."""
    path = resolve_task_path(task)
    raw = read_toml(path)
    if "define" in raw:
        raw["define"] = read_definitions(raw["define"], path.parent, str(path))
    cfg = validate(TaskConfig, raw, str(path))
    check_definitions(cfg.define, str(path))
    for key, spec in (("training", cfg.training), ("prediction", cfg.prediction),
                      *((f"training_sets.{n}", ts) for n, ts in cfg.training_sets.items())):
        if spec is not None:
            _resolve_paths(spec, path.parent)
            if isinstance(spec.collect, dict):
                spec.collect = inline_collect(cfg, spec.collect, path, f"{key}.collect")
    for b in cfg.matrix:                  # a vehicle file is relative to the task file, as data paths are
        v = Path(b.vehicle)
        if b.vehicle not in cfg.define.vehicle and v.suffix == ".toml" and not v.is_absolute() \
                and (path.parent / v).is_file():
            b.vehicle = str(path.parent / v)
    check_names(cfg, str(path))
    check_task(cfg, str(path))          # every condition as a FlightSpec: one line, before any work
    return cfg


def _resolve_paths(spec: TrainingSpec | PredictionSpec, base: Path) -> None:
    if spec.dataset is not None and not Path(spec.dataset).is_absolute():
        spec.dataset = str(base / spec.dataset)
    if isinstance(spec.collect, str) and spec.collect not in PRESETS and not Path(spec.collect).is_absolute():
        spec.collect = str(base / spec.collect)


def inline_collect(cfg: TaskConfig, table: dict[str, Any], path: Path, key: str) -> dict[str, Any]:
    """An inline collect table completed with the task's definitions (its own win on a shared name) and
    outer rate, validated as a CollectSpec (errors name ``key``); returned as the plain table that
    ``ensure_data`` reads (and hashes into the cache key)."""

    table = dict(table)
    own = read_definitions(table.pop("define", None), path.parent, f"{path}: {key}")
    defs = cfg.define.merged(validate(Definitions, own, f"{path}: {key}.define"))
    table.setdefault("rate_hz", cfg.rate_hz)
    spec = validate(CollectSpec, {**table, "define": defs.model_dump()}, f"{path}: {key}")
    check_definitions(spec.define, f"{path}: {key}")
    return spec.model_dump(mode="json")


def _fail(src: str, key: str, value: Any, allowed: list[str]):
    """The one-line ConfigError of an unknown name: the file, the key, the value and what is allowed."""
    raise ConfigError(f"{src}: {key}: unknown value {value!r}; allowed: {', '.join(map(str, allowed))}")


def _loadable(src: str, reg, key: str, name: str) -> None:
    """A registered name whose plugin fails to load: its one-line reason, under ``key``."""
    try:
        reg.get(name)
    except UserError as err:
        raise ConfigError(f"{src}: {key}: {err}") from None


def check_names(cfg: TaskConfig, src: str) -> None:
    """Cross-field checks: every method/model/trajectory/wind/scenario name exists."""

    for mname, m in cfg.models.items():
        typ = m.type or mname
        if typ not in registry.models:
            _fail(src, f"models.{mname}.type", typ, registry.models.names())
        _loadable(src, registry.models, f"models.{mname}.type", typ)
    for meth, ms in cfg.methods.items():
        _check_method(cfg, src, meth, ms)
    if cfg.table != "generic" and cfg.reference_method not in cfg.methods:
        _fail(src, "reference_method", cfg.reference_method, sorted(cfg.methods))
    _check_matrix_names(cfg, src)
    if cfg.training.collect is None and cfg.training.dataset is None and cfg.models:
        raise ConfigError(f"{src}: training: give collect = PRESET|SPEC or dataset = DIR (models need training data)")
    check_training_sets(cfg, src)
    if not cells(cfg):
        raise ConfigError(f"{src}: matrix: the task has no cells (empty matrix)")


def _check_method(cfg: TaskConfig, src: str, meth: str, ms: MethodSpec) -> None:
    """One method's controller, model, latency, adaptation, estimate and gains (one-line ConfigErrors)."""

    if ms.controller not in registry.controllers:
        _fail(src, f"methods.{meth}.controller", ms.controller, registry.controllers.names())
    _loadable(src, registry.controllers, f"methods.{meth}.controller", ms.controller)
    if ms.latency_ms is not None and ms.model is None:
        raise ConfigError(f"{src}: methods.{meth}.latency_ms: the method has no model whose estimate "
                          "could be late; give latency_ms only with a model")
    if ms.model is not None and ms.model not in cfg.models:
        _fail(src, f"methods.{meth}.model", ms.model, sorted(cfg.models) or ["(no [models] defined)"])
    if ms.adapt != "none" and ms.model is None:
        raise ConfigError(f"{src}: methods.{meth}.adapt: the method has no model to adapt; give adapt only "
                          "with a model (or use the adaptive-basis controller, whose basis needs none)")
    if ms.adapt_basis != "output":
        if ms.adapt == "none":
            raise ConfigError(f"{src}: methods.{meth}.adapt_basis: nothing is adapted (adapt = \"none\"); "
                              "give adapt_basis only with adapt = \"rls\" or \"kalman\"")
        check_feature_layer(cfg, ms.model, f"{src}: methods.{meth}.adapt_basis")
    if ms.estimate is not None:
        if ms.model is None:
            raise ConfigError(f"{src}: methods.{meth}.estimate: the method has no model to query; give "
                              "estimate only with a model")
        typ = cfg.models[ms.model].type or ms.model
        keys = getattr(registry.models.get(typ), "inference_keys", ())
        for k in ms.estimate.inference():
            if k not in keys:
                raise ConfigError(f"{src}: methods.{meth}.estimate.{k}: model {typ} has no inference "
                                  f"setting {k}; it has {', '.join(keys) or 'none'}")
    if ms.gains.startswith("tuned:"):
        # every training seed the method flies must find its gains (one file, or one per seed)
        for ts in method_fly_seeds(ms, cfg):
            method_gains(ms.gains, ms.controller, ms.params, f"{src}: methods.{meth}.gains", train_seed=ts)
    else:
        if ms.gains not in GAIN_PRESETS:
            _fail(src, f"methods.{meth}.gains", ms.gains, [*GAIN_PRESETS, "tuned:PATH"])


def _check_matrix_names(cfg: TaskConfig, src: str) -> None:
    """Every trajectory, wind, scenario, vehicle and method a matrix block names exists."""

    trajs = set(registry.trajectories.names()) | set(cfg.define.trajectory)
    winds = set(registry.winds.names()) | set(cfg.define.wind)
    scens = set(registry.scenarios.names())
    for i, b in enumerate(cfg.matrix):
        for t in b.trajectories:
            if t not in trajs:
                _fail(src, f"matrix[{i}].trajectories", t, sorted(trajs))
        for w in b.winds:
            if w not in winds and not Path(w).is_file():
                _fail(src, f"matrix[{i}].winds", w, sorted(winds))
        for sc in b.scenarios:
            if sc not in scens and not Path(sc).is_file():
                _fail(src, f"matrix[{i}].scenarios", sc, sorted(scens))
        if b.vehicle != "iris" and b.vehicle not in cfg.define.vehicle:
            try:
                load_vehicle(b.vehicle)
            except UserError as err:
                raise ConfigError(f"{src}: matrix[{i}].vehicle: {err}") from None
        for meth in b.methods or []:
            if meth not in cfg.methods:
                _fail(src, f"matrix[{i}].methods", meth, sorted(cfg.methods))


def check_feature_layer(cfg: TaskConfig, mname: str, where: str) -> None:
    """A one-line ConfigError unless task model ``mname`` exposes a feature layer (its class overrides
    ``feature_layer``, or it has a linear head), as ``adapt_basis = "features"`` needs."""

    m = cfg.models[mname]
    typ = m.type or mname
    if not (m.linear_head or exposes_features(registry.models.get(typ))):
        raise ConfigError(f"{where}: {no_feature_layer(typ)}")


def training_spec(cfg: TaskConfig, mname: str) -> TrainingSpec:
    """The training set model ``mname`` is trained on: ``[training_sets.<its training>]`` or ``[training]``."""
    t = cfg.models[mname].training
    return cfg.training if t is None else cfg.training_sets[t]


def learns_from_data(cfg: TaskConfig, mname: str) -> bool:
    """Whether model ``mname``'s fit depends on its training flights (False for the parameter-free
    references nominal, indi, oracle: class attribute ``learns_from_data``)."""

    return bool(getattr(registry.models.get(cfg.models[mname].type or mname), "learns_from_data", True))


def method_training_label(cfg: TaskConfig, method: str) -> str:
    """The training-set label of a method's records: its model's set label when the model learns from
    data, else "" (no model, or a data-free reference: the row belongs to every block)."""
    mname = cfg.methods[method].model
    if mname is None or not learns_from_data(cfg, mname):
        return ""
    return training_spec(cfg, mname).label or ""


def block_reference(cfg: TaskConfig, label: str) -> str:
    """The reference method of the report block of training-set ``label``."""
    for ts in cfg.training_sets.values():
        if ts.label == label and ts.reference_method:
            return ts.reference_method
    return cfg.reference_method


def check_training_sets(cfg: TaskConfig, src: str) -> None:
    """``[training_sets]``: each has data, labels are distinct and [training] has one, every
    ``models.X.training`` names a set, and each block's reference method flies in that block."""
    names = sorted(cfg.training_sets)
    for mname, m in cfg.models.items():
        if m.training is not None and m.training not in cfg.training_sets:
            raise ConfigError(f"{src}: models.{mname}.training: unknown training set {m.training!r}; "
                              f"allowed: {', '.join(names) or '(no [training_sets] defined)'}")
    if not cfg.training_sets:
        return
    if cfg.training.label is None:
        raise ConfigError(f"{src}: training.label: required when [training_sets] are given "
                          "(the default set's label in records and tables, e.g. \"shifted\")")
    labels = [cfg.training.label] + [ts.label for ts in cfg.training_sets.values()]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{src}: training_sets: labels must be distinct (got {', '.join(labels)})")
    for name, ts in cfg.training_sets.items():
        if ts.collect is None and ts.dataset is None:
            raise ConfigError(f"{src}: training_sets.{name}: give collect = PRESET|SPEC or dataset = DIR")
    if cfg.table == "generic":
        return
    for label, key in [(cfg.training.label, "reference_method")] + \
            [(ts.label, f"training_sets.{n}.reference_method") for n, ts in cfg.training_sets.items()]:
        ref = block_reference(cfg, label)
        if ref not in cfg.methods:
            raise ConfigError(f"{src}: {key}: unknown method {ref!r}; allowed: {', '.join(sorted(cfg.methods))}")
        if method_training_label(cfg, ref) not in ("", label):
            raise ConfigError(f"{src}: {key}: {ref} is trained on the {method_training_label(cfg, ref)!r} set, "
                              f"not on {label!r}; name a method of the {label!r} block")


def conditions(cfg: TaskConfig) -> list[dict[str, Any]]:
    """Flight conditions (cell without the method), in a stable order, de-duplicated."""
    out: dict[str, dict[str, Any]] = {}
    for b in cfg.matrix:
        for traj, pay, spd, wind, scen, reuse in itertools.product(b.trajectories, b.payloads, b.speeds,
                                                                   b.winds, b.scenarios, b.reuse):
            cond = {"trajectory": traj, "payload": float(pay), "speed": None if traj == "hover" else spd,
                    "wind": wind, "scenario": scen, "reuse": int(reuse),
                    "duration": b.duration if traj == "hover" else None,
                    "payload_events": [list(e) for e in b.payload_events]}
            # only when set: the condition ids (and trial seeds) of tasks without them stay as they were
            if b.vehicle != "iris":
                cond["vehicle"] = b.vehicle
            if b.a_max is not None and traj != "hover":
                cond["a_max"] = float(b.a_max)
            cond.update(optional_condition(cfg, traj, wind, b.vehicle))
            key = config_hash(cond)
            entry = out.setdefault(key, {**cond, "cond_id": key, "methods": []})
            for m in (b.methods or list(cfg.methods)):
                if m not in entry["methods"]:
                    entry["methods"].append(m)
    return list(out.values())


def cells(cfg: TaskConfig) -> list[dict[str, Any]]:
    """Every (condition, method) cell with its id."""
    out = []
    for cond in conditions(cfg):
        for meth in cond["methods"]:
            c = {k: v for k, v in cond.items() if k != "methods"}
            c["method"] = meth
            c["cell_id"] = f"{meth}-{cond['cond_id'][:10]}"
            out.append(c)
    return out


def used_models(cfg: TaskConfig) -> list[str]:
    """The task's models that some method flies (a listed but unused model is not trained)."""
    return [m for m in cfg.models if any(ms.model == m for ms in cfg.methods.values())]


def model_train_seeds(mname: str, cfg: TaskConfig) -> list[int]:
    """The training seeds model ``mname`` is trained with: every ``cfg.train_seeds`` entry for a model
    whose fit depends on its seed, only the first for a deterministic one (the references)."""
    cls = registry.models.get(cfg.models[mname].type or mname)
    return list(cfg.train_seeds) if getattr(cls, "seed_dependent", True) else [cfg.train_seeds[0]]


def method_fly_seeds(ms, cfg: TaskConfig) -> list[int]:
    """The training seeds a method is flown with, once each: every seed for a seed-dependent model or
    for gains tuned per seed (``tuned:…{train_seed}…``, one study per replicate: :mod:`ddbench.tune`),
    else only the first (its records then stand for every seed)."""

    if TRAIN_SEED_FIELD in ms.gains:
        return list(cfg.train_seeds)
    return model_train_seeds(ms.model, cfg) if ms.model else [cfg.train_seeds[0]]
