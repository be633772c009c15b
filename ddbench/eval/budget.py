"""The three sizes of ``ddbench reproduce --budget``: what each trains and flies, and what that costs.

=========  ======================================================================================
budget     what a task becomes
=========  ======================================================================================
smoke      same structure, minimal size (CI): 2 trials, 2 training seeds, tiny models, one path per
           block at one short speed, the tasks beyond the paper's cut to their first block and a
           few methods (:func:`smoke_task`)
quick      every block, payload, wind, scenario and method of the task, the first 2 paths and
           speeds of each block, 2 trials, 2 training seeds and tiny models (:func:`quick_task`):
           every table with all its rows, the numbers of small models
paper      the task file as written, every model trained with at least :data:`PAPER_MIN_SEEDS`
           training seeds (:func:`paper_task`)
=========  ======================================================================================

The cost model (:func:`estimate_matrix_s`, :func:`estimate_training_s`) turns a task into seconds
from work counts: flight seconds over a real-time factor per core, and minutes per training by model
type and preset. Its constants are rough (measured on the project's 2-core host, see each); a stage
measured by an earlier run into the same folder is estimated by that measurement instead
(``ddbench.reproduce``), and the plan says which.
"""

from __future__ import annotations

from typing import Any

from ddbench.errors import UserError
from ddbench.eval.task import TaskConfig, cells, method_fly_seeds, model_train_seeds, used_models
from ddbench.trajectories.library import get_trajectory

BUDGETS = ("smoke", "quick", "paper")
#: training seeds of every model at the paper budget (issue 41: "every model with >= 5 training seeds")
PAPER_MIN_SEEDS = 5
#: tasks whose smoke variant keeps only its first block and a few methods (the paper tasks keep all blocks)
SMOKE_CUT = ("linear-head", "ablations", "gp-stability", "hidden-state", "agile", "wind-tunnel")
#: the one path speed of the smoke variant's blocks (m/s), except speed-scaled ones
SMOKE_SPEED = 1.5
#: paths and speeds per block at the quick budget (the first ones the task lists)
QUICK_PATHS, QUICK_SPEEDS = 2, 2
#: trials and training seeds of the smoke and quick budgets: still two seeds, so the seed-level statistics run
SMALL_TRIALS, SMALL_SEEDS = 2, 2

#: flight seconds simulated per wall second on one core at the 30 Hz outer rate (a flight at R Hz costs
#: R / 30 times as much): a flight with a learned model, by its preset (cpu: DM-AC K=20 measured 26.8x,
#: issue 41; tiny: the quick budget's matrices took about half the time the cpu figure gives; paper:
#: not measured, taken as cpu), and one without (PID hover measured 112x)
REAL_TIME_MODEL = {"tiny": 50.0, "cpu": 25.0, "paper": 25.0}
REAL_TIME_PLAIN, RATE_OF_REAL_TIME = 100.0, 30.0
#: set-up of one cell job (a worker loads its model, builds the simulator), seconds
CELL_OVERHEAD_S = 1.5
#: set-up of one task's matrix (the pool's workers start, tables, figures and the HTML report), seconds,
#: and the scoring of one trained model on the held-out flights (smoke run: 46 s for paper-sim's 15 s of
#: flights and 12 models)
MATRIX_OVERHEAD_S, PREDICTION_JOB_S = 6.0, 2.0
#: minutes of one training on one core, by preset and model type. cpu: the results/*/training.json walls
#: of the committed runs on 2 busy cores (DDPM 126-243 s at horizon 16; GP 3-45 s, SN-DNN 7-18 s) and
#: the GPT's 1 500 steps at ~0.16-0.19 s a step (233-362 s, two at once; docs/speed-notes.md, "GPT
#: training"); tiny, in a smoke run on 2 cores: GPT 4 s, DDPM 6-7 s, GP and SN-DNN < 1 s; paper: rough
TRAIN_MINUTES = {"cpu": {"gpt": 5.0, "ddpm": 3.3}, "paper": {"gpt": 60.0, "ddpm": 120.0},
                 "tiny": {"gpt": 0.08, "ddpm": 0.12}}
TRAIN_MINUTES_OTHER = {"cpu": 0.2, "paper": 1.0, "tiny": 0.02}
#: a DDPM's training minutes grow as (horizon / 16) ** this (hover-horizon's 64-step DDPM: 538-604 s against
#: 126-243 s at 16, results/*/training.json)
DDPM_HORIZON_EXPONENT = 0.85


