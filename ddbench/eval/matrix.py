"""``ddbench eval matrix TASK``: the product's main job.

Stages (each cached or resumable, so an interrupted run loses at most the cells in flight):

1. training data: ``data collect`` into ``CACHE/data/<spec hash>`` (per-flight resumable);
2. models: trained once per (model, preset, config, seed, horizon, training flights' content digest),
   cached by that content hash in ``CACHE/models/<hash>`` (no path in it: a copied or moved cache is
   reused, :func:`ddbench.io.data_digest`); data and model keys include the ddbench version and
   the hash of the source they depend on (:func:`ddbench.provenance.code_hash`), so a code change
   never reuses a stale model (or a resumed run, its records);
3. prediction evaluation on PID-flown held-out flights (optional, Table I left half), one executor
   job per trained model (:func:`score_prediction`) -> ``RUN/prediction.parquet``;
4. cells (condition × method), each running all its trials in lockstep (one model call per control
   step serves every trial) on the chosen executor; each finished cell is stored atomically in
   ``RUN/records/<cell>.parquet``; ``--resume`` skips cells whose config hash is stored.

Trial seeds come from ``numpy.random.SeedSequence`` over (task seed, task name, condition, trial):
every method sees the same seeds in the same condition, so comparisons are paired by trial.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import multiprocessing as mp
import os
import re
import sys
import time
import traceback
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
import torch

from ddbench import OUTER_RATE_HZ, registry
from ddbench.control.build import build_controller  # noqa: F401 (a task's controllers; importable from here too)
from ddbench.control.tuned import method_gains
from ddbench.data.collect import PRESETS, resolve_spec
from ddbench.data.collect import collect as run_collect
from ddbench.data.flightlog import load_logs
from ddbench.errors import RunFailedError, UserError
from ddbench.eval.budget import training_minutes
from ddbench.eval.closed_loop import FlightSpec, flight_vehicle, fly
from ddbench.eval.executors import _init_worker, ray_session, stop_pool
from ddbench.eval.executors import executor as make_executor
from ddbench.eval.prediction import evaluate_model
from ddbench.eval.store import ResultStore
from ddbench.eval.task import (
    TaskConfig,
    cells,
    load_task,
    method_fly_seeds,
    method_training_label,
    model_train_seeds,
    training_spec,
    used_models,
)
from ddbench.eval.validate import OPTIONAL_CONDITION_KEYS
from ddbench.io import atomic_path, data_digest, dir_lock, write_json
from ddbench.models.checkpoint import load_checkpoint
from ddbench.models.estimate import EstimateSpec, apply_estimate
from ddbench.models.online import OnlineAdaptedModel
from ddbench.provenance import code_hash, config_hash, git_revision, package_versions, provenance
from ddbench.sim.feasibility import spec_feasibility, trial_feasibility
from ddbench.train import train_model

Log = Callable[[str], None]


def trial_seeds(task_seed: int, task_name: str, cond_id: str, trials: int) -> list[int]:
    ss = np.random.SeedSequence([task_seed, zlib.crc32(task_name.encode()), zlib.crc32(cond_id.encode())])
    return [int(c.generate_state(1)[0]) for c in ss.spawn(trials)]


def default_cache() -> Path:
    return Path(os.environ.get("DDBENCH_CACHE", ".ddbench-cache"))


# ---- stage 1 & 2 -------------------------------------------------------------------------------
def ensure_data(collect: str | dict | None, dataset: str | None, cache: Path, log: Log,
                rate_hz: float = OUTER_RATE_HZ) -> Path:
    """The folder of a training / test set: ``dataset`` as is, else the flights of ``collect`` (a preset
    name, a spec path, or an inline table already completed by :func:`ddbench.eval.task.inline_collect`)
    collected into the cache. A preset or spec file is flown at the task's outer rate ``rate_hz``."""

    if dataset is not None:
        p = Path(dataset)
        if not p.exists():
            raise UserError(f"training.dataset: {dataset}: no such directory")
        return p
    spec = resolve_spec(collect, rate_hz)
    key = config_hash({"spec": spec.model_dump(mode="json"), "version": package_versions().get("ddbench"),
                       "code": code_hash()})
    out = cache / "data" / f"{collect if isinstance(collect, str) and collect in PRESETS else 'spec'}-{key}"
    t0 = time.perf_counter()
    res = run_collect(spec, out)
    if res["flown"]:
        log(f"collected {res['flown']} flights ({res['skipped']} cached) into {out} in {time.perf_counter() - t0:.1f} s")
    return out


