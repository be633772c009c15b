"""``ddbench tune TASK --method NAME --budget N --out DIR``: equal-budget tuning of a method's controller
gains on the task's training trajectories (issue 17).

What is flown. The flights of the task's ``[training] collect`` spec (``ddbench.data.collect.plan``:
trajectories x payloads x speeds x winds x scenarios x repeats, each with its planned seed), optionally a
fixed, evenly spread subset of ``flights`` of them; never a trajectory of the task's ``[[matrix]]`` or of
its ``[prediction]`` flights (its test trajectories: a training flight on one of them is dropped, and the
drop is recorded). One Optuna
trial flies all of them with one gain set; the budget N counts flights, so the study runs
N // flights trials. The objective is the mean tracking RMSE (m) over those flights, a crashed flight
counting ``CRASH_PENALTY_M``.

Search space. For each tunable gain g of the controller (``SPACE``), a factor f ~ log-uniform
[``FACTOR_RANGE``] multiplies the method's configured value g0 (the preset's, the paper's in the paper
tasks, updated by the method's ``params``): g = f g0, with one factor for the x and y entries of a
per-axis gain and one for z. The first trial flies g0 itself (f = 1), so the reported ``baseline_value``
is the configured gains' objective and ``best_value`` is never worse.

Study. TPE (``optuna.samplers.TPESampler(seed=S)``), stored in ``DIR/study.journal`` (Optuna's journal
file storage). A rerun with the same settings resumes it: every trial already started counts against
the budget (its flights were flown), and only the rest is run; other settings in the same DIR are an
error. ``DIR/tuned_gains.json`` holds the best gains as controller keyword arguments.

Methods with a model fly the task's model: the training data and the checkpoint come from the task
matrix's cache (``ensure_data``, ``train_jobs``, ``train_missing`` of :mod:`ddbench.eval.matrix`), so the
model tuned with is the very one ``eval matrix`` flies (trained first if missing): that of training seed
``--train-seed`` (default the task's first). A task that flies several training seeds gives each seed's
model its own gains with ``gains = "tuned:DIR/seed-{train_seed}"`` (:func:`method_gains`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baselines.l1_adaptive import L1AdaptiveController
from ddbench import registry
from ddbench.control.build import build_controller
from ddbench.control.geometric import GeometricController
from ddbench.control.indi import INDIController
from ddbench.control.pid import PIDController
from ddbench.control.sliding import AdaptiveController, RobustController, SlidingModeController
from ddbench.control.tuned import RESULT_FILE, method_gains
from ddbench.data.collect import flight_spec, plan, resolve_spec
from ddbench.errors import UserError
from ddbench.eval.closed_loop import fly
from ddbench.eval.matrix import default_cache, ensure_data, model_seed, train_jobs, train_missing
from ddbench.eval.task import TaskConfig, conditions, load_task, training_spec
from ddbench.io import write_json
from ddbench.models.checkpoint import load_checkpoint
from ddbench.models.estimate import apply_estimate
from ddbench.provenance import provenance
from ddbench.sim.vehicle import resolve_vehicle

#: a crashed flight's contribution to the objective, m (a flight is crashed beyond 1.5 m of error)
CRASH_PENALTY_M = 10.0
#: log-uniform range of the factor on each configured gain
FACTOR_RANGE = (0.25, 4.0)
STUDY_FILE = "study.journal"

Log = Callable[[str], None]


def _space() -> dict[type, tuple[str, ...]]:
    """Tunable gains per controller class (looked up along the MRO, most specific first)."""

    return {
        PIDController: ("kp", "kd", "ki"),                      # 1/s², 1/s, 1/s³ (per axis)
        GeometricController: ("kp", "kv"),                      # 1/s², 1/s (per axis)
        INDIController: ("kp", "kd"),                           # 1/s², 1/s (per axis)
        L1AdaptiveController: ("kp", "kv", "a_v", "omega_c"),   # + A_v 1/s (< 0), ω_c rad/s
        AdaptiveController: ("Lambda", "Phi", "nu"),           # N·s/m, 1/s (per axis), ν 1/s
        RobustController: ("Lambda", "Phi", "sigma_m"),        # + σ_m N
        SlidingModeController: ("Lambda", "Phi"),
    }


def tunable_gains(cls: type) -> tuple[str, ...]:
    """The tunable gain names of a controller class; () if it has none."""
    space = _space()
    for klass in cls.__mro__:
        if klass in space:
            return space[klass]
    return ()


@dataclass(frozen=True)
class Param:
    """One searched factor: gain ``key``, entries ``axes`` of it (None: a scalar gain)."""

    name: str
    key: str
    axes: tuple[int, ...] | None


def _configured(ctrl, key: str) -> np.ndarray | float:
    """The gain ``key`` the controller flies: its resolved attribute (``reset`` derives the ``spec``
    preset's gains from the vehicle), else its validated gain set's."""
    v = getattr(ctrl, key, None)
    if v is None:
        v = getattr(ctrl.g, key)
    return float(v) if np.ndim(v) == 0 else np.asarray(v, dtype=float).copy()


def search_params(center: dict[str, Any]) -> list[Param]:
    out = []
    for key, v in center.items():
        if np.ndim(v) == 0:
            out.append(Param(key, key, None))
        else:
            out += [Param(f"{key}.xy", key, (0, 1)), Param(f"{key}.z", key, (2,))]
    return out


def gains_from_factors(center: dict[str, Any], params: list[Param], factors: dict[str, float]) -> dict[str, Any]:
    """g = f g0 per searched factor; vectors as lists of 3 (controller keyword arguments)."""
    out: dict[str, Any] = {k: (np.array(v, dtype=float) if np.ndim(v) else float(v)) for k, v in center.items()}
    for p in params:
        f = float(factors[p.name])
        if p.axes is None:
            out[p.key] = out[p.key] * f
        else:
            out[p.key][list(p.axes)] *= f
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}


def training_flights(cfg, flights: int | None = None) -> tuple[list[dict[str, Any]], list[str]]:
    """(the planned training flights to tune on, the names of those dropped for flying a test
    trajectory). ``flights``: an evenly spread fixed subset of that many."""

    if cfg.training.collect is None:
        raise UserError(f"tune: task '{cfg.name}': [training] collect is required (a collect preset or spec "
                        "TOML): tuning flies the training trajectories it lists")
    spec = resolve_spec(cfg.training.collect, cfg.rate_hz)
    test = {cond["trajectory"] for cond in conditions(cfg)}
    pred = cfg.prediction.collect if cfg.prediction is not None else None
    if pred is not None:                      # the held-out flights of the prediction evaluation
        test |= {f["trajectory"] for f in plan(resolve_spec(pred, cfg.rate_hz))}
    planned = plan(spec)
    keep = [f for f in planned if f["trajectory"] not in test]
    dropped = [f["name"] for f in planned if f["trajectory"] in test]
    if not keep:
        raise UserError(f"tune: task '{cfg.name}': every training flight flies a test trajectory "
                        f"({', '.join(sorted(test))}); nothing to tune on")
    if flights is not None:
        if flights < 1:
            raise UserError(f"--flights: expected a positive number of flights per trial, got {flights}")
        if flights < len(keep):
            idx = np.unique(np.linspace(0, len(keep) - 1, flights).round().astype(int))
            keep = [keep[i] for i in idx]
    return keep, dropped


def evaluate(flights: list[dict[str, Any]], spec, controller: str, preset: str, params: dict[str, Any],
             model=None) -> dict[str, Any]:
    """Fly ``flights`` (entries of ``collect.plan``) with one gain set; flights that differ only in payload
    share a lockstep batch. Returns the objective and per-flight RMSEs."""

    groups: dict[tuple, list[dict[str, Any]]] = {}
    for f in flights:
        groups.setdefault((f["trajectory"], f["speed"], f["wind"], f["scenario"]), []).append(f)
    rmse, crashed = [], 0
    for (traj, speed, wind, scen), fl in groups.items():
        ctrl = build_controller(controller, preset, params, has_model=model is not None)
        res = fly(flight_spec(spec, traj, speed, wind, scen), ctrl, model, [f["seed"] for f in fl],
                  payloads=[f["payload"] for f in fl], record_truth=True)
        for m in res.metrics:
            crashed += bool(m["crashed"])
            rmse.append(CRASH_PENALTY_M if m["crashed"] else float(m["rmse_m"]))
    return {"value": float(np.mean(rmse)), "flights": len(rmse), "crashed": crashed}


def tuning_train_seed(cfg, method: str, train_seed: int | None) -> int | None:
    """The training seed a study is for: ``train_seed`` (one of the task's), by default the task's first
    for a method with a model and None for one without. It picks the model tuned with (that seed's, or
    the one model of a deterministic fit) and labels the study as that seed's replicate, flown with
    ``gains = "tuned:DIR/seed-{train_seed}"``."""
    ms = cfg.methods[method]
    if train_seed is None:
        return cfg.train_seeds[0] if ms.model is not None else None
    if int(train_seed) not in cfg.train_seeds:
        raise UserError(f"--train-seed: task '{cfg.name}' flies training seeds "
                        f"{', '.join(map(str, cfg.train_seeds))}, not {train_seed}")
    return int(train_seed)


def _checkpoint(cfg, method: str, cache: Path, log: Log, train_seed: int | None) -> Path | None:
    ms = cfg.methods[method]
    if ms.model is None:
        return None

    tspec = training_spec(cfg, ms.model)                  # [training], or the model's [training_sets] entry
    data_dir = ensure_data(tspec.collect, tspec.dataset, cache, log, cfg.rate_hz)
    sets = {cfg.models[ms.model].training: data_dir} if cfg.models[ms.model].training else None
    mseed = model_seed(ms.model, cfg, train_seed)
    jobs = [j for j in train_jobs(cfg, data_dir, cache, sets, models=[ms.model]) if j.train_seed == mseed]
    train_missing(jobs, log)
    return jobs[0].out


def tune(task, method: str, budget: int, out: str | Path, *, seed: int = 0, flights: int | None = None,
         cache: str | Path | None = None, log: Log = lambda s: None, train_seed: int | None = None) -> dict[str, Any]:
    """Tune ``method``'s controller gains of ``task`` with ``budget`` flights, flying the model of training
    seed ``train_seed`` (default: the task's first); writes DIR/tuned_gains.json and returns its content."""
    import optuna

    st = _study_inputs(task, method, budget, flights, cache, log, train_seed, seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    study = _open_study(out, st, seed)
    spent_states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL,
                    optuna.trial.TrialState.RUNNING, optuna.trial.TrialState.PRUNED)
    done = len(study.get_trials(deepcopy=False, states=spent_states))
    todo = max(0, st.n_total - done)
    log(f"tune {st.cfg.name}:{method} ({st.ms.controller}): {st.k} training flights per trial, {st.n_total} "
        f"trials for {st.budget} flights; {done} done, {todo} to run")
    t0 = time.perf_counter()

    def objective(trial) -> float:
        factors = {p.name: trial.suggest_float(p.name, *FACTOR_RANGE, log=True) for p in st.params}
        gains = gains_from_factors(st.center, st.params, factors)
        r = evaluate(st.fl, st.spec, st.ms.controller, st.preset, {**st.method_params, **gains}, st.model)
        trial.set_user_attr("flights", r["flights"])
        trial.set_user_attr("crashed", r["crashed"])
        log(f"trial {trial.number}: mean RMSE {r['value']:.4f} m ({r['crashed']} crashed)")
        return r["value"]

    if todo:
        study.optimize(objective, n_trials=todo)
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not complete:
        raise UserError(f"{out}: the study has no completed trial")
    best = min(complete, key=lambda t: t.value)
    first = min(complete, key=lambda t: t.number)
    flown = sum(int(t.user_attrs.get("flights", st.k)) for t in study.get_trials(deepcopy=False, states=spent_states))
    result = {
        "task": st.cfg.name, "method": method, "controller": st.ms.controller, "preset": st.preset,
        "params": st.method_params, "gains": gains_from_factors(st.center, st.params, best.params),
        "configured_gains": st.settings["center"],
        "factors": best.params, "best_value": float(best.value), "best_trial": best.number,
        "baseline_value": float(first.value) if first.params == {p.name: 1.0 for p in st.params} else None,
        "objective": f"mean tracking RMSE (m) over the training flights; crash = {CRASH_PENALTY_M} m",
        "budget": st.budget, "flights_per_trial": st.k, "trials": len(complete), "flights_flown": flown,
        "seed": int(seed), "sampler": "optuna TPESampler", "optuna": optuna.__version__,
        "training_flights": [f["name"] for f in st.fl], "dropped_test_trajectory_flights": st.dropped,
        "checkpoint": st.settings["checkpoint"], "train_seed": st.settings["train_seed"],
        "study": str(out / STUDY_FILE), "wall_s": round(time.perf_counter() - t0, 2),
        "provenance": provenance(st.cfg, int(seed), command="tune"),
    }
    write_json(out / RESULT_FILE, result)
    return result


def tune_work(job: dict[str, Any]) -> tuple[str, list[dict[str, Any]]]:
    """One study of :func:`tune` as an executor job (``{"id", "task"`` (a TaskConfig as JSON), ``"method",
    "budget", "out", "seed", "flights", "cache", "train_seed"}``); its log lines are appended to
    OUT/tune.log. Returns the job id and the study's result."""
    out = Path(job["out"])
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "tune.log", "a", encoding="utf-8") as f:
        def log(line: str) -> None:
            f.write(line + "\n")
            f.flush()

        r = tune(TaskConfig.model_validate(job["task"]), job["method"], job["budget"], out, seed=job["seed"],
                 flights=job["flights"], cache=job["cache"], log=log, train_seed=job["train_seed"])
    return job["id"], [r]


@dataclass
class _StudyInputs:
    """What a tuning study flies and searches: the task and method, the training flights, the model, the
    configured gains (the search's centre) and the settings a resumed study must match."""

    cfg: Any
    ms: Any
    budget: int
    fl: list[dict[str, Any]]
    dropped: Any
    k: int
    n_total: int
    spec: Any
    model: Any
    preset: str
    method_params: dict[str, Any]
    center: dict[str, Any]
    params: list
    settings: dict[str, Any]


def _study_inputs(task, method: str, budget: int, flights: int | None, cache, log: Log, train_seed: int | None,
                  seed: int) -> _StudyInputs:
    """Everything :func:`tune` needs before the study opens; a bad budget, method or controller is a
    one-line UserError."""

    if int(budget) < 1:
        raise UserError(f"--budget: expected a positive number of flights, got {budget}")
    budget = int(budget)
    cfg = task if isinstance(task, TaskConfig) else load_task(task)
    if method not in cfg.methods:
        raise UserError(f"--method: task '{cfg.name}' has no method '{method}'; methods: {', '.join(cfg.methods)}")
    ms = cfg.methods[method]
    cls = registry.controllers.get(ms.controller)
    keys = tunable_gains(cls)
    if not keys:
        raise UserError(f"--method {method}: controller '{ms.controller}' has no tunable gains "
                        f"(tunable: {', '.join(sorted({c.name for c in _space()}))})")
    fl, dropped = training_flights(cfg, flights)
    k = len(fl)
    n_total = budget // k
    if n_total < 1:
        raise UserError(f"--budget {budget}: one trial flies {k} training flights; give --budget >= {k} "
                        "or fewer --flights")
    spec = resolve_spec(cfg.training.collect, cfg.rate_hz)

    ts = tuning_train_seed(cfg, method, train_seed)
    ckpt = _checkpoint(cfg, method, Path(cache) if cache is not None else default_cache(), log, ts)
    model = load_checkpoint(ckpt) if ckpt is not None else None
    if model is not None and ms.estimate is not None:        # queried as the matrix flies the method

        model = apply_estimate(model, ms.estimate)
    preset, method_params = method_gains(ms.gains, ms.controller, ms.params, f"methods.{method}.gains")
    base = build_controller(ms.controller, preset, method_params, has_model=model is not None)
    base.reset(1, resolve_vehicle(spec.vehicle, spec.define.vehicle_spec(spec.vehicle)), 1.0)     # resolves the spec preset's gains (dt does not enter them)
    center = {key: _configured(base, key) for key in keys}
    center_j = {key: (v.tolist() if isinstance(v, np.ndarray) else v) for key, v in center.items()}
    settings = {"task": cfg.name, "method": method, "controller": ms.controller, "preset": preset,
                "params": method_params, "center": center_j, "flights": [f["name"] for f in fl], "seed": int(seed),
                "factor_range": list(FACTOR_RANGE), "checkpoint": str(ckpt) if ckpt else None, "train_seed": ts,
                **({"estimate": ms.estimate.label()} if ms.estimate is not None else {})}
    return _StudyInputs(cfg, ms, budget, fl, dropped, k, n_total, spec, model, preset, method_params, center,
                        search_params(center), settings)


def _open_study(out: Path, st: _StudyInputs, seed: int):
    """The study journal in ``out`` (created, or resumed when its settings equal these; else a one-line
    UserError), with the configured gains enqueued as its first trial."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = JournalStorage(JournalFileBackend(str(out / STUDY_FILE)))
    sampler = optuna.samplers.TPESampler(seed=int(seed), n_startup_trials=min(10, max(2, st.n_total // 3)))
    study = optuna.create_study(study_name=f"{st.cfg.name}:{st.settings['method']}", storage=storage,
                                sampler=sampler, direction="minimize", load_if_exists=True)
    stored = study.user_attrs.get("settings")
    if stored is None:
        study.set_user_attr("settings", st.settings)
        study.enqueue_trial({p.name: 1.0 for p in st.params})       # the configured gains first
    elif stored != st.settings:
        diff = sorted(kk for kk in st.settings if stored.get(kk) != st.settings[kk])
        raise UserError(f"{out}: holds a tuning study with other settings ({', '.join(diff)}); use another --out")
    return study
