"""``ddbench reproduce --budget smoke|quick|paper``: every table, figure and analysis into one results folder.

=====================  ===================================  ==================================
stage                  command it runs                      output
=====================  ===================================  ==================================
training               (every model of every task, pooled)  the cache
calibration            calibrate wind-tunnel                OUT/wind-tunnel/calibration.*
ladder                 eval ladder (ac on complex A–D)      OUT/paper-sim/ladder.*
ladder-lead-measured   eval ladder (ac, smc, rc)            OUT/ladder/lead-measured/ladder.*
ladder-lead-0          eval ladder --lead 0                 OUT/ladder/lead-0/ladder.*
Table I                eval matrix paper-sim                OUT/paper-sim/tables/*
Table II               eval matrix paper-adaptation         OUT/paper-adaptation/tables/*
Fig. 12 horizon        eval matrix hover-horizon            OUT/hover-horizon/horizon.{md,png}
linear head on/off     eval matrix linear-head              OUT/linear-head/tables/*
ablations              eval matrix ablations                OUT/ablations/tables/*
GP stability           eval matrix gp-stability             OUT/gp-stability/tables/*
hidden state           eval matrix hidden-state             OUT/hidden-state/tables/*
agile flight           eval matrix agile                    OUT/agile/tables/*
wind tunnel            eval matrix wind-tunnel              OUT/wind-tunnel/tables/*
equal-budget tuning    tune paper-sim --method M (each M)   OUT/tuned-gains/tune/M/tuned_gains.json
tuned vs paper gains   eval matrix (paper-sim, both gains)  OUT/tuned-gains/tables/*
Table III              data collect + multimodality         OUT/multimodality/CONDITION/
Fig. 2 toy             toy --config toy                     OUT/toy/
toy ablation           toy --config toy-ddpm-only           OUT/toy-ddpm-only/
comparison             report compare                       OUT/COMPARISON.md
readme                 report readme (claims checked)       OUT/README.md, ../README.md
=====================  ===================================  ==================================

What a budget trains and flies: :mod:`ddbench.eval.budget`. The ``readme`` stage runs only when OUT is
a results index (it holds ``README.md``, with the repository's README beside OUT), that is when OUT is
the repository's ``results/``. The sim-to-real check (``ddbench check sim-to-real``) is not a stage: its
real logs are not part of the repository.

Before anything runs, the plan is printed: every stage with its estimate (from work counts, or the wall
time an earlier run into OUT measured) and whether it is already done. Each stage then reports its
progress; ``OUT/reproduce.json`` records the wall time and estimate of every stage, the budget, the
revision, the machine and the executor. Resumable (:mod:`ddbench.resumable`): trained models and flown
cells are cached, and a stage whose outputs still match its config is skipped, its wall time carried
over from the run that made it; a ``kill -9`` loses at most the cell or training step in flight.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterable

from ddbench.analysis import toy
from ddbench.analysis.conditional import DEFAULT_KS
from ddbench.analysis.figures import density_figure, segment_model_samples, tsne_figure
from ddbench.analysis.horizon import horizon_figure, horizon_markdown, run_horizon_table
from ddbench.analysis.multimodality import analyse
from ddbench.data.collect import PRESETS, CollectSpec, collect
from ddbench.data.flightlog import load_logs
from ddbench.device import resolve_device
from ddbench.errors import DataError
from ddbench.eval import calibrate as cal
from ddbench.eval.budget import (
    QUICK_PATHS,
    REAL_TIME_PLAIN,
    SMOKE_SPEED,
    budget_task,
    check_budget,
    estimate_matrix_s,
    estimate_training_s,
    estimate_tune_s,
)
from ddbench.eval.executors import check_ray_address, ray_session
from ddbench.eval.executors import executor as make_executor
from ddbench.eval.ladder import ladder_rungs, run_ladder
from ddbench.eval.matrix import (
    default_cache,
    ensure_data,
    run_matrix,
    train_jobs,
    train_missing,
    train_work,
    training_data_dirs,
)
from ddbench.eval.task import builtin_tasks, builtin_tasks_dir, load_task, used_models
from ddbench.io import write_json, write_text
from ddbench.models.checkpoint import load_checkpoint
from ddbench.models.reference import REFERENCE_MODELS
from ddbench.provenance import provenance
from ddbench.report.compare import compare_results
from ddbench.report.figures import make_figures
from ddbench.report.html import write_html
from ddbench.report.readme import INDEX_NAME, write_readme
from ddbench.report.run_tables import make_tables
from ddbench.report.tables import FORMATS, build_tables
from ddbench.resumable import Stages
from ddbench.trajectories.library import get_trajectory
from ddbench.tune import training_flights, tune_work

#: the paper's tasks, then this benchmark's own; every one with its reference rows and training seeds
TASKS = ("paper-sim", "paper-adaptation", "hover-horizon", "linear-head", "ablations", "gp-stability", "hidden-state",
         "agile", "wind-tunnel")
#: reference rows of the tuned-gains table (the verdict's headroom and ridge): always flown at the paper's
#: gains; in the full run tuned as well, so that tuned learned rows meet tuned references (equal treatment)
TUNED_REFERENCES = ("Nominal-AC", "Ridge-AC", "Oracle-AC")
#: the methods tuned with an equal budget on paper-sim's training primitives (results/tuned-gains)
TUNED = ("PID", "L1", "INDI-AC", "GP-AC", "DNN-AC", "DM-AC", *TUNED_REFERENCES)
#: per budget: (flights of tuning per method, training flights per trial, the methods tuned)
TUNING = {"smoke": (1, 1, ("PID", "DM-AC")), "quick": (4, 1, TUNED), "paper": (120, 6, TUNED)}
#: per-flight tracking plots of a smoke task (the others plot make_figures' default, first replicates first)
SMOKE_FLIGHT_PLOTS = 4
#: the toy experiment under equal treatment, and the first wave's DDPM-only settings as its ablation
TOYS = ("toy", "toy-ddpm-only")
#: the ladders (stage -> folder under OUT, controllers, paths, attitude-lag lead): paper-sim's own (its tables
#: read it: a model-insensitive controller ranks no model) and the lead ablation (docs/tracking-validity.md)
LADDERS = {"ladder": ("paper-sim", ("ac",), ("complex-a", "complex-b", "complex-c", "complex-d"), "measured"),
           "ladder-lead-measured": ("ladder/lead-measured", ("ac", "smc", "rc"), ("complex-a", "complex-c"), "measured"),
           "ladder-lead-0": ("ladder/lead-0", ("ac", "smc", "rc"), ("complex-a", "complex-c"), 0.0)}
#: the ladder's speed (m/s) and baselines; trials per budget
LADDER_SPEED, LADDER_BASELINES, LADDER_TRIALS = 0.4, ("pid", "l1"), {"smoke": 2, "quick": 2, "paper": 5}
#: set-up of one of a ladder's batches (its oracle fitted, the simulator built), seconds
LADDER_BATCH_S = 0.2
#: wall seconds of the paper-budget calibration on 2 workers (results/COMMANDS.md: 191 flights, 237 s at 09b7254)
CALIBRATION_PAPER_S = 237.0
#: rough wall seconds of the stages without a work count: multimodality (six conditions' collection and
#: tests), each toy (the paper-budget toy measured 56 s), the comparison
FIXED_S = {"smoke": {"multimodality": 15.0, "toy": 8.0, "toy-ddpm-only": 8.0},
           "quick": {"multimodality": 120.0, "toy": 60.0, "toy-ddpm-only": 60.0},
           "paper": {"multimodality": 120.0, "toy": 60.0, "toy-ddpm-only": 60.0}}


@dataclass
class Stage:
    """One step of the plan: ``run()`` computes it; its stamp hashes ``config`` and ``outputs()``."""
    name: str
    config: Any
    run: Callable[[], None]
    outputs: Callable[[], Iterable[Path]]
    estimate_s: float
    command: str
    #: False: no stamp, run every time (a cheap step whose inputs are other stages' outputs)
    stamped: bool = True


def _files(d: Path, exclude: tuple[str, ...] = ()) -> Callable[[], Iterable[Path]]:
    return lambda: (p for p in d.rglob("*") if p.is_file() and not p.name.startswith(exclude))


def check_reproduce(budget: str, address: str | None, device: str | None) -> str | None:
    """Every option checked before anything is written (one-line errors, exit 2); the resolved device."""
    check_budget(budget)
    if address is not None:
        check_ray_address(address)
    return None if device is None else resolve_device(device)


def reproduce(out: str | Path = "results", *, budget: str = "paper", workers: int = 2, resume: bool = True,
              log: Callable[[str], None] = print, cache: str | Path | None = None, address: str | None = None,
              device: str | None = None, plan_only: bool = False) -> dict[str, Any]:
    """Run every stage of ``budget`` into ``out`` (see the module doc). ``address``: a Ray cluster that runs
    the trainings and cells (:mod:`ddbench.eval.executors`); ``device``: where the models train;
    ``plan_only``: print the plan and return it without running anything."""
    device = check_reproduce(budget, address, device)
    with ray_session("ray" if address else "local", workers, address):     # one connection for the whole run
        return _reproduce(Path(out), budget, workers, resume, log, cache, address, device, plan_only)


def _reproduce(out: Path, budget: str, workers: int, resume: bool, log, cache, address: str | None,
               device: str | None, plan_only: bool) -> dict[str, Any]:
    cache = Path(cache) if cache is not None else default_cache()
    executor = "ray" if address else "local"
    cfgs = {name: budget_task(load_task(name), budget) for name in TASKS}
    stages = Stages(out, log, resume)
    log("collecting every task's training data (cached after the first run), then the plan")
    t0 = time.perf_counter()
    jobs = _training_jobs(cfgs, cache, log)
    stages.wall_s["data"] = round(time.perf_counter() - t0, 1)
    plan = _plan(cfgs, out, budget, workers, cache, log, jobs, executor, address)
    previous = _previous_walls(out, budget)
    done = {s.name for s in plan if resume and s.stamped and stages.matches(s.name, s.config)}
    todo = {s.name: 0.0 if s.name in done else previous.get(s.name, s.estimate_s) for s in plan}
    missing = [j for j in {str(j.out): j for j in jobs}.values() if not (j.out / "model.json").is_file()]
    t_train = estimate_training_s([j.key for j in missing], workers)
    n_models = len({str(j.out) for j in jobs})
    _print_plan(log, budget, workers, address, plan, todo, done, previous, len(missing), n_models, t_train)
    if plan_only:
        return {"budget": budget, "plan": {s.name: todo[s.name] for s in plan}, "training_s": t_train}
    out.mkdir(parents=True, exist_ok=True)

    t_all = time.perf_counter() - stages.wall_s["data"]
    estimates = {"data": None, "training": round(t_train, 1), **{s.name: round(todo[s.name], 1) for s in plan}}
    n = len(plan) + 1
    log(f"[1/{n}] training: {len(missing)} of {n_models} models to train (estimate {t_train:.0f} s)")
    t0 = time.perf_counter()
    train_missing(jobs, log, workers, device=device,
                  run=make_executor("ray", workers, address, work=train_work) if address else None)
    stages.wall_s["training"] = round(time.perf_counter() - t0, 1)
    if not missing and "training" in previous:     # every model was trained by the earlier run into OUT:
        stages.wall_s.update({k: previous[k] for k in ("data", "training") if k in previous})  # its walls
        stages.skipped += ["data", "training"]

    def record(complete: bool, claims: dict[str, Any] | None = None) -> dict[str, Any]:
        return _record(out, budget, workers, executor, address, device, stages, estimates, claims, plan,
                       round(time.perf_counter() - t_all, 1), complete)

    record(False)                                   # a run killed later leaves the walls measured so far
    left = sum(todo.values())
    for k, st in enumerate(plan, start=2):
        log(f"[{k}/{n}] {st.name}: estimate {todo[st.name]:.0f} s; about {left:.0f} s of stages left")
        if st.stamped:
            ran = stages.run(st.name, st.config, st.run, st.outputs)
        else:
            t0 = time.perf_counter()
            st.run()
            ran, stages.wall_s[st.name] = True, round(time.perf_counter() - t0, 1)
        left -= todo[st.name]
        if ran:
            log(f"[{k}/{n}] {st.name}: {stages.wall_s[st.name]:.0f} s (estimate {todo[st.name]:.0f} s)")
        record(False)
    return record(True, _readme(out, log))


def _training_jobs(cfgs: dict[str, Any], cache: Path, log) -> list:
    """Every task's training data collected, and its TrainJobs (label "MODEL for TASK")."""
    jobs = []
    for name, cfg in cfgs.items():
        if used_models(cfg):
            data_dir = ensure_data(cfg.training.collect, cfg.training.dataset, cache, log, cfg.rate_hz)
            jobs += [replace(j, label=f"{j.label} for {name}")
                     for j in train_jobs(cfg, data_dir, cache, training_data_dirs(cfg, cache, log))]
    return jobs