def training_data_dirs(cfg: TaskConfig, cache: Path, log: Log) -> dict[str, Path]:
    """``ensure_data`` of every ``[training_sets]`` entry that a used model trains on: name -> folder
    (the default ``[training]`` set is the ``data_dir`` argument of :func:`train_jobs`)."""
    names = dict.fromkeys(cfg.models[m].training for m in used_models(cfg) if cfg.models[m].training)
    return {n: ensure_data(cfg.training_sets[n].collect, cfg.training_sets[n].dataset, cache, log,
                             cfg.rate_hz) for n in names}


def model_data_dir(mname: str, cfg: TaskConfig, data_dir: Path, data_dirs: dict[str, Path] | None) -> Path:
    """The training-flight folder of model ``mname``: ``data_dir`` for the default set, else its set's."""
    t = cfg.models[mname].training
    if t is None:
        return data_dir
    if not data_dirs or t not in data_dirs:
        raise UserError(f"models.{mname}.training = {t!r}: that training set's data were not prepared "
                        "(pass training_data_dirs(cfg, ...) as data_dirs)")
    return data_dirs[t]


def model_key(mname: str, cfg: TaskConfig, data_dir: Path, train_seed: int = 0) -> dict[str, Any]:
    """The cache key of model ``mname`` trained with training seed ``train_seed`` (its seed is the
    model's own ``seed`` + ``train_seed``) on the flights in ``data_dir`` (keyed by their content,
    :func:`ddbench.io.data_digest`, not by the folder's path). Horizon and context come from
    its training set (``[training]`` unless ``models.X.training`` names one); the set's name and label
    are not in the key (the folder is), so a model without ``training`` keeps the key it always had
    (tests/integration/test_training_sets.py pins it)."""
    ms = cfg.models[mname]
    tspec = training_spec(cfg, mname)
    return {"type": ms.type or mname, "preset": ms.preset, "config": ms.config, "seed": ms.seed + int(train_seed),
            "horizon": ms.horizon or tspec.horizon, "context": tspec.context,
            **({"linear_head": True} if ms.linear_head else {}),
            # the flights' content, not their folder: a cache copied to another path is reused
            "data": data_digest(data_dir), "version": package_versions().get("ddbench"), "code": code_hash(),
            # the model's own distribution, version and source hash: a changed plugin retrains
            "component": registry.models.info(ms.type or mname)}


def model_dir(mname: str, cfg: TaskConfig, data_dir: Path, cache: Path, train_seed: int = 0) -> Path:
    key = model_key(mname, cfg, data_dir, train_seed)
    return cache / "models" / f"{key['type']}-{key['preset']}-{config_hash(key)}"


def _train_cached(key: dict[str, Any], data_dir: str, out: str, threads: int = 1,
                  device: str | None = None) -> dict[str, Any]:
    """Train one model into its cache folder; ``resume=True`` continues an interrupted training
    (the folder is keyed by the whole config, so its train-state belongs to this very model)."""

    t0 = time.perf_counter()
    # one trainer per cache entry: another run training the same model is waited for, then reused
    with dir_lock(out, "model cache entry", wait=True, log=lambda m: print(m, file=sys.stderr)):
        if (Path(out) / "model.json").is_file():
            fit = Path(out) / "fit.json"
            f = json.loads(fit.read_text()) if fit.is_file() else {}
            return {"val_rmse_n": float(f.get("val_rmse", float("nan"))), "wall_s": time.perf_counter() - t0,
                    "checkpoint": str(out), "reused": True}
        res = train_model(key["type"], data_dir, key["preset"], out=out, seed=key["seed"], horizon=key["horizon"],
                          config=key["config"], resume=True, threads=threads,
                          linear_head=key.get("linear_head", False), device=device)
    return {**res, "wall_s": time.perf_counter() - t0}


