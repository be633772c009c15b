"""``ddbench reproduce paper``: every experiment of the paper into one results folder.

=====================  ===================================  ==================================
experiment             command it runs                      output
=====================  ===================================  ==================================
Table I                eval matrix paper-sim                 OUT/paper-sim/tables/*
Table II               eval matrix paper-adaptation          OUT/paper-adaptation/tables/*
Fig. 12 horizon        eval matrix hover-horizon             OUT/hover-horizon/horizon.{md,png}
linear head on/off     eval matrix linear-head               OUT/linear-head/tables/*
ablations              eval matrix ablations                 OUT/ablations/tables/*
hidden state           eval matrix hidden-state              OUT/hidden-state/tables/*
agile flight           eval matrix agile                     OUT/agile/tables/*
equal-budget tuning    tune paper-sim --method M (each M)    OUT/tuned-gains/tune/M/tuned_gains.json
tuned vs paper gains   eval matrix (paper-sim, both gains)   OUT/tuned-gains/tables/*
Table III              data collect + multimodality          OUT/multimodality/CONDITION/ (multimodal,
                                                             nominal, the hidden states)
Fig. 2 toy             toy --config toy                      OUT/toy/
toy ablation           toy --config toy-ddpm-only            OUT/toy-ddpm-only/
=====================  ===================================  ==================================

``tiny=True`` runs a minutes-long version of the same pipeline (1–2 trials, tiny models, one
trajectory per block, short hovers; the tasks beyond the paper's keep one block and three methods,
and tuning spends one flight per method) — the CI smoke test that the command works end to end.
All models of all tasks are trained first, in one pool of ``workers`` processes (longest first).
Wall time of each stage is recorded in ``OUT/reproduce.json``. Resumable (:mod:`ddbench.resumable`): an
interrupted run continues where it stopped — trained models and flown cells are cached, and a stage
whose outputs still match its config is skipped, its wall time carried over from the run that made it
— so the protocol can be run in pieces.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

from ddbench.analysis import toy
from ddbench.analysis.conditional import DEFAULT_KS
from ddbench.analysis.figures import density_figure, segment_model_samples, tsne_figure
from ddbench.analysis.horizon import horizon_figure, horizon_markdown, run_horizon_table
from ddbench.analysis.multimodality import analyse
from ddbench.data.collect import PRESETS, CollectSpec, collect
from ddbench.data.flightlog import load_logs
from ddbench.eval.matrix import (
    default_cache,
    ensure_data,
    run_matrix,
    train_jobs,
    train_missing,
    training_data_dirs,
    used_models,
)
from ddbench.eval.task import builtin_tasks, load_task
from ddbench.io import write_json, write_text
from ddbench.models.checkpoint import load_checkpoint
from ddbench.models.reference import REFERENCE_MODELS
from ddbench.provenance import provenance
from ddbench.report.compare import compare_results
from ddbench.report.figures import make_figures
from ddbench.report.html import write_html
from ddbench.report.run_tables import make_tables
from ddbench.report.tables import FORMATS, build_tables
from ddbench.resumable import Stages
from ddbench.tune import tune

#: the paper's tasks, then this benchmark's own; every one with its reference rows and training seeds
TASKS = ("paper-sim", "paper-adaptation", "hover-horizon", "linear-head", "ablations", "gp-stability", "hidden-state",
         "agile")
#: tasks whose tiny variant keeps only its first block and a few methods (the paper tasks keep all blocks)
_EXTRA = ("linear-head", "ablations", "gp-stability", "hidden-state", "agile")
#: reference rows of the tuned-gains table (the verdict's headroom and ridge): always flown at the paper's
#: gains; in the full run tuned as well, so that tuned learned rows meet tuned references (equal treatment)
TUNED_REFERENCES = ("Nominal-AC", "Ridge-AC", "Oracle-AC")
#: the methods tuned with an equal budget on paper-sim's training primitives (results/tuned-gains)
TUNED = ("PID", "L1", "INDI-AC", "GP-AC", "DNN-AC", "DM-AC", *TUNED_REFERENCES)
#: flights of tuning per method, and training flights per trial (full run; tiny: 1 and 1)
TUNE_BUDGET, TUNE_FLIGHTS = 120, 6
#: the one path speed of the tiny variant's blocks (m/s), except speed-scaled ones
TINY_SPEED = 1.5
#: per-flight tracking plots of a tiny task (the full run plots make_figures' default, first replicates first)
TINY_FLIGHT_PLOTS = 4
#: the toy experiment under equal treatment, and the first wave's DDPM-only settings as its ablation
TOYS = ("toy", "toy-ddpm-only")


def _shrink(cfg):
    """The tiny variant of a task: same structure, minimal size."""
    if cfg.name in _EXTRA:
        b = cfg.matrix[0]
        variants = [m for m, ms in cfg.methods.items() if ms.estimate is not None][:1]   # an in-flight estimate
        keep = [m for m in (cfg.reference_method, "Oracle-AC", "PID", *variants) if m in cfg.methods and
                (b.methods is None or m in b.methods)]
        cfg.matrix = [b]
        b.methods = keep
        cfg.methods = {m: cfg.methods[m] for m in keep}          # the other methods' models are not trained
        b.scenarios, b.winds = b.scenarios[:1], b.winds[:1]
        cfg.prediction = None
    cfg.trials = 2
    cfg.train_seeds = cfg.train_seeds[:2]       # still two seeds: the seed-level statistics run
    cfg.training.collect = "quick-train"
    for ts in cfg.training_sets.values():
        ts.collect, ts.dataset = "quick-train", None
    for m in cfg.models.values():
        m.preset = "tiny"
    for b in cfg.matrix:
        b.trajectories = b.trajectories[:1]
        b.payloads = b.payloads[:1]
        # one speed: the slowest of a speed-scaled block (the shortest path), else TINY_SPEED, so that a
        # complex path takes ~9 s instead of ~35 s (a smoke test of the pipeline, not of the physics)
        b.speeds = b.speeds[:1] if b.a_max is not None else ([TINY_SPEED] if b.speeds[0] is not None else [None])
        b.reuse = b.reuse[:2] if len(b.reuse) > 1 else b.reuse
        if b.duration:
            b.duration = 4.0
    if cfg.prediction is not None:
        cfg.prediction.collect = "quick-train"
        cfg.prediction.n_samples = 4
    for ts in cfg.training_sets.values():
        ts.horizon = min(ts.horizon, 16)
    if cfg.training.horizon > 16:
        cfg.training.horizon = 16
        for m in cfg.models.values():
            m.horizon = 16
        for b in cfg.matrix:
            b.reuse = [r for r in b.reuse if r <= 16] or [1]
    return cfg


def reproduce(out: str | Path = "results", *, tiny: bool = False, workers: int = 2, resume: bool = True,
              log: Callable[[str], None] = print, cache: str | Path | None = None) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out, log, resume)
    commands: list[str] = []
    t_all = time.perf_counter()
    cfgs = {name: _shrink(load_task(name)) if tiny else load_task(name) for name in TASKS}
    t0 = time.perf_counter()
    jobs = _train_all(cfgs, workers, cache, log)        # cached models are found, not retrained
    stages.wall_s["training"] = round(time.perf_counter() - t0, 1)

    def files(d: Path):
        return lambda: (p for p in d.rglob("*") if p.is_file())

    for name in TASKS:
        cfg, run_dir = cfgs[name], out / name

        def run_task(cfg=cfg, run_dir=run_dir, name=name):
            log(f"== {name}: {cfg.description}")
            run_matrix(cfg, run_dir, workers=workers, resume=resume, cache=cache, log=log)
            tables = build_tables(run_dir)
            make_tables(run_dir, tuple(FORMATS), tables=tables)     # every format, one computation
            try:
                make_figures(run_dir, tables=tables, **({"max_flights": TINY_FLIGHT_PLOTS} if tiny else {}))
            except Exception as err:  # figures are a convenience; the tables are the result
                log(f"figures for {name} skipped: {err}")
            if name == "hover-horizon":
                _horizon_outputs(run_dir)
            write_html(run_dir)            # RUN/report.html, the task's one-page report (not committed: .gitignore)

        stages.run(name, {"task": cfg.model_dump(mode="json"), "tiny": tiny}, run_task, files(run_dir))
        commands.append(f"ddbench eval matrix {name} --out {run_dir} --workers {workers}"
                        + (" (tiny variant)" if tiny else ""))
    _tuning(cfgs["paper-sim"], out, stages, tiny, workers, cache, log, files, commands)

    # the learned models' samples (references have no distribution to embed; the oracle needs truth):
    # training seed 0 of each, named as the task names them (`ddpm`, `ddpm-indist`, ...)
    tsne_models = {j.model: j.out for j in jobs if j.label.endswith("for paper-adaptation")
                   and j.key["type"] not in REFERENCE_MODELS and j.train_seed == 0}
    stages.run("multimodality", {"tiny": tiny, "models": [j.key for j in jobs if j.out in tsne_models.values()],
                                 "conditions": MULTIMODALITY_CONDITIONS},
               lambda: _multimodality(out / "multimodality", tiny, cache, log, tsne_models),
               files(out / "multimodality"))
    commands.append(f"ddbench data collect --preset multimodal-infinity --out DATA && "
                    f"ddbench multimodality analysis DATA --out {out / 'multimodality'}/SCENARIO "
                    f"[--models CHECKPOINTS of paper-adaptation, for the t-SNE of the multimodal scenario]")
    for toy_name in TOYS:
        cfg_toy = _toy_config(toy_name, tiny)
        stages.run(toy_name, cfg_toy.model_dump(mode="json"), lambda c=cfg_toy, n=toy_name: _toy(c, out / n),
                   files(out / toy_name))
        commands.append(f"ddbench toy --config {toy_name} --out {out / toy_name}")

    write_text(out / "COMPARISON.md", compare_results(out))
    commands.append(f"ddbench report compare {out} --out {out / 'COMPARISON.md'}")
    total = round(sum(stages.wall_s.values()), 1)
    res = {"out": str(out), "tiny": tiny, "wall_s": total, "stages_s": dict(stages.wall_s),
           "skipped": list(stages.skipped), "this_run_s": round(time.perf_counter() - t_all, 1)}
    prov = provenance({"tiny": tiny, "workers": workers}, 0, **res)
    write_json(out / "reproduce.json", prov)
    write_json(out / "provenance.json", prov)
    write_text(out / "COMMANDS.md", "# How each file here was made\n\n"
               f"All at once: `ddbench reproduce paper --out {out}`{' --tiny' if tiny else ''} "
               f"({total:.0f} s of stages on this machine, summed over the runs that made them).\n\n"
               + "\n".join(f"- `{c}`" for c in commands) + "\n")
    return res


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


def _tuning(paper_sim, out: Path, stages, tiny: bool, workers: int, cache, log, files, commands) -> None:
    """Stage ``tune``: every :data:`TUNED` method's gains tuned with the same flight budget on paper-sim's
    training primitives (resumable Optuna studies); stage ``tuned-gains``: paper vs tuned gains."""

    budget, flights = (1, 1) if tiny else (TUNE_BUDGET, TUNE_FLIGHTS)
    tuned = ("PID", "DM-AC") if tiny else TUNED
    tdir = out / "tuned-gains" / "tune"
    if tiny:   # the tiny variant scores prediction on its own training set: no flight would be left to tune on
        paper_sim = paper_sim.model_copy(update={"prediction": None})

    # one study per training seed and method (the training seed is the study's TPE seed): a learned
    # method's seed-N model is tuned with, a method without a seed-dependent model is replicated
    studies = [(m, ts, tdir / _slug(m) / (f"seed-{ts}" if ts is not None else ""))
               for m in tuned for ts in (_tuned_seeds(paper_sim) or [None])]

    def run_tune():
        for m, ts, sub in studies:
            log(f"== tune {m}{'' if ts is None else f' (training seed {ts})'}: {budget} flights")
            tune(paper_sim, m, budget, sub, seed=ts or 0, flights=flights, cache=cache, log=log, train_seed=ts)

    stages.run("tune", {"task": paper_sim.model_dump(mode="json"), "methods": list(tuned), "budget": budget,
                        "flights": flights, "per_seed": True}, run_tune, files(tdir))
    commands += [f"ddbench tune paper-sim --method '{m}' --budget {budget} --flights {flights} "
                 + ("" if ts is None else f"--seed {ts} --train-seed {ts} ") + f"--out {sub}" for m, ts, sub in studies]
    cfg = _tuned_task(paper_sim, tdir, tuned)
    run_dir = out / "tuned-gains"

    def run_tuned():
        run_matrix(cfg, run_dir, workers=workers, resume=True, cache=cache, log=log)
        make_tables(run_dir, tuple(FORMATS))

    stages.run("tuned-gains", {"task": cfg.model_dump(mode="json"), "tiny": tiny}, run_tuned,
               lambda: (p for p in run_dir.rglob("*") if p.is_file() and tdir not in p.parents))
    commands.append(f"ddbench eval matrix TASK --out {run_dir}  (TASK: paper-sim's cells, each tuned method "
                    f"with gains = \"tuned:{tdir}/M\" beside its paper gains; {run_dir}/task.json)")


def _train_all(cfgs: dict[str, Any], workers: int, cache, log) -> list:
    """Collect every task's training data, then train every model of every task in one pool (the
    longest first): a task with a single model (the horizon study) then leaves no core idle.
    Returns the TrainJobs (label "MODEL for TASK", checkpoint folder ``out``)."""

    cache = Path(cache) if cache is not None else default_cache()
    jobs = []
    for name, cfg in cfgs.items():
        if used_models(cfg):
            data_dir = ensure_data(cfg.training.collect, cfg.training.dataset, cache, log, cfg.rate_hz)
            jobs += [replace(j, label=f"{j.label} for {name}")
                     for j in train_jobs(cfg, data_dir, cache, training_data_dirs(cfg, cache, log))]
    train_missing(jobs, log, workers)
    return jobs


def _horizon_outputs(run_dir: Path) -> None:
    table, _ = run_horizon_table(run_dir)
    write_text(run_dir / "horizon.md", horizon_markdown(table))
    horizon_figure(table, run_dir / "horizon.png")


#: Table III's conditions (folder name -> collect overrides of the multimodal-infinity preset): the
#: paper's multimodal scenario, nominal (the control: the conditional test must not reject), and each
#: hidden state of tasks/hidden-state.toml (the regime wind as a scenario of its own folder)
MULTIMODALITY_CONDITIONS = {"multimodal": {}, "nominal": {}, "suspended-payload": {}, "rotor-loss": {},
                            "battery-sag": {}, "hmm-regimes": {"scenarios": ["nominal"], "winds": ["hmm-regimes"]}}


def _multimodality(out: Path, tiny: bool, cache, log, tsne_models: dict[str, Path] | None = None) -> None:
    """Table III, marginal and conditional, for each of :data:`MULTIMODALITY_CONDITIONS`, the density
    figures of two segments (Figs. 4/10/11) and, for the multimodal scenario, the t-SNE of observed H
    against the samples of the paper-adaptation models ``tsne_models`` ({name: checkpoint}; Fig. 5)."""

    cache = Path(cache) if cache is not None else default_cache()
    base = dict(PRESETS["multimodal-infinity"])
    segments = 100
    if tiny:
        base.update(repeats=4, trajectories=["line-xy"])
        segments = 8
    for scen, over in MULTIMODALITY_CONDITIONS.items():
        spec = CollectSpec(**{**base, "scenarios": [scen], **over})
        data = cache / "data" / f"mm-{scen}-{'tiny' if tiny else 'full'}"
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


def _toy_config(name: str, tiny: bool):
    cfg = toy.load_toy_config(builtin_tasks(matrix_only=False)[name])
    if tiny:  # one seed, two initial conditions, short training, 2 s of closed loop (its last second scored)
        cfg = cfg.model_copy(update={"seeds": [0], "x0": [-1.0, 1.0], "sim_s": 2.0})
        cfg.dnn.steps = 200
        cfg.ddpm.steps = 300
    return cfg


def _toy(cfg, out: Path) -> None:
    toy.write_toy_outputs(toy.run_toy(cfg), out)