def _plan(cfgs, out: Path, budget: str, workers: int, cache: Path, log, jobs, executor: str,
          address: str | None) -> list[Stage]:
    """Every stage after the training, in the order it runs."""
    small = budget == "smoke"
    plan = [_calibration_stage(out, budget, workers, log)]
    plan += [_ladder_stage(name, out, budget, log) for name in LADDERS]
    for name in TASKS:
        cfg, run_dir = cfgs[name], out / name

        def run_task(cfg=cfg, run_dir=run_dir, name=name):
            log(f"== {name}: {cfg.description}")
            run_matrix(cfg, run_dir, workers=workers, resume=True, cache=cache, log=log, executor=executor,
                       address=address)
            tables = build_tables(run_dir)
            make_tables(run_dir, tuple(FORMATS), tables=tables)     # every format, one computation
            try:
                make_figures(run_dir, tables=tables, **({"max_flights": SMOKE_FLIGHT_PLOTS} if small else {}))
            except Exception as err:  # figures are a convenience; the tables are the result
                log(f"figures for {name} skipped: {err}")
            if name == "hover-horizon":
                _horizon_outputs(run_dir)
            write_html(run_dir)            # RUN/report.html, the task's one-page report (not committed: .gitignore)

        plan.append(Stage(name, {"task": cfg.model_dump(mode="json"), "budget": budget}, run_task,
                          _files(run_dir, exclude=("calibration.",)), estimate_matrix_s(cfg, workers),
                          f"ddbench eval matrix {name} --out {run_dir} --workers {workers}"
                          + ("" if budget == "paper" else f" (the {budget} budget's variant)")))
    plan += _tuning(cfgs["paper-sim"], out, budget, workers, cache, log, executor, address)

    # the learned models' samples (references have no distribution to embed; the oracle needs truth):
    # training seed 0 of each, named as the task names them (`ddpm`, `ddpm-indist`, ...)
    tsne_models = {j.model: j.out for j in jobs if j.label.endswith("for paper-adaptation")
                   and j.key["type"] not in REFERENCE_MODELS and j.train_seed == 0}
    fixed = FIXED_S[budget]
    plan.append(Stage("multimodality", {"budget": budget, "models": [j.key for j in jobs if j.out in
                                                                      tsne_models.values()],
                                        "conditions": MULTIMODALITY_CONDITIONS},
                      lambda: _multimodality(out / "multimodality", small, cache, log, tsne_models),
                      _files(out / "multimodality"), fixed["multimodality"],
                      f"ddbench data collect --preset multimodal-infinity --out DATA && "
                      f"ddbench multimodality analysis DATA --out {out / 'multimodality'}/SCENARIO "
                      f"[--models CHECKPOINTS of paper-adaptation, for the t-SNE of the multimodal scenario]"))
    for toy_name in TOYS:
        cfg_toy = _toy_config(toy_name, small)
        plan.append(Stage(toy_name, cfg_toy.model_dump(mode="json"), lambda c=cfg_toy, n=toy_name: _toy(c, out / n),
                          _files(out / toy_name), fixed[toy_name], f"ddbench toy --config {toy_name} --out {out / toy_name}"))
    plan.append(Stage("comparison", None, lambda: write_text(out / "COMPARISON.md", compare_results(out)),
                      lambda: [out / "COMPARISON.md"], 5.0, f"ddbench report compare {out} --out {out / 'COMPARISON.md'}",
                      stamped=False))
    return plan