def check_budget(budget: str) -> str:
    if budget not in BUDGETS:
        raise UserError(f"--budget: expected one of {', '.join(BUDGETS)} (got {budget!r})")
    return budget


def budget_task(cfg: TaskConfig, budget: str) -> TaskConfig:
    """``cfg`` at ``budget`` (a deep copy; the loaded task is not changed)."""
    return {"smoke": smoke_task, "quick": quick_task, "paper": paper_task}[check_budget(budget)](
        cfg.model_copy(deep=True))


def paper_task(cfg: TaskConfig) -> TaskConfig:
    """The task as written, with at least :data:`PAPER_MIN_SEEDS` training seeds (0, 1, ... appended)."""
    seeds = list(cfg.train_seeds)
    s = 0
    while len(seeds) < PAPER_MIN_SEEDS:
        if s not in seeds:
            seeds.append(s)
        s += 1
    cfg.train_seeds = seeds
    return cfg


def _small(cfg: TaskConfig) -> TaskConfig:
    """What smoke and quick share: 2 trials, the first 2 training seeds, tiny models."""
    cfg.trials = SMALL_TRIALS
    cfg.train_seeds = cfg.train_seeds[:SMALL_SEEDS]
    for m in cfg.models.values():
        m.preset = "tiny"
    if cfg.prediction is not None:
        cfg.prediction.n_samples = 4
    return cfg


def quick_task(cfg: TaskConfig) -> TaskConfig:
    """Every block and method of the task with its payloads, winds and scenarios, at most
    :data:`QUICK_PATHS` paths and :data:`QUICK_SPEEDS` speeds per block, 2 trials, 2 training seeds and
    tiny models."""
    for b in cfg.matrix:
        b.trajectories = b.trajectories[:QUICK_PATHS]
        b.speeds = b.speeds[:QUICK_SPEEDS]
    return _small(cfg)


def smoke_task(cfg: TaskConfig) -> TaskConfig:
    """The smoke variant of a task: same structure, minimal size."""
    if cfg.name in SMOKE_CUT:
        b = cfg.matrix[0]
        variants = [m for m, ms in cfg.methods.items() if ms.estimate is not None][:1]   # an in-flight estimate
        keep = [m for m in (cfg.reference_method, "Oracle-AC", "PID", *variants) if m in cfg.methods and
                (b.methods is None or m in b.methods)]
        cfg.matrix = [b]
        b.methods = keep
        cfg.methods = {m: cfg.methods[m] for m in keep}          # the other methods' models are not trained
        b.scenarios, b.winds = b.scenarios[:1], b.winds[:1]
        cfg.prediction = None
    _small(cfg)
    cfg.training.collect = "quick-train"
    for ts in cfg.training_sets.values():
        ts.collect, ts.dataset = "quick-train", None
    for b in cfg.matrix:
        b.trajectories = b.trajectories[:1]
        b.payloads = b.payloads[:1]
        # one speed: the slowest of a speed-scaled block (the shortest path), else SMOKE_SPEED, so that a
        # complex path takes ~9 s instead of ~35 s (a smoke test of the pipeline, not of the physics)
        b.speeds = b.speeds[:1] if b.a_max is not None else ([SMOKE_SPEED] if b.speeds[0] is not None else [None])
        b.reuse = b.reuse[:2] if len(b.reuse) > 1 else b.reuse
        if b.duration:
            b.duration = 4.0
    if cfg.prediction is not None:
        cfg.prediction.collect = "quick-train"
    for spec in cfg.define.trajectory.values():      # a task's own looping path flies one loop
        if "loops" in spec:
            spec["loops"] = 1
    for ts in cfg.training_sets.values():
        ts.horizon = min(ts.horizon, 16)
    if cfg.training.horizon > 16:
        cfg.training.horizon = 16
        for m in cfg.models.values():
            m.horizon = 16
        for b in cfg.matrix:
            b.reuse = [r for r in b.reuse if r <= 16] or [1]
    return cfg


def flight_seconds(cfg: TaskConfig, trajectory: str, cell: dict[str, Any]) -> float:
    """Simulated seconds of one flight of ``cell`` (the path's own duration at the cell's speed)."""
    return float(get_trajectory(trajectory, speed=cell.get("speed"), duration=cell.get("duration"),
                                scale=cell.get("scale"), a_max=cell.get("a_max"),
                                spec=cfg.define.trajectory_spec(trajectory)).duration)