def model_seed(mname: str, cfg: TaskConfig, train_seed: int) -> int:
    """The training seed of the model flown for replicate ``train_seed``: itself for a seed-dependent
    model, the first seed for a deterministic one (one model serves every replicate)."""
    seeds = model_train_seeds(mname, cfg)
    return train_seed if train_seed in seeds else seeds[0]


def train_jobs(cfg: TaskConfig, data_dir: Path, cache: Path, data_dirs: dict[str, Path] | None = None,
               models: list[str] | None = None) -> list[TrainJob]:
    """One TrainJob per (used model, training seed) of ``cfg`` (label = the model's name in the task,
    with its seed when it has several). ``data_dir``: the ``[training]`` flights; ``data_dirs``: those
    of the ``[training_sets]`` (:func:`training_data_dirs`), for models that name one; ``models``: only
    these (default: every used model)."""
    jobs = []
    for m in (used_models(cfg) if models is None else models):
        seeds = model_train_seeds(m, cfg)
        d = model_data_dir(m, cfg, data_dir, data_dirs)
        for s in seeds:
            jobs.append(TrainJob(m if len(seeds) == 1 else f"{m} (train seed {s})", model_key(m, cfg, d, s),
                                 d, model_dir(m, cfg, d, cache, s), model=m, train_seed=s))
    return jobs



def seed_cell_id(cell_id: str, train_seed: int) -> str:
    """The id of a cell's flights with one training seed's model: ``{cell_id}-s{seed}``."""
    return f"{cell_id}-s{train_seed}"


def flight_stem(cell_id: str, trial: int) -> str:
    """File stem of a saved flight: ``{cell_id}_t{trial}``, the cell id a :func:`seed_cell_id` when
    the cell is flown once per training seed (:func:`flight_replicate` reads both back)."""
    return f"{cell_id}_t{trial}"


def flight_replicate(stem: str) -> tuple[int, int]:
    """(training seed, trial) of a :func:`flight_stem`; seed 0 for a cell flown once for every seed,
    (0, 0) for a name of another form."""
    m = re.search(r"(?:-s(\d+))?_t(\d+)$", stem)
    return (int(m[1] or 0), int(m[2])) if m else (0, 0)

@dataclass(frozen=True)
class TrainJob:
    label: str              # how the log names it
    key: dict[str, Any]     # model_key(...)
    data_dir: Path
    out: Path               # model_dir(...)
    model: str = ""         # the model's name in the task
    train_seed: int = 0


def _est_minutes(j: TrainJob) -> float:
    """Rough one-core training minutes (:func:`ddbench.eval.budget.training_minutes`) — used to start the
    longest trainings first."""
    return training_minutes(j.key["type"], j.key["preset"], int(j.key.get("horizon") or 16))


def train_work(job: dict[str, Any]) -> tuple[str, list[dict[str, Any]]]:
    """One training as an executor job (``{"id", "key", "data_dir", "out", "device"}``): for Ray."""
    return job["id"], [_train_cached(job["key"], job["data_dir"], job["out"], device=job.get("device"))]