def _calibration_stage(out: Path, budget: str, workers: int, log) -> Stage:
    """The wind-tunnel vehicle's fit to real force statistics, refitted and verified (its values are the
    ones pasted into the vehicle file; tests/integration/test_calibration.py checks they agree)."""
    path = builtin_tasks_dir() / "calibration" / "wind-tunnel.toml"
    tg = cal.load_targets(path)
    if budget == "smoke":     # two streams, one round, one seed: the pipeline, not the fit
        tg = tg.model_copy(update={"rounds": 1, "seeds": tg.seeds[:1], "verify_seeds": tg.verify_seeds[:1],
                                   "steady": tg.steady[:2], "modulated": None})
    elif budget == "quick":
        tg = tg.model_copy(update={"rounds": 1})
    d = out / "wind-tunnel"
    # flights scale with rounds x seeds (the fit) + verify seeds, times the streams (5 in the paper's file)
    streams = len(tg.steady) + (tg.modulated is not None)
    share = (tg.rounds * len(tg.seeds) + len(tg.verify_seeds)) / (2 * 2 + 3) * streams / 5

    def run():
        with tempfile.TemporaryDirectory(prefix="ddbench-calibrate-") as tmp:
            record = cal.calibrate(tg, Path(tmp), workers=workers, log=log)
        cal.write_outputs(record, d)
        log(f"calibration: {'every statistic met' if record['all_met'] else 'NOT every statistic met'}")

    return Stage("calibration", tg.model_dump(mode="json"), run,
                 lambda: [p for p in (d / "calibration.json", d / "calibration.png") if p.is_file()],
                 CALIBRATION_PAPER_S * share * 2 / max(1, workers),
                 f"ddbench calibrate wind-tunnel --out {d} --workers {workers}")