def matrix_work(cfg: TaskConfig) -> dict[str, float]:
    """Work counts of a task's cells: ``cell_jobs``, ``flights``, flight seconds with a model
    (``model_s``, as one-core seconds of a ``cpu``-preset model: :data:`REAL_TIME_MODEL`) and without
    (``plain_s``), both scaled to the 30 Hz outer rate, and the trained models
    scored on held-out flights (``prediction_jobs``)."""
    w = {"cell_jobs": 0, "flights": 0, "model_s": 0.0, "plain_s": 0.0}
    durations: dict[tuple, float] = {}
    for c in cells(cfg):
        ms = cfg.methods[c["method"]]
        n_seeds = len(method_fly_seeds(ms, cfg))
        k = (c["trajectory"], c.get("speed"), c.get("duration"), c.get("scale"), c.get("a_max"))
        if k not in durations:
            durations[k] = flight_seconds(cfg, c["trajectory"], c)
        w["cell_jobs"] += n_seeds
        w["flights"] += n_seeds * cfg.trials
        secs = n_seeds * cfg.trials * durations[k] * cfg.rate_hz / RATE_OF_REAL_TIME
        if ms.model:
            preset = cfg.models[ms.model].preset
            w["model_s"] += secs * REAL_TIME_MODEL["cpu"] / REAL_TIME_MODEL[preset]
        else:
            w["plain_s"] += secs
    w["prediction_jobs"] = 0 if cfg.prediction is None else sum(len(model_train_seeds(m, cfg)) for m in used_models(cfg))
    return w


def estimate_tune_s(cfg: TaskConfig, methods: list[str], n_flights: int, flights: list[dict[str, Any]],
                    workers: int) -> float:
    """Wall seconds of one tuning study per entry of ``methods`` (a method once per study), each flying
    ``n_flights`` of the training ``flights`` (their mean duration), the studies spread over ``workers``."""
    mean_s = sum(flight_seconds(cfg, f["trajectory"], f) for f in flights) / max(1, len(flights))
    secs = n_flights * mean_s * cfg.rate_hz / RATE_OF_REAL_TIME
    model_s = plain_s = 0.0
    for m in methods:
        model = cfg.methods[m].model
        if model:
            model_s += secs * REAL_TIME_MODEL["cpu"] / REAL_TIME_MODEL[cfg.models[model].preset]
        else:
            plain_s += secs
    return flight_wall_s(model_s, plain_s, len(methods), workers)


def flight_wall_s(model_s: float, plain_s: float, jobs: int, workers: int) -> float:
    """Wall seconds of flying ``model_s`` (``cpu``-preset model) + ``plain_s`` flight seconds in ``jobs``
    jobs on ``workers``."""
    core_s = model_s / REAL_TIME_MODEL["cpu"] + plain_s / REAL_TIME_PLAIN + jobs * CELL_OVERHEAD_S
    return core_s / max(1, workers)


def estimate_matrix_s(cfg: TaskConfig, workers: int) -> float:
    """Wall seconds of flying every cell of ``cfg`` (training not included)."""
    w = matrix_work(cfg)
    return (MATRIX_OVERHEAD_S + flight_wall_s(w["model_s"], w["plain_s"], int(w["cell_jobs"]), workers)
            + w["prediction_jobs"] * PREDICTION_JOB_S / max(1, workers))


def training_minutes(model_type: str, preset: str, horizon: int = 16) -> float:
    """Rough one-core minutes of one training (:data:`TRAIN_MINUTES`; a DDPM's scale with the horizon by
    :data:`DDPM_HORIZON_EXPONENT`)."""
    m = TRAIN_MINUTES[preset].get(model_type, TRAIN_MINUTES_OTHER[preset])   # presets: paper | cpu | tiny
    return m * (horizon / 16) ** DDPM_HORIZON_EXPONENT if model_type == "ddpm" else m


def estimate_training_s(keys: list[dict[str, Any]], workers: int) -> float:
    """Wall seconds of training the models of ``keys`` (train-job keys: type, preset, horizon) on
    ``workers`` processes: the longest-first packing is bounded below by both the longest job and the
    total over the workers."""
    mins = [training_minutes(k["type"], k["preset"], int(k.get("horizon") or 16)) for k in keys]
    if not mins:
        return 0.0
    return 60.0 * max(max(mins), sum(mins) / max(1, workers))