def train_missing(jobs: list[TrainJob], log: Log, workers: int = 1, *, device: str | None = None,
                  run: Callable | None = None) -> None:
    """Train every job whose checkpoint folder is missing — in parallel on up to ``workers``
    spawned processes (one torch thread each), the slowest presets first; one job, or one worker,
    trains in this process. Jobs with the same folder are trained once. ``device``: cpu | cuda | auto
    (None: auto, :func:`ddbench.device.resolve_device`). ``run``: an executor of :func:`train_work` jobs
    (``ddbench.eval.executors.executor(..., work=train_work)``, e.g. a Ray cluster) instead of the pool."""
    todo, seen = [], set()
    for j in jobs:
        if j.out not in seen and not (j.out / "model.json").is_file():
            todo.append(j)
            seen.add(j.out)
    if not todo:
        return

    def done(j: TrainJob, res: dict[str, Any]) -> None:
        if res.get("reused"):
            log(f"reused {j.label} ({j.key['preset']}): trained meanwhile by another run into {j.out}")
            return
        log(f"trained {j.label} ({j.key['preset']}) in {res['wall_s']:.1f} s: val RMSE {res['val_rmse_n']:.3f} N")

    slow_first = sorted(todo, key=_est_minutes, reverse=True)
    if run is not None:
        by_id = {str(j.out): j for j in slow_first}
        for jid, (res,) in run([{"id": str(j.out), "key": j.key, "data_dir": str(j.data_dir), "out": str(j.out),
                                 "device": device} for j in slow_first]):
            done(by_id[jid], res)
        return
    if workers <= 1 or len(todo) == 1:
        threads = torch.get_num_threads()
        for j in todo:
            done(j, _train_cached(j.key, str(j.data_dir), str(j.out), threads=threads, device=device))
        return

    with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                             initializer=_init_worker, initargs=(1, os.getpid())) as pool:
        futs = {pool.submit(_train_cached, j.key, str(j.data_dir), str(j.out), device=device): j for j in slow_first}
        try:
            for f in as_completed(futs):
                done(futs[f], f.result())
        except BaseException:      # Ctrl-C or a failure: stop the other trainings now (they resume later)
            stop_pool(pool)
            raise