def _ladder_stage(name: str, out: Path, budget: str, log) -> Stage:
    sub, ctrls, paths, lead = LADDERS[name]
    trials, speed, base = LADDER_TRIALS[budget], LADDER_SPEED, LADDER_BASELINES
    noise, delays, shrink = (0.0, 0.05, 0.1, 0.2, 0.5), (1, 3), (0.5, 0.0)
    if budget == "smoke":
        ctrls, paths, speed, base = ctrls[:1], paths[:1], SMOKE_SPEED, base[:1]
        noise, delays, shrink = (0.0, 0.5), (1,), (0.0,)
    elif budget == "quick":
        paths = paths[:QUICK_PATHS]
    rungs = ladder_rungs(noise, delays, shrink)
    d = out / sub
    config = {"controllers": ctrls, "trajectories": paths, "speed": speed, "trials": trials, "lead": lead,
              "rungs": [r.label for r in rungs], "baselines": base}
    secs = sum(get_trajectory(p, speed=speed).duration for p in paths)
    batches = len(ctrls) * len(rungs) + len(base)      # one lockstep flight of every trial per path
    # the oracle is cheap and the trials of a batch fly in lockstep (smoke run: 1-2 s for 16 flights)
    est = secs * trials * batches / (2 * REAL_TIME_PLAIN) + LADDER_BATCH_S * batches * len(paths)
    return Stage(name, config,
                 lambda: run_ladder(d, ctrls, paths, rungs, speed=speed, trials=trials, lead_s=lead, baselines=base,
                                    progress=log),
                 lambda: [d / f"ladder.{e}" for e in ("csv", "json", "md", "png")], est,
                 f"ddbench eval ladder --out {d} --controllers {','.join(ctrls)} --trajectories {','.join(paths)} "
                 f"--speed {speed} --trials {trials} --lead {lead} --baselines {','.join(base)}")


def _previous_walls(out: Path, budget: str) -> dict[str, float]:
    """The stage wall times an earlier run of the same budget into ``out`` measured (``reproduce.json``)."""
    p = out / "reproduce.json"
    try:
        rec = json.loads(p.read_text()) if p.is_file() else {}
    except ValueError:
        return {}
    if rec.get("budget") != budget:
        return {}
    return {k: float(v["wall_s"]) for k, v in (rec.get("stages") or {}).items() if isinstance(v, dict)}


def _print_plan(log, budget, workers, address, plan, todo, done, previous, n_missing, n_jobs, t_train) -> None:
    where = f"Ray cluster {address}" if address else f"{workers} local worker(s)"
    log(f"plan: budget {budget} on {where}; estimates from work counts, or 'measured' by an earlier run into "
        f"this folder, or 'done' (outputs match)")
    log(f"  {'training':22s} {t_train:8.0f} s  {n_missing} of {n_jobs} models to train")
    for s in plan:
        how = "done" if s.name in done else ("measured" if s.name in previous else "")
        log(f"  {s.name:22s} {todo[s.name]:8.0f} s  {how}")
    total = t_train + sum(todo.values())
    log(f"  {'total':22s} {total:8.0f} s  ({total / 60:.0f} min)")


def _readme(out: Path, log) -> dict[str, Any]:
    """The ``readme`` stage: the results index and README's headline regenerated and every claim checked,
    when ``out`` is a results index (the repository's results/); else nothing."""
    readme = out.parent / "README.md"
    if not ((out / INDEX_NAME).is_file() and readme.is_file()):
        log(f"readme: skipped ({out / INDEX_NAME} or {readme} does not exist: not the repository's results/)")
        return {"checked": False}
    try:
        write_readme(out, readme)
    except DataError as err:          # a claim no longer holds: the README keeps its old text, the run says so
        log(f"readme: NOT regenerated: {err}")
        return {"checked": True, "ok": False, "error": str(err)}
    log(f"readme: {out / INDEX_NAME} and {readme} regenerated; every claim of claims.toml holds")
    return {"checked": True, "ok": True}