# ---- stage 4: one cell -------------------------------------------------------------------------
def run_cell(job: dict[str, Any]) -> list[dict[str, Any]]:
    """Fly every trial of one cell in lockstep; one record per trial. Never raises for a failed flight."""

    cell, method = job["cell"], job["method"]
    base = {"task": job["task"], "cell_id": cell["cell_id"], "trajectory": cell["trajectory"],
            "payload": cell["payload"], "speed": np.nan if cell["speed"] is None else cell["speed"],
            "wind": cell["wind"], "scenario": cell["scenario"], "reuse": cell["reuse"], "n_reuse": cell["reuse"],
            "method": cell["method"], "model": method.get("model_type") or "", "controller": method["controller"],
            "training_set": job.get("training_set", ""),
            "config_hash": job["config_hash"], "git_revision": job["git_revision"], "versions": job["versions"]}
    try:
        model = load_checkpoint(job["checkpoint"]) if job.get("checkpoint") else None
        if method.get("estimate") is not None:
            est = EstimateSpec.model_validate(method["estimate"])
            model = apply_estimate(model, est)
            base["estimate"] = est.label()
        ctrl = build_controller(method["controller"], method.get("gains", "spec"), method.get("params"),
                                has_model=model is not None)
        spec = FlightSpec(trajectory=cell["trajectory"], speed=cell["speed"], duration=cell.get("duration"),
                          payload=cell["payload"], wind=cell["wind"], scenario=cell["scenario"],
                          payload_events=[tuple(e) for e in cell.get("payload_events", [])], reuse=cell["reuse"],
                          vehicle=cell.get("vehicle", "iris"), a_max=cell.get("a_max"),
                          **{k: cell[k] for k in OPTIONAL_CONDITION_KEYS if k in cell})
        if method.get("adapt"):
            basis = method.get("adapt_basis", "output")
            model = OnlineAdaptedModel(model, method["adapt"], 1.0 / spec.rate_hz, flight_vehicle(spec).mass, basis)
            base["adapt"] = method["adapt"]
            base["adapt_basis"] = basis
        feas = trial_feasibility(spec, job["seeds"])        # max_tw, feasible: known before the flight
        if spec.a_max is not None:                          # speed-scaled path: the rule's outcome

            pf = spec_feasibility(spec)
            base.update(a_max=spec.a_max, path_scale=pf["path_scale"], peak_acc=pf["peak_acc"],
                        peak_tilt_deg=pf["peak_tilt_deg"])
        base["vehicle"] = spec.vehicle
        meta = {"task": job["task"], "method": cell["method"], "cell_id": cell["cell_id"]}
        lat = method.get("latency_ms")
        if lat is not None:
            base["latency_ms"] = str(lat)                # "40.0" or "measured"
        if job.get("lockstep", True):
            res = fly(spec, ctrl, model, job["seeds"], meta=meta, latency_ms=lat)
        else:  # one flight at a time (the baseline of the lockstep speed-up)
            parts = [fly(spec, ctrl, model, [s], meta=meta, latency_ms=lat) for s in job["seeds"]]
            res = type(parts[0])([lg for p in parts for lg in p.logs], [m for p in parts for m in p.metrics],
                                 sum(p.wall_s for p in parts))
    except Exception as err:  # record the failure, keep the matrix going
        msg = f"{type(err).__name__}: {err}".splitlines()[0][:300]
        if job.get("debug"):
            traceback.print_exc()
        return _per_train_seed(job, [
            {**base, "trial": i, "seed": s, "status": "failed", "message": msg, "rmse_m": np.nan,
             "rmse_x": np.nan, "rmse_y": np.nan, "rmse_z": np.nan, "max_error_m": np.nan,
             "pred_rmse_n": np.nan, "truth_rmse_n": np.nan, "crashed": False, "crash_time": np.nan,
             "model_ms": np.nan, "ete": np.nan, "effort": np.nan, "faults": 0, "duration_s": np.nan}
            for i, s in enumerate(job["seeds"])])
    recs = []
    flights_dir = Path(job["out"]) / "flights"
    for i, (seed, m, log) in enumerate(zip(job["seeds"], res.metrics, res.logs)):
        status = "crashed" if m["crashed"] else "ok"
        recs.append({**base, "trial": i, "seed": seed, "status": status, "message": "", **m,
                     "max_tw": feas[i]["max_tw"], "feasible": feas[i]["feasible"]})
        if i < job.get("save_flights", 0):
            log.save(flights_dir / f"{flight_stem(cell['cell_id'], i)}.parquet")
    return _per_train_seed(job, recs)