def _record(out: Path, budget, workers, executor, address, device, stages, estimates, claims, plan,
            this_run_s, complete: bool) -> dict[str, Any]:
    """``OUT/reproduce.json`` (and ``provenance.json``, ``COMMANDS.md``): the wall time and estimate of every
    stage so far, carried over for a skipped one; ``complete`` False while the run goes on."""
    total = round(sum(stages.wall_s.values()), 1)
    res = {"out": str(out), "budget": budget, "complete": complete, "wall_s": total, "this_run_s": this_run_s,
           "stages": {k: {"wall_s": v, "estimate_s": estimates.get(k), "skipped": k in stages.skipped}
                      for k, v in stages.wall_s.items()},
           "skipped": list(dict.fromkeys(stages.skipped)), "claims": claims or {},
           "executor": executor, "address": address, "device": device or "auto"}
    prov = provenance({"budget": budget, "workers": workers, "executor": executor, "address": address,
                       "device": device}, 0, **res)
    write_json(out / "reproduce.json", prov)
    write_json(out / "provenance.json", prov)
    write_text(out / "COMMANDS.md", "# How each file here was made\n\n"
               f"All at once: `ddbench reproduce --budget {budget} --out {out}` ({total:.0f} s of stages on this "
               "machine, summed over the runs that made them; per stage: `reproduce.json`).\n\n"
               + "\n".join(f"- {s.name}: `{s.command}`" for s in plan) + "\n")
    return res


def _tuning(paper_sim, out: Path, budget: str, workers: int, cache, log, executor: str,
            address: str | None) -> list[Stage]:
    """Stage ``tune``: every tuned method's gains tuned with the same flight budget on paper-sim's
    training primitives (resumable Optuna studies); stage ``tuned-gains``: paper vs tuned gains."""

    n_flights, per_trial, tuned = TUNING[budget]
    tdir = out / "tuned-gains" / "tune"
    if budget == "smoke":   # smoke scores prediction on its own training set: no flight would be left to tune on
        paper_sim = paper_sim.model_copy(update={"prediction": None})

    # one study per training seed and method (the training seed is the study's TPE seed): a learned
    # method's seed-N model is tuned with, a method without a seed-dependent model is replicated
    studies = [(m, ts, tdir / _slug(m) / (f"seed-{ts}" if ts is not None else ""))
               for m in tuned for ts in (_tuned_seeds(paper_sim) or [None])]

    # the studies are independent (each seeded, each in its own folder): spread over the workers, learned
    # methods first (the longest), each study's log in its folder's tune.log
    studies.sort(key=lambda s: paper_sim.methods[s[0]].model is None)
    task_json = paper_sim.model_dump(mode="json")
    jobs = [{"id": str(sub), "task": task_json, "method": m, "budget": n_flights, "out": str(sub), "seed": ts or 0,
             "flights": per_trial, "cache": str(cache), "train_seed": ts} for m, ts, sub in studies]

    def run_tune():
        run = make_executor(executor, workers, address, work=tune_work)
        label = {str(sub): m + ("" if ts is None else f" (training seed {ts})") for m, ts, sub in studies}
        for job_id, (r,) in run(jobs):
            log(f"tuned {label[job_id]}: {r['best_value']:.4f} m after {r['flights_flown']} flights "
                f"in {r['wall_s']:.0f} s ({Path(job_id) / 'tune.log'})")

    tune_s = estimate_tune_s(paper_sim, [m for m, _, _ in studies], n_flights,
                             training_flights(paper_sim, per_trial)[0], workers)
    cfg = _tuned_task(paper_sim, tdir, tuned)
    run_dir = out / "tuned-gains"

    def run_tuned():
        run_matrix(cfg, run_dir, workers=workers, resume=True, cache=cache, log=log, executor=executor,
                   address=address)
        make_tables(run_dir, tuple(FORMATS))

    return [Stage("tune", {"task": task_json, "methods": list(tuned), "budget": n_flights,
                           "flights": per_trial, "per_seed": True}, run_tune, _files(tdir), tune_s,
                  f"ddbench tune paper-sim --method M --budget {n_flights} --flights {per_trial} "
                  f"[--seed N --train-seed N] --out {tdir}/M[/seed-N] (each of {', '.join(tuned)})"),
            Stage("tuned-gains", {"task": cfg.model_dump(mode="json"), "budget": budget}, run_tuned,
                  lambda: (p for p in run_dir.rglob("*") if p.is_file() and tdir not in p.parents),
                  estimate_matrix_s(cfg, workers),
                  f"ddbench eval matrix TASK --out {run_dir}  (TASK: paper-sim's cells, each tuned method "
                  f"with gains = \"tuned:{tdir}/M\" beside its paper gains; {run_dir}/task.json)")]


def _tuned_seeds(cfg) -> list[int] | None:
    """The training seeds a method's gains are tuned for, one study each (every method, learned or not:
    a study is as noisy as retraining, so each replicate gets its own), or None with a single seed."""
    return list(cfg.train_seeds) if len(cfg.train_seeds) > 1 else None