def _per_train_seed(job: dict[str, Any], recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The records of a cell once per training seed it stands for: a method whose model depends on
    its seed is flown once per seed (one record set each); a method without one (PID, L1, the
    references) is flown once and its records stand for every seed (``train_seed_shared``)."""
    seeds = job.get("record_seeds", [0])
    shared = len(seeds) > 1
    return [{**r, "train_seed": int(s), "train_seed_shared": shared} for s in seeds for r in recs]


# ---- the whole task ----------------------------------------------------------------------------
def _utc_now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def _record_invocation(out: Path, entry: dict[str, Any]) -> list[dict[str, Any]]:
    """Append (or, with the same ``start`` and ``pid``, update) this invocation in ``RUN/invocations.json``: a run
    made in pieces (``--resume``) keeps every piece's wall time, where ``summary.json`` holds the
    last one only. An invocation that was killed keeps ``end = null``."""

    path = out / "invocations.json"
    runs = json.loads(path.read_text()) if path.is_file() else []
    runs = [r for r in runs if (r.get("start"), r.get("pid")) != (entry["start"], entry["pid"])] + [entry]
    write_json(path, runs)
    return runs


def _record_training(out: Path, jobs_t: list[TrainJob]) -> None:
    """``RUN/training.json``: each trained model's training wall time, validation RMSE and device, read
    from its cache entry's ``fit.json`` and ``model.json`` (the time it took when it was trained, in
    whichever invocation; the device it trained on)."""

    rows = []
    for j in jobs_t:
        fit, meta = j.out / "fit.json", j.out / "model.json"
        if fit.is_file():
            f = json.loads(fit.read_text())
            device = json.loads(meta.read_text()).get("device") if meta.is_file() else None
            rows.append({"model": j.model, "train_seed": j.train_seed, "cache_entry": f"models/{j.out.name}",
                         "training_wall_s": round(float(f.get("wall_s", 0.0)), 1), "val_rmse_n": f.get("val_rmse"),
                         "device": device})
    total = round(sum(r["training_wall_s"] for r in rows), 1)
    write_json(out / "training.json", {"training_wall_s_total": total, "trainings": rows})


def run_job(job: dict[str, Any]) -> tuple[str, list[dict[str, Any]]]:
    """The executors' ``work``: a cell job (its trials' records) or a prediction job (``kind =
    "prediction"``: one trained model's prediction rows), with its id."""
    if job.get("kind") == "prediction":
        return job["id"], score_prediction(job)
    return job["cell"]["cell_id"], run_cell(job)


def score_prediction(job: dict[str, Any]) -> list[dict[str, Any]]:
    """The prediction rows of one trained model on the held-out flights (``job``: checkpoint, test_dir,
    n_samples, seed, the row's labels and the training seeds it stands for): an executor job like a
    cell, so a task's models are scored in parallel. The scores depend on the model and the flights
    only (``evaluate_model`` seeds each flight's draws), not on which worker runs the job."""

    model = load_checkpoint(job["checkpoint"])
    shared = len(job["stands_for"]) > 1
    rows = []
    for r in evaluate_model(model, load_logs(job["test_dir"]), n_samples=job["n_samples"], seed=job["seed"]):
        row = {"model": model.name, **job["row"], **r}
        rows += [{**row, "train_seed": s, "train_seed_shared": shared} for s in job["stands_for"]]
    return rows


def run_matrix(task: str | Path | TaskConfig, out: str | Path, **kw: Any) -> dict[str, Any]:
    """Run a task matrix into ``out`` (:func:`_run_matrix`) holding the lock on ``out``
    (:meth:`ResultStore.locked`): a second run into the same folder exits 2 naming this one's PID; with
    ``resume`` it waits for the holder instead, then resumes, reusing the holder's finished cells and
    (through the cache) its models."""

    locked = getattr(ResultStore, "locked", None)       # a stand-in store (a test's dry run) has no lock
    resume = bool(kw.get("resume", False))
    log = kw.get("log") or (lambda m: print(m, file=sys.stderr))
    # joined before the lock is taken: an address nothing Ray answers at fails before anything is written
    with ray_session(kw.get("executor", "local"), kw.get("workers", 2), kw.get("address")), \
            locked(out, wait=resume, log=log) if locked is not None else contextlib.nullcontext():
        return _run_matrix(task, out, **kw)


def _score_predictions(cfg: TaskConfig, ckpts: dict, out: Path, resume: bool, cache: Path, log: Log, run) -> None:
    """``RUN/prediction.parquet``: every trained model scored on the held-out flights (one ``run`` job per
    model), unless a resumed run already has it."""
    pred_path = out / "prediction.parquet"
    if not (resume and pred_path.is_file()):
        test_dir = ensure_data(cfg.prediction.collect, cfg.prediction.dataset, cache, log, cfg.rate_hz)
        pjobs = []
        for (mname, ts), ck in ckpts.items():
            meths = [k for k, ms in cfg.methods.items() if ms.model == mname]
            # a deterministic model stands for every training seed (as in the records)
            stands_for = cfg.train_seeds if len(model_train_seeds(mname, cfg)) == 1 else [ts]
            pjobs.append({"kind": "prediction", "id": f"prediction:{mname}:{ts}", "checkpoint": str(ck),
                          "test_dir": str(test_dir), "n_samples": cfg.prediction.n_samples, "seed": cfg.seed,
                          "row": {"model_key": mname, "method": meths[0],
                                  "training_set": method_training_label(cfg, meths[0])},
                          "stands_for": [int(s) for s in stands_for]})
        scored = dict(run(pjobs))   # one job per trained model
        rows = [r for j in pjobs for r in scored[j["id"]]]                # in the models' order

        with atomic_path(pred_path) as tmp:
            pd.DataFrame(rows).to_parquet(tmp, index=False)
        log(f"prediction evaluation of {len(pjobs)} trained models on the held-out flights -> {pred_path}")


def _cell_jobs(cfg: TaskConfig, ckpts: dict, data_dir, data_dirs: dict, out: Path, resume_store, debug: bool,
               lockstep: bool) -> tuple[list[dict[str, Any]], int, list[str]]:
    """(the cell jobs to fly, how many a resumed run skips, every cell id): one job per cell and training
    seed it flies, each with its config hash (``resume_store``: the store of a resumed run, else None)."""
    rev, versions = git_revision(), package_versions()

    versions_s = json.dumps(versions, sort_keys=True)
    jobs, skipped, all_ids = [], 0, []
    for cell0 in cells(cfg):
        ms = cfg.methods[cell0["method"]]
        # the same trial seeds for every training seed: trials pair across seeds and methods
        seeds = trial_seeds(cfg.seed, cfg.name, cell0["cond_id"], cfg.trials)
        fly_seeds = method_fly_seeds(ms, cfg)
        for ts in fly_seeds:
            # tuned gains may differ per training seed (tune.method_gains: "tuned:DIR/seed-{train_seed}")
            preset, params = method_gains(ms.gains, ms.controller, ms.params, f"methods.{cell0['method']}.gains",
                                          train_seed=ts)
            mseed = model_seed(ms.model, cfg, ts) if ms.model else None
            method = {"controller": ms.controller, "gains": preset, "params": params,
                      "model_type": (cfg.models[ms.model].type or ms.model) if ms.model else None}
            if ms.latency_ms is not None:                # only when set: other hashes stay as they were
                method["latency_ms"] = ms.latency_ms
            if ms.estimate is not None:
                method["estimate"] = ms.estimate.model_dump(mode="json")
            if ms.adapt != "none":                       # only when set: other hashes stay as they were
                method["adapt"] = ms.adapt
                if ms.adapt_basis != "output":
                    method["adapt_basis"] = ms.adapt_basis
            cell = dict(cell0)
            if len(fly_seeds) > 1:
                cell["cell_id"] = seed_cell_id(cell0["cell_id"], ts)
            record_seeds = [ts] if len(fly_seeds) > 1 else list(cfg.train_seeds)
            ck = ckpts.get((ms.model, mseed)) if ms.model else None
            h = config_hash({"cell": cell, "method": method,
                             "model": model_key(ms.model, cfg, model_data_dir(ms.model, cfg, data_dir, data_dirs),
                                                mseed) if ms.model else None,
                             "seeds": seeds, "record_seeds": record_seeds, "task": cfg.name,
                             **({} if lockstep else {"lockstep": False})})
            all_ids.append(cell["cell_id"])
            if resume_store is not None and resume_store.has(cell["cell_id"], h):
                skipped += 1
                continue
            jobs.append({"cell": cell, "method": method, "checkpoint": str(ck) if ck else None, "seeds": seeds,
                         "record_seeds": record_seeds, "task": cfg.name, "config_hash": h, "git_revision": rev,
                         "versions": versions_s, "out": str(out), "save_flights": cfg.save_flights, "debug": debug,
                         "lockstep": lockstep, "training_set": method_training_label(cfg, cell0["method"])})
    return jobs, skipped, all_ids


def _run_matrix(task: str | Path | TaskConfig, out: str | Path, *, executor: str = "local", workers: int = 2,
                resume: bool = False, address: str | None = None, cache: str | Path | None = None,
                log: Log = lambda s: None, progress_factory=None, debug: bool = False,
                lockstep: bool = True, threads: int = 1, device: str | None = None) -> dict[str, Any]:
    """``threads``: torch threads of each worker (1: oversubscribed threads were measured 13x slower).
    ``executor`` "ray": the trainings, prediction scores and cells all run on the Ray cluster at ``address``
    (a shared filesystem holds ``out`` and ``cache``); ``device``: where the models train (cpu | cuda | auto)."""

    cfg = task if isinstance(task, TaskConfig) else load_task(task)
    lockstep = lockstep and cfg.lockstep
    out = Path(out)
    store = ResultStore(out)
    if store.any_records() and not resume:
        raise UserError(f"{out}: already holds results; pass --resume to continue it or choose another --out")
    cache = Path(cache) if cache is not None else default_cache()
    t0 = time.perf_counter()
    write_json(out / "task.json", cfg.model_dump(mode="json"))
    invocation = {"start": _utc_now(), "pid": os.getpid(), "end": None, "git_revision": git_revision(),
                  "code": code_hash(), "executor": executor, "workers": workers}
    _record_invocation(out, invocation)
    components = {"models": {m: registry.models.info(cfg.models[m].type or m) for m in used_models(cfg)},
                  "controllers": {c: registry.controllers.info(c) for c in sorted({ms.controller for ms in
                                                                                  cfg.methods.values()})}}
    write_json(out / "provenance.json", provenance(cfg, cfg.seed, executor=executor, workers=workers,
                                                   components=components))

    data_dir = ensure_data(cfg.training.collect, cfg.training.dataset, cache, log, cfg.rate_hz) if cfg.models else None
    data_dirs = training_data_dirs(cfg, cache, log) if data_dir is not None else {}
    jobs_t = train_jobs(cfg, data_dir, cache, data_dirs) if data_dir is not None else []
    train_missing(jobs_t, log, workers=workers, device=device,
                  run=make_executor(executor, workers, address, threads, work=train_work) if executor != "local" else None)
    if jobs_t:
        _record_training(out, jobs_t)
    ckpts = {(j.model, j.train_seed): j.out for j in jobs_t}

    if cfg.prediction is not None and ckpts:
        _score_predictions(cfg, ckpts, out, resume, cache, log, make_executor(executor, workers, address, threads, work=run_job))
    jobs, skipped, all_ids = _cell_jobs(cfg, ckpts, data_dir, data_dirs, out, store if resume else None, debug,
                                        lockstep)
    # longest cells first: better packing on the pool
    jobs.sort(key=lambda j: 0 if j["cell"]["trajectory"] == "hover" else 1)
    run = make_executor(executor, workers, address, threads, work=run_job)
    bar = progress_factory(len(jobs)) if progress_factory else None
    for cell_id, recs in run(jobs):
        store.write_cell(cell_id, recs)
        if bar:
            bar(cell_id)
    df = store.consolidate(all_ids)
    wall = time.perf_counter() - t0
    summary = {"task": cfg.name, "out": str(out), "cells": len(all_ids), "run": len(jobs), "skipped": skipped,
               "lockstep": lockstep, "workers": workers, "executor": executor,
               "records": int(len(df)), "wall_s": round(wall, 2),
               "records_per_min": round(len(df) / max(wall, 1e-9) * 60, 1) if jobs else None,
               "failed": int((df["status"] == "failed").sum()) if len(df) else 0,
               "crashed": int(df["crashed"].sum()) if len(df) else 0}
    write_json(out / "summary.json", summary)
    _record_invocation(out, {**invocation, "end": _utc_now(), "wall_s": round(wall, 2), "cell_jobs_run": len(jobs),
                             "cell_jobs_skipped": skipped})
    if summary["records"] and summary["failed"] == summary["records"]:   # exit 3, not a table of NaNs

        first = str(df.loc[df["status"] == "failed", "message"].iloc[0])
        raise RunFailedError(f"{out}: every flight failed ({summary['failed']} of {summary['records']} records, "
                             f"kept in {out / 'records.parquet'}); the first: {first}")
    return summary