def _tuned_task(base, tune_dir: Path, tuned=TUNED):
    """paper-sim's cells flown with the paper's gains and with the gains tuned into ``tune_dir`` for
    every ``tuned`` method, at every training seed with the gains of that seed's study
    (``tune_dir/M/seed-N``), beside the :data:`TUNED_REFERENCES` rows at the paper's gains."""
    cfg = base.model_copy(deep=True)
    cfg.name, cfg.table, cfg.reference_method = "tuned-gains", "generic", "PID"
    cfg.description = "Tuned vs paper gains on paper-sim's cells (equal budget per method, ddbench tune)"
    cfg.prediction = None
    methods = {}
    for m in tuned:
        methods[m] = base.methods[m]
        gains = f"tuned:{tune_dir / _slug(m)}" + ("/seed-{train_seed}" if _tuned_seeds(base) else "")
        methods[f"{m} tuned"] = base.methods[m].model_copy(update={"gains": gains})
    methods.update({m: base.methods[m] for m in TUNED_REFERENCES if m in base.methods and m not in methods})
    cfg.methods = methods
    used = {ms.model for ms in methods.values() if ms.model}
    cfg.models = {k: v for k, v in cfg.models.items() if k in used}
    return cfg


def _slug(method: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in method)


def _horizon_outputs(run_dir: Path) -> None:
    table, _ = run_horizon_table(run_dir)
    write_text(run_dir / "horizon.md", horizon_markdown(table))
    horizon_figure(table, run_dir / "horizon.png")


#: Table III's conditions (folder name -> collect overrides of the multimodal-infinity preset): the
#: paper's multimodal scenario, nominal (the control: the conditional test must not reject), and each
#: hidden state of tasks/hidden-state.toml (the regime wind as a scenario of its own folder)
MULTIMODALITY_CONDITIONS = {"multimodal": {}, "nominal": {}, "suspended-payload": {}, "rotor-loss": {},
                            "battery-sag": {}, "hmm-regimes": {"scenarios": ["nominal"], "winds": ["hmm-regimes"]}}


def _multimodality(out: Path, small: bool, cache, log, tsne_models: dict[str, Path] | None = None) -> None:
    """Table III, marginal and conditional, for each of :data:`MULTIMODALITY_CONDITIONS`, the density
    figures of two segments (Figs. 4/10/11) and, for the multimodal scenario, the t-SNE of observed H
    against the samples of the paper-adaptation models ``tsne_models`` ({name: checkpoint}; Fig. 5)."""

    cache = Path(cache) if cache is not None else default_cache()
    base = dict(PRESETS["multimodal-infinity"])
    segments = 100
    if small:
        base.update(repeats=4, trajectories=["line-xy"])
        segments = 8
    for scen, over in MULTIMODALITY_CONDITIONS.items():
        spec = CollectSpec(**{**base, "scenarios": [scen], **over})
        data = cache / "data" / f"mm-{scen}-{'tiny' if small else 'full'}"
        collect(spec, data)
        flights = load_logs(data)
        res = analyse(flights, segments=segments, conditional=DEFAULT_KS)   # marginal and conditional side by side
        d = out / scen
        d.mkdir(parents=True, exist_ok=True)
        write_text(d / "multimodality.md", res.to_markdown())
        write_text(d / "multimodality.tex", res.to_latex())
        res.to_csv(d / "multimodality-segments.csv")
        write_json(d / "multimodality.json", res.to_json())
        for sgm in (segments // 4, segments // 2):
            density_figure(flights, sgm, segments, d / f"density-seg{sgm}.png")
        if scen == "multimodal" and tsne_models:
            models = {name: load_checkpoint(ck) for name, ck in tsne_models.items()}
            observed, samples = segment_model_samples(flights, models, segments // 2, segments, 0)
            tsne_figure(observed, samples, d / f"tsne-seg{segments // 2}.png", seed=0)
        log(f"multimodality ({scen}): {res.verdict.get('overall', '')}")


def _toy_config(name: str, small: bool):
    cfg = toy.load_toy_config(builtin_tasks(matrix_only=False)[name])
    if small:  # one seed, two initial conditions, short training, 2 s of closed loop (its last second scored)
        cfg = cfg.model_copy(update={"seeds": [0], "x0": [-1.0, 1.0], "sim_s": 2.0})
        cfg.dnn.steps = 200
        cfg.ddpm.steps = 300
    return cfg


def _toy(cfg, out: Path) -> None:
    toy.write_toy_outputs(toy.run_toy(cfg), out)
