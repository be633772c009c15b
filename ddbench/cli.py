"""``ddbench`` command-line interface (typer).

Conventions: every command that reports figures takes ``--json`` and then prints exactly one JSON
object on stdout (logs and progress go to stderr). Bad input prints one line naming the
file/field/value and what was expected, and exits with code 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
import typer
from rich.console import Console
from rich.markup import escape
from rich.panel import Panel
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ddbench import benchmarks, catalog, registry
from ddbench.accel.backend import check_choice
from ddbench.analysis import toy as toy_mod
from ddbench.analysis.figures import density_figure, segment_model_samples, tsne_figure
from ddbench.analysis.multimodality import analyse
from ddbench.analysis.sim_to_real import check_options, compare, fly_from_logs, format_report, write_outputs
from ddbench.benchmarks import SCRIPTS, description
from ddbench.cache_transfer import export_cache, import_cache
from ddbench.data.collect import collect, load_spec, plan
from ddbench.data.features import FeatureSpec
from ddbench.data.flightlog import FlightLog, load_logs
from ddbench.data.importers import import_log, save_logs
from ddbench.data.importers.thrust_id import identify
from ddbench.data.summary import format_summary, show
from ddbench.device import resolve_device
from ddbench.errors import UserError
from ddbench.eval import calibrate as cal
from ddbench.eval.closed_loop import check_flyable, flight_vehicle
from ddbench.eval.closed_loop import fly as run_fly
from ddbench.eval.executors import check_ray_address
from ddbench.eval.ladder import ladder_rungs, run_ladder
from ddbench.eval.matrix import build_controller, default_cache, run_matrix
from ddbench.eval.prediction import HORIZON_STEPS, evaluate, summary
from ddbench.eval.task import builtin_tasks, builtin_tasks_dir, check_feature_layer, load_task
from ddbench.eval.validate import check_collect, check_fly
from ddbench.io import LOCK_NAME, disk_full, ensure_dir, is_disk_full, write_json, write_text
from ddbench.models.checkpoint import load_checkpoint
from ddbench.models.online import OnlineAdaptedModel, check_adapt, check_adapt_basis
from ddbench.progress import LineBars, LineProgress
from ddbench.provenance import backend_of, provenance
from ddbench.report.benchmarks import write_benchmarks
from ddbench.report.compare import compare_results
from ddbench.report.figures import make_figures
from ddbench.report.flight_plot import flight_plot
from ddbench.report.html import write_html
from ddbench.report.readme import INDEX_NAME, write_readme
from ddbench.report.run_tables import make_tables
from ddbench.reproduce import check_reproduce, reproduce
from ddbench.testing import check_model
from ddbench.train import train_model
from ddbench.tune import tune as run_tune

app = typer.Typer(name="ddbench", help="Benchmark learned quadrotor residual models and adaptive controllers.",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
err_console = Console(stderr=True)
_STATE: dict[str, Any] = {"debug": False}


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors."),
          threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                                help="torch/OpenMP threads (default: $OMP_NUM_THREADS or 1)")) -> None:

    _STATE["debug"] = debug
    # One thread unless asked: on 2 shared cores oversubscribed threads were measured 13× slower.
    # Set before torch is imported so its intra-op pool is sized from it.
    os.environ["OMP_NUM_THREADS"] = str(threads or os.environ.get("OMP_NUM_THREADS") or 1)


def emit(obj: dict[str, Any], as_json: bool, human: Optional[str] = None) -> None:
    """Print one JSON object on stdout (``--json``) or the human-readable text."""
    if as_json:  # strict JSON: NaN/inf become null so any consumer (jq, JS) can parse it
        sys.stdout.write(json.dumps(_finite(obj), default=_default, sort_keys=True, allow_nan=False) + "\n")
    else:
        # plain write: rich would eat LaTeX brackets as markup and wrap long CSV lines
        sys.stdout.write((human if human is not None else json.dumps(obj, indent=2, default=_default)) + "\n")


def _finite(o: Any) -> Any:

    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, np.generic):
        return _finite(o.item())
    if isinstance(o, np.ndarray):
        return _finite(o.tolist())
    return o


def _default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ---------------------------------------------------------------------------------------------
@app.command("list")
def list_cmd(kind: str = typer.Argument("all", help="models | controllers | trajectories | winds | vehicles | scenarios | all"),
             as_json: bool = typer.Option(False, "--json")) -> None:
    """List registered components."""

    out = catalog.listing(kind)
    emit(out, as_json, catalog.format_listing(out))



# ---- progress helpers --------------------------------------------------------------------------
#: seconds between progress lines when stderr is not a terminal (``train --progress-every`` sets its own)
PROGRESS_EVERY_S = 30.0


def _progress():
    """A live bar on a terminal; periodic one-line records otherwise (a log file or pipe, where a
    bar would print nothing until it ends: :class:`ddbench.progress.LineBars`)."""

    if not err_console.is_terminal:

        return LineBars(_line, PROGRESS_EVERY_S)

    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=err_console,
                    transient=False)


def _log(msg: str) -> None:
    err_console.print(msg, markup=False, highlight=False)


def _line(msg: str) -> None:
    """One unwrapped line on stderr (a progress record)."""
    err_console.print(msg, markup=False, highlight=False, soft_wrap=True)


def _out_dir(path: Optional[Path], *, file: bool = False) -> None:
    """Create an ``--out`` folder (or a ``--out`` file's folder) before any work: one-line exit 2
    when it cannot be created (:func:`ddbench.io.ensure_dir`)."""

    if path is None:
        return
    if file and path.is_dir():
        raise UserError(f"--out {path}: is a folder, expected a file name")
    target = path.parent if file else path
    new = [q for q in [target, *target.parents] if not q.exists()]   # removed again if the command fails empty
    ensure_dir(target, "--out" if not file else f"--out {path}: folder")
    _STATE.setdefault("created", []).extend(new)


def _remove_empty_outs() -> None:
    """Remove the ``--out`` folders this command created when it failed before writing into them (a
    folder holding only a released run lock counts as empty), deepest first."""

    for q in sorted(set(_STATE.get("created") or []), key=lambda q: len(q.parts), reverse=True):
        try:
            if q.is_dir() and [c.name for c in q.iterdir()] == [LOCK_NAME]:
                (q / LOCK_NAME).unlink()
            q.rmdir()                       # only if empty
        except OSError:
            pass
    _STATE["created"] = []


def _file_arg(path: Path, what: str) -> Path:
    """An argument that must be a file: a folder there is one line saying so (not "no such file")."""
    if path.is_dir():
        raise UserError(f"{path}: is a folder; expected {what}")
    return path


data_app = typer.Typer(help="Collect, import and inspect flight logs.", no_args_is_help=True)
eval_app = typer.Typer(help="Evaluate models (prediction) and run task matrices.", no_args_is_help=True)
report_app = typer.Typer(help="Tables and figures from a results directory.", no_args_is_help=True)
mm_app = typer.Typer(help="Multimodality of the residual H (paper Appendix A).", no_args_is_help=True)
check_app = typer.Typer(help="Contract checks for components (plugins included).", no_args_is_help=True)
cache_app = typer.Typer(help="Move the artefact cache (trained models, collected data) to another machine.",
                        no_args_is_help=True)
app.add_typer(data_app, name="data")
app.add_typer(eval_app, name="eval")
app.add_typer(report_app, name="report")
app.add_typer(mm_app, name="multimodality")
app.add_typer(check_app, name="check")
app.add_typer(cache_app, name="cache")


# ---- fly ---------------------------------------------------------------------------------------
BACKEND_HELP = ("ddpm: native | eager | auto — the compiled sampler and training tape, plain PyTorch, or native "
                "where it can run (a fallback warns with its reason; default: the model's config, auto)")


def _check_backend(backend: str) -> str:

    return check_choice(backend, "--backend")


def _backend_override(model: str, backend: str) -> dict[str, Any]:
    """{"backend": ...} for a model that has one; ``native`` for one that has not is an error."""

    _check_backend(backend)
    if getattr(registry.models.get(model), "has_backend", False):
        return {"backend": backend}
    if backend == "native":
        raise UserError(f"--backend native: model '{model}' has no native backend (use auto or eager)")
    return {}


@app.command()
def fly(controller: str = typer.Option("pid", help="ac | smc | rc | l1 | pid | any registered controller"),
        model: Optional[str] = typer.Option(None, help="registered model name (needs --checkpoint)"),
        checkpoint: Optional[Path] = typer.Option(None, help="checkpoint directory written by `ddbench train`"),
        trajectory: str = typer.Option("hover"), payload: float = typer.Option(0.0, help="kg"),
        speed: Optional[float] = typer.Option(None, help="mean speed, m/s"),
        duration: Optional[float] = typer.Option(None, help="hover duration, s"),
        wind: str = typer.Option("none"), scenario: str = typer.Option("nominal"),
        vehicle: str = typer.Option("iris", help="iris or a vehicle TOML"),
        seed: int = typer.Option(0), trials: int = typer.Option(1, min=1, help="lockstep trials (seed, seed+1, …)"),
        gains: str = typer.Option("spec", help="controller gain preset: spec (from the vehicle's [position_loop]) | paper | reference-code"),
        gain: list[str] = typer.Option([], "--gain", help="NAME=VALUE: a controller keyword over the preset, "
                                       "e.g. --gain kp=[4,4,6] --gain ki_max=20 (repeatable; a TOML value)"),
        reuse: int = typer.Option(1, min=1, help="predictions used from one model sample"),
        adapt: str = typer.Option("none", help="adapt the model's estimate online: none | rls | kalman "
                                  "(a last layer over its output; ddbench/models/online.py)"),
        adapt_basis: str = typer.Option("output", help="what --adapt adapts: output (a layer over the model's "
                                        "output, any model) | features (the model's own last layer: ridge, "
                                        "sn-dnn, gpt, linear-head models)"),
        payload_step: Optional[str] = typer.Option(None, help="TIME:KG mid-flight payload change, e.g. 10:0.4"),
        out: Optional[Path] = typer.Option(None, help="folder for the flight log(s) and plot"),
        device: Optional[str] = typer.Option(None, help="cpu | cuda | auto (default auto: a GPU when torch sees one)"),
        backend: Optional[str] = typer.Option(None, help=BACKEND_HELP),
        as_json: bool = typer.Option(False, "--json")) -> None:
    """Fly one condition and report RMS tracking error, max error, crash, model time and ETE."""

    events = _payload_events(payload_step)
    # the task loader's validation (ddbench.eval.validate): one line naming the option, before any work
    spec = check_fly({"trajectory": trajectory, "speed": speed, "duration": duration, "payload": payload,
                      "wind": wind, "scenario": scenario, "vehicle": vehicle, "payload_events": events,
                      "reuse": reuse}, controller=controller, gains=gains, has_model=checkpoint is not None,
                     params=parse_gains(gain))
    mdl = _fly_model(spec, model, checkpoint, backend, device, adapt, adapt_basis)
    ctrl = build_controller(controller, gains, parse_gains(gain), has_model=mdl is not None)
    _out_dir(out)
    with _progress() as prog:                      # over simulated seconds
        task = prog.add_task("flight (sim s)", total=spec.duration or None)
        res = run_fly(spec, ctrl, mdl, [seed + i for i in range(trials)],
                      progress=lambda t, total: prog.update(task, completed=round(t, 1), total=round(total, 1)))
        prog.update(task, completed=prog.tasks[0].total or 0)
    files = []
    if out is not None:
        setup = {**spec.model_dump(mode="json"), "controller": controller, "gains": gains,
                 "checkpoint": str(checkpoint) if checkpoint else None, "adapt": adapt, "adapt_basis": adapt_basis}
        files = _save_flights(out, res, setup, mdl, backend, f"{controller}_{trajectory}", seed, trials)
    emit(*_fly_summary(res, controller, mdl, trajectory, files, as_json))


def _payload_events(payload_step: str | None) -> list[tuple[float, float]]:
    """``--payload-step TIME:KG`` as one (s, kg) event (none without the option)."""
    if not payload_step:
        return []
    try:
        ts, kg = payload_step.split(":")
        return [(float(ts), float(kg))]
    except ValueError:
        raise UserError(f"--payload-step: expected TIME:KG, e.g. 10:0.4 (got {payload_step!r})") from None


def _fly_model(spec, model: str | None, checkpoint: Path | None, backend: str | None, device: str | None,
               adapt: str, adapt_basis: str):
    """The model ``fly`` flies (None without ``--checkpoint``): loaded, checked, on its device, and wrapped for
    online adaptation when ``--adapt`` asks; every bad option is a one-line UserError."""

    if model is not None and checkpoint is None:

        registry.models.get(model)
        raise UserError(f"--model {model} needs --checkpoint DIR (train one with `ddbench train --model {model}`)")
    if backend is not None:
        _check_backend(backend)
    mdl = load_checkpoint(checkpoint, backend=backend) if checkpoint is not None else None
    if mdl is not None and model is not None and mdl.name != model:
        raise UserError(f"{checkpoint}: checkpoint is of model '{mdl.name}', not '{model}'")
    check_adapt(adapt, "--adapt")
    check_adapt_basis(adapt_basis, "--adapt-basis")
    if adapt != "none" and mdl is None:
        raise UserError("--adapt needs a model to adapt (--checkpoint DIR)")
    if adapt_basis != "output" and adapt == "none":
        raise UserError("--adapt-basis: nothing is adapted; give it with --adapt rls or --adapt kalman")

    if mdl is None:
        if device is not None:
            resolve_device(device, ("cpu", "cuda"))   # a bad --device is an error even without a model
        return None

    check_flyable(mdl)
    mdl.to_device(resolve_device(device, tuple(mdl.devices)))
    if adapt != "none":

        mdl = OnlineAdaptedModel(mdl, adapt, 1.0 / spec.rate_hz, flight_vehicle(spec).mass, adapt_basis)
    return mdl


def _save_flights(out: Path, res, setup: dict[str, Any], mdl, backend: str | None, stem: str, seed: int,
                  trials: int) -> list[str]:
    """``fly --out``: provenance.json, then each trial's log (Parquet) and plot (PNG); the files written."""

    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "provenance.json", provenance(
        setup, seed, trials=trials, device=mdl.device if mdl is not None else None, sim=res.extra.get("sim"),
        backend=backend_of(mdl)))
    files = []
    for i, log in enumerate(res.logs):
        name = f"{stem}_s{seed + i}"
        files.append(str(log.save(out / f"{name}.parquet")))
        files.append(str(flight_plot(log, out / f"{name}.png")))
    return files


def _fly_summary(res, controller: str, mdl, trajectory: str, files: list[str], as_json: bool):
    """(JSON object, human line, as_json) of a ``fly`` result: means over trials of the finite figures."""
    m = res.metrics

    def _mean(vals):
        vals = np.asarray(vals, dtype=float)
        vals = vals[np.isfinite(vals)]
        return float(vals.mean()) if len(vals) else float("nan")

    agg = {k: _mean([r[k] for r in m]) for k in ("rmse_m", "max_error_m", "model_ms", "ete", "pred_rmse_n")}
    obj = {"controller": controller, "model": mdl.name if mdl else None, "trajectory": trajectory,
           **agg, "crashed": any(r["crashed"] for r in m), "crashes": int(sum(r["crashed"] for r in m)),
           "faults": int(sum(r["faults"] for r in m)), "trials": m, "files": files,
           "sim_s": float(res.logs[0].t[-1]), "wall_s": res.wall_s}
    model_part = (f", model {agg['model_ms']:.2f} ms, ETE {agg['ete']:.3f}" if np.isfinite(agg["model_ms"]) else "")
    human = (f"{controller}{'+' + mdl.name if mdl else ''} on {trajectory}: RMSE {agg['rmse_m']:.4f} m, "
             f"max {agg['max_error_m']:.3f} m, crashed {obj['crashes']}/{len(m)}{model_part}, "
             f"faults {obj['faults']}, wall {res.wall_s:.1f} s")
    return obj, as_json, human


def parse_gains(items: list[str]) -> dict[str, Any]:
    """``--gain NAME=VALUE`` options as controller keywords; VALUE is a TOML value (number, list, string)."""

    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name.isidentifier():
            raise UserError(f"--gain {item!r}: expected NAME=VALUE, e.g. --gain kp=[4,4,6]")
        try:
            out[name] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[name] = text.strip()           # a bare word: the controller's own validation judges it
    return out


# ---- data --------------------------------------------------------------------------------------
SMOOTHER_HELP = ("how the acceleration a is obtained: logged (the log's own columns; default when it has them) | "
                 "kalman-rts (Kalman/RTS smoother on velocity; default otherwise) | savgol (Savitzky-Golay "
                 "derivative of velocity) | gradient (central differences); recorded in the flights' metadata")


@data_app.command("collect")
def data_collect(spec: Optional[Path] = typer.Option(None, help="collect spec TOML"),
                 preset: Optional[str] = typer.Option(None, help="paper-train | paper-test | quick-train | …"),
                 out: Path = typer.Option(..., help="output folder (one Parquet per flight)"),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """Fly the PID controller over a spec and write one flight log per flight (resumable)."""

    cs = load_spec(spec, preset)

    check_collect(str(spec) if spec is not None else preset, "--spec" if spec is not None else "--preset")
    _out_dir(out)
    n = len(plan(cs))
    with _progress() as prog:
        task = prog.add_task("flights", total=n)
        res = collect(cs, out, progress=lambda done, total, name: prog.update(task, completed=done))
        prog.update(task, completed=n)
    emit(res, as_json, f"{res['flights']} flights in {out} ({res['flown']} flown, {res['skipped']} already there), "
                       f"{res['wall_s']:.1f} s")


@data_app.command("import")
def data_import(file: Path = typer.Argument(..., help="ULog, CSV or Parquet flight log"),
                fmt: str = typer.Option(..., "--format", help="ulog | csv | parquet"),
                mapping: Optional[Path] = typer.Option(None, help="column-mapping TOML (csv/parquet)"),
                vehicle: Optional[str] = typer.Option(None, help="vehicle name or TOML (its mass converts thrust "
                                                      "and is m̄'s default; ULog default iris)"),
                mass: Optional[float] = typer.Option(None, help="vehicle mass, kg (overrides mapping and vehicle)"),
                rate: Optional[float] = typer.Option(None, help="resample rate, Hz (default: the log's own rate, "
                                                     "1 / median dt of its time stamps)"),
                m_bar: Optional[float] = typer.Option(None, help="nominal mass m̄, kg (default: the vehicle mass)"),
                hover_thrust: Optional[float] = typer.Option(None, help="normalised hover thrust (csv, kind normalised)"),
                align: Optional[str] = typer.Option(None, help="next: H_t = u_t - m̄ a_(t+1) (default) | same: u_t - m̄ a_t"),
                smoother: Optional[str] = typer.Option(None, help=SMOOTHER_HELP),
                target_column: Optional[str] = typer.Option(None, help=(
                    "csv/parquet: a logged force (N, world) as the target H instead of u - m̄ a: a vector "
                    "column NAME (NAME_x/_y/_z, NAME.x/.y/.z, NAME[0..2] or \"[fx, fy, fz]\" cells) or X,Y,Z")),
                target_kind: str = typer.Option("external", help=(
                    "external: the column is the external force f on the vehicle, H = m̄ g ẑ - f | "
                    "residual: the column is H itself")),
                thrust_model: Optional[Path] = typer.Option(None, help="thrust model JSON from `ddbench data identify` "
                                                            "(T = sum f(motor command), replaces the mapping's/ULog's)"),
                whole_log: bool = typer.Option(False, help="ULog: keep ground time too (default: airborne runs only)"),
                out: Path = typer.Option(...), as_json: bool = typer.Option(False, "--json")) -> None:
    """Import a real flight log into the flight-log format (same as simulated flights).

    The resample rate, the acceleration smoother, the thrust conversion and the target used are printed
    and recorded in each flight's metadata (rate_source, smoother, thrust_source, H_source)."""

    _file_arg(file, f"a {fmt} flight log file")

    kw = {"airborne_only": False} if whole_log else {}
    _out_dir(out)
    logs = import_log(file, fmt, vehicle=vehicle, mapping=mapping, rate_hz=rate, m_bar=m_bar, mass=mass,
                      hover_thrust=hover_thrust, align=align, smoother=smoother, target_column=target_column,
                      target_kind=target_kind, thrust_model=thrust_model, **kw)
    paths = save_logs(logs, file, out)
    keys = ("rate_hz", "rate_source", "smoother", "smoother_source", "a_source", "thrust_source", "H_source",
            "target_vs_derived_rmse_n")
    flights = [{"file": str(p), **{k: lg.meta.get(k) for k in keys}} for p, lg in zip(paths, logs)]
    lines = []
    for f in flights:
        lines.append(f"wrote {f['file']}: {f['rate_hz']:.6g} Hz ({f['rate_source']}), smoother {f['smoother']} "
                     f"({f['smoother_source']}), thrust {f['thrust_source']}, target {f['H_source']}")
        if f["target_vs_derived_rmse_n"]:
            d = f["target_vs_derived_rmse_n"]
            lines.append(f"  logged target vs derived u - m̄ a: RMS difference x {d['x']:.3f}, y {d['y']:.3f}, "
                         f"z {d['z']:.3f} N")
    emit({"files": [str(p) for p in paths], "flights": flights}, as_json, "\n".join(lines))


@data_app.command("identify")
def data_identify(logs: list[Path] = typer.Argument(..., help="flight logs: raw logs with --format (imported "
                                                    "in memory), else imported flight-log Parquet files or folders"),
                  fmt: Optional[str] = typer.Option(None, "--format", help="ulog | csv | parquet (raw logs)"),
                  mapping: Optional[Path] = typer.Option(None, help="column-mapping TOML (csv/parquet)"),
                  vehicle: Optional[str] = typer.Option(None, help="vehicle name or TOML (its mass)"),
                  mass: Optional[float] = typer.Option(None, help="vehicle mass, kg (default: the import's)"),
                  rate: Optional[float] = typer.Option(None, help="resample rate, Hz (default: the log's own)"),
                  smoother: Optional[str] = typer.Option(None, help=SMOOTHER_HELP),
                  fit: str = typer.Option("poly", "--fit", help="poly: T = sum_i f(s_i), f a polynomial of "
                                          "--degree | kf: T = k_f sum_i s_i^2"),
                  degree: int = typer.Option(2, help="polynomial degree (poly)"),
                  min_height: Optional[float] = typer.Option(None, help="use rows at least this many m above the "
                                                             "flight's lowest point (against ground contact)"),
                  trim: float = typer.Option(0.0, help="drop this many s at each end of every flight"),
                  out: Optional[Path] = typer.Option(None, help="write the thrust model JSON here (for "
                                                     "`data import --thrust-model`)"),
                  as_json: bool = typer.Option(False, "--json")) -> None:
    """Identify the thrust model T(motor commands) by least squares, T_meas = m · b3·(a + g z), and
    report its fit error (RMSE N, R²) beside the thrust the import used."""

    flights = []
    if fmt is not None:

        for f in logs:
            _file_arg(f, f"a {fmt} flight log file")
            flights += import_log(f, fmt, vehicle=vehicle, mapping=mapping, rate_hz=rate, mass=mass,
                                  smoother=smoother)
    else:

        if mapping is not None or vehicle is not None or rate is not None or smoother is not None:
            raise UserError("--mapping/--vehicle/--rate/--smoother apply to raw logs: give --format too")
        for f in logs:
            if f.is_dir():
                flights += load_logs(f)
            elif f.suffix == ".parquet":
                flights.append(FlightLog.load(f))
            else:
                raise UserError(f"{f}: not an imported flight log (.parquet or a folder); for a raw log give "
                                f"--format ulog|csv|parquet")
    _out_dir(out, file=True)
    model = identify(flights, fit, degree, mass=mass, min_height=min_height, trim_s=trim)
    if out is not None:
        model.save(out)
    r, imp = model.fit, model.fit["imported_thrust"]
    human = (f"{model.equation()}\nfit over {r['samples']} samples of {r['flights']} flight(s): RMSE {r['rmse_n']:.4f} N, "
             f"R² {r['r2']:.4f} (measured thrust {r['thrust_mean_n']:.3f} ± {r['thrust_std_n']:.3f} N)\n"
             f"thrust the import used: RMSE {imp['rmse_n']:.4f} N, R² {imp['r2']:.4f}, bias {imp['bias_n']:+.4f} N"
             + (f"\nwrote {out}" if out is not None else ""))
    emit({**model.to_dict(), "equation": model.equation(), "out": str(out) if out else None}, as_json, human)


@data_app.command("show")
def data_show(directory: Path = typer.Argument(...), plots: Optional[Path] = typer.Option(None, help="folder for PNGs"),
              as_json: bool = typer.Option(False, "--json")) -> None:
    """Summary table (flights, duration, rates, H statistics) and plots of a flight-log folder."""

    res = show(directory, plots)
    emit(res, as_json, format_summary(res))


# ---- train -------------------------------------------------------------------------------------
@app.command()
def train(model: str = typer.Option(..., help="registered model name"),
          data: Path = typer.Option(..., help="flight-log folder or saved dataset"),
          preset: str = typer.Option("tiny", help="paper | cpu | tiny"),
          seed: int = typer.Option(0), horizon: Optional[int] = typer.Option(None),
          resume: bool = typer.Option(False, help="continue from the last training checkpoint in OUT/train-state (ddpm, sn-dnn, gpt; gp has no iterative state and refits)"),
          out: Optional[Path] = typer.Option(None, help="checkpoint folder (default runs/models/MODEL-PRESET)"),
          set_: list[str] = typer.Option([], "--set", help="config override KEY=VALUE (TOML value)"),
          threads: int = typer.Option(1, min=1, help="torch threads (ddpm: 2 are ≈ 1.2× faster on 2 free cores)"),
          backend: Optional[str] = typer.Option(None, help=BACKEND_HELP),
          val_split: Optional[str] = typer.Option(None, help="auto | by-time | by-flight | fraction (default auto: "
                                                  "by-flight with >= 5 flights, else the last part of each flight)"),
          val_fraction: Optional[float] = typer.Option(None, help="share held out for validation (default 0.2)"),
          features: Optional[str] = typer.Option(None, help="model inputs, comma-separated: p, v, a, u_prev, q, "
                                                 "omega, motor (default p,v,a,u_prev: the paper's)"),
          history: Optional[int] = typer.Option(None, min=0, help="also feed the features of the last K steps"),
          progress_every: float = typer.Option(30.0, min=0.0, help="seconds between progress lines when stderr "
                                               "is not a terminal (a bar otherwise)"),
          device: Optional[str] = typer.Option(None, help="cpu | cuda | auto (default auto: a GPU when torch sees one)"),
          linear_head: bool = typer.Option(False, "--linear-head", help="learn H minus a ridge map of the condition "
                                                                      "(ddbench.models.linear_head)"),
          as_json: bool = typer.Option(False, "--json")) -> None:
    """Train a residual model; writes an atomic, resumable checkpoint with provenance and a curve PNG."""

    overrides = _overrides(set_)
    if backend is not None:
        overrides.update(_backend_override(model, backend))
    out = out or Path("runs") / "models" / f"{model}-{preset}"

    feats = FeatureSpec.parse(features, history) if (features is not None or history is not None) else None
    _out_dir(out)
    bar: dict[str, Any] = {}
    lines = None
    if not err_console.is_terminal:   # a log file or pipe: a bar would print nothing for minutes

        lines = LineProgress(f"train {model}", _line, progress_every)

    def cb(step, total, info=None):  # the bar starts with training, after the data were checked
        if lines is not None:
            return lines(step, total, info)
        if not bar:
            bar["p"] = _progress()
            bar["p"].start()
            bar["t"] = bar["p"].add_task(f"train {model}", total=total)
        loss = info.get("loss", info.get("train_loss")) if isinstance(info, dict) else None
        desc = f"train {model}" + (f" loss {loss:.4g}" if isinstance(loss, (int, float)) else "")
        bar["p"].update(bar["t"], completed=step, total=total, description=desc)

    try:
        res = train_model(model, data, preset, out=out, seed=seed, horizon=horizon, resume=resume,
                          config=overrides, progress=cb, threads=threads, val_split=val_split,
                          val_fraction=val_fraction, device=device, features=feats, linear_head=linear_head)
    finally:
        if bar:
            bar["p"].stop()
    emit(res, as_json, f"trained {model} ({preset}) in {res['wall_s']:.1f} s: val RMSE {res['val_rmse_n']:.4f} N "
                       f"-> {res['checkpoint']}")


def _overrides(set_: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs, each VALUE read as a TOML value (else kept as a string)."""

    overrides = {}
    for kv in set_:
        if "=" not in kv:
            raise UserError(f"--set: expected KEY=VALUE, got {kv!r}")
        k, v = kv.split("=", 1)
        try:
            overrides[k] = tomllib.loads(f"v = {v}")["v"]
        except tomllib.TOMLDecodeError:
            overrides[k] = v
    return overrides


@check_app.command("model")
def check_model_cmd(name: str = typer.Argument(..., help="registered model name"),
                    preset: str = typer.Option("tiny", help="paper | cpu | tiny"),
                    horizon: int = typer.Option(16, min=1),
                    set_: list[str] = typer.Option([], "--set", help="constructor key KEY=VALUE (TOML value)"),
                    learns: Optional[bool] = typer.Option(None, "--learns/--no-learns",
                                                          help="require beating the zero and mean predictors "
                                                               "(default: yes, except for zero and mean)"),
                    as_json: bool = typer.Option(False, "--json")) -> None:
    """Train only this model on a synthetic data set and run the model contract (exit 1 on a failed check)."""


    torch.set_num_threads(1)
    report = check_model(name, preset=preset, horizon=horizon, config=_overrides(set_), learns=learns,
                         raise_on_failure=False)
    emit(report.to_dict(), as_json, report.format())
    if not report.ok:
        raise typer.Exit(1)


@check_app.command("sim-to-real")
def check_sim_to_real_cmd(
        sim_run: Path = typer.Argument(..., help="results folder of `eval matrix`, or a folder of flight logs "
                                       "(with --fly-sim-from-log: the folder the simulated flights are written to)"),
        real_logs: Path = typer.Argument(..., help="results folder of the same form, or a folder of imported "
                                         "flight logs (`ddbench data import` output)"),
        out: Path = typer.Option(..., help="folder for sim-to-real.json and sim-to-real.csv"),
        by: str = typer.Option("method", help="rank: method | controller"),
        match: str = typer.Option("trajectory,wind,payload,speed", help="condition labels that must agree "
                                  "(comma-separated subset; \"\": one condition)"),
        n_boot: int = typer.Option(2000, "--n-boot", help="bootstrap draws"),
        seed: int = typer.Option(0, help="bootstrap seed (and the first trial seed of --fly-sim-from-log)"),
        forces_only: bool = typer.Option(False, "--forces-only", help="compare the unexplained-force statistics "
                                         "only (real logs without a reference, e.g. one controller's log)"),
        fly_sim_from_log: bool = typer.Option(False, "--fly-sim-from-log", help="first fly the simulated "
                                              "counterpart of each real log along its own path into SIM_RUN "
                                              "(implies --forces-only)"),
        vehicle: Optional[str] = typer.Option(None, help="--fly-sim-from-log: vehicle name or TOML (default: "
                                              "the real log's)"),
        controller: str = typer.Option("pid", help="--fly-sim-from-log: controller"),
        trials: int = typer.Option(3, help="--fly-sim-from-log: simulated flights per real log"),
        wind: str = typer.Option("none", help="--fly-sim-from-log: wind"),
        spacing: float = typer.Option(0.25, help="--fly-sim-from-log: waypoint spacing along the logged path, m"),
        as_json: bool = typer.Option(False, "--json")) -> None:
    """Does the sim ranking of controllers carry over to real flights? Kendall τ per condition and pooled
    within conditions with bootstrap CIs, the prediction-model ranking, sim/real ratios of the unexplained
    force F = m̄ g ẑ − H per axis, and a verdict (definitions: ddbench/analysis/sim_to_real.py, docs/sim-to-real.md)."""

    check_options(by, match, n_boot)
    _check_finished_run(sim_run)
    _check_finished_run(real_logs)
    _out_dir(out)
    flown = []
    if fly_sim_from_log:
        forces_only = True
        flown = fly_from_logs(real_logs, sim_run, vehicle=vehicle, controller=controller, trials=trials,
                              wind=wind, spacing=spacing, seed=seed, log=_log)
    res = compare(sim_run, real_logs, by=by, match=match, n_boot=n_boot, seed=seed, forces_only=forces_only)
    if flown:
        res["flown"] = [str(p) for p in flown]
    paths = write_outputs(res, out)
    res["files"] = [str(p) for p in paths]
    emit(res, as_json, format_report(res) + "\n" + "\n".join(f"wrote {p}" for p in paths))


# ---- eval --------------------------------------------------------------------------------------
@eval_app.command("prediction")
def eval_prediction(models: list[Path] = typer.Option(..., "--models", help="checkpoint folders"),
                    data: Path = typer.Option(..., help="held-out flight-log folder"),
                    samples: int = typer.Option(16, help="draws per window for the distributional scores"),
                    seed: int = typer.Option(0), out: Optional[Path] = typer.Option(None, help="CSV of per-flight scores"),
                    references: bool = typer.Option(True, help="add the nominal, indi and ridge reference rows"),
                    train_data: Optional[Path] = typer.Option(None, help="training data of the ridge reference "
                                                              "(default: the first checkpoint's training data)"),
                    device: Optional[str] = typer.Option(None, help="cpu | cuda | auto (default auto: a GPU when torch sees one)"),
                    as_json: bool = typer.Option(False, "--json")) -> None:
    """Prediction RMSE (N; 3-D norm and per axis x/y/z), energy score, CRPS, 90% coverage and MMD of each
    model on held-out flights, beside the nominal / indi / ridge references, and RMSE per horizon step
    (1, 4, 8, 16, 64). The model column reads ckpt:<folder> for a checkpoint, the name for a reference."""

    _out_dir(out, file=True)
    df = evaluate(models, data, n_samples=samples, seed=seed, references=references, train_data=train_data,
                  log=_log, device=device)
    if out is not None:

        write_text(out, df.to_csv(index=False))
    summ = summary(df)
    steps = [k for k in HORIZON_STEPS if any(f"rmse_h{k}" in r for r in summ.values())]
    lines = ["| model | RMSE (N) | RMSE x/y/z | zero | ES | CRPS x/y/z | cov90 | MMD | "
             + " | ".join(f"RMSE@{k}" for k in steps) + " |",
             "|---|---|---|---|---|---|---|---|" + "---|" * len(steps)]

    def f(v, d=4):
        return f"{v:.{d}f}" if v is not None and np.isfinite(v) else "—"

    for ck, r in summ.items():
        label = r["model"] + (" (reference)" if ck.startswith("reference:") else "")
        lines.append(f"| {label} | {f(r['pred_rmse_n'])} | "
                     f"{f(r.get('pred_rmse_x'), 3)}/{f(r.get('pred_rmse_y'), 3)}/{f(r.get('pred_rmse_z'), 3)} | "
                     f"{f(r['zero_rmse_n'])} | "
                     f"{f(r['energy_score'])} | {f(r['crps_x'], 3)}/{f(r['crps_y'], 3)}/{f(r['crps_z'], 3)} | "
                     f"{f(r['coverage90'], 2)} | {f(r['mmd'])} | " + " | ".join(f(r.get(f"rmse_h{k}")) for k in steps) + " |")
    emit({"models": summ}, as_json, "\n".join(lines))


def _floats(text: str, what: str) -> list[float]:
    """A comma-separated list of numbers (an empty string: an empty list); one-line error otherwise."""
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"{what}: expected comma-separated numbers (got {text!r})") from None


@eval_app.command("ladder")
def eval_ladder(out: Path = typer.Option(..., help="folder for ladder.csv, ladder.json and ladder.png"),
                controllers: str = typer.Option("ac,smc,rc", help="controllers that use a model, comma-separated"),
                trajectories: str = typer.Option("complex-a,complex-c", help="paths, comma-separated"),
                speed: float = typer.Option(0.4, help="mean speed, m/s"),
                trials: int = typer.Option(5, help="trials (seeds) per path and rung, the same for every rung"),
                seed: int = typer.Option(0),
                noise: str = typer.Option("0,0.05,0.1,0.2,0.5", help="oracle noise σ levels, N"),
                delays: str = typer.Option("1,3", help="oracle delays, outer periods"),
                shrink: str = typer.Option("0.5,0", help="oracle shrink factors (0: the nominal model)"),
                oracle: str = typer.Option("oracle", help="oracle | oracle-delayed: the ladder's top rung"),
                lead: str = typer.Option("measured", help="attitude-lag feed-forward: measured or seconds"),
                scenario: str = typer.Option("nominal"),
                baselines: str = typer.Option("pid,l1", help="controllers without a model flown on the same cells"),
                as_json: bool = typer.Option(False, "--json")) -> None:
    """Model-sensitivity ladder: fly each controller with the same-step oracle degraded by known amounts
    and test whether tracking worsens monotonically with prediction error (Kendall τ, slope)."""

    rungs = ladder_rungs(_floats(noise, "--noise"), _floats(delays, "--delays"), _floats(shrink, "--shrink"))
    lead_s: Any = lead if lead == "measured" else (_floats(lead, "--lead") or [None])[0]
    if lead_s is None:
        raise UserError("--lead: expected 'measured' or a number of seconds")
    ctrls = [c for c in controllers.split(",") if c.strip()]
    paths = [t for t in trajectories.split(",") if t.strip()]
    if not ctrls or not paths:
        raise UserError("--controllers and --trajectories must each name at least one")
    base = [b for b in baselines.split(",") if b.strip()]

    for path in paths:                  # the shared validation of every flight, before anything is written
        for ctrl in ctrls + base:
            check_fly({"trajectory": path, "speed": speed, "scenario": scenario}, controller=ctrl,
                      has_model=ctrl in ctrls)
    _out_dir(out)
    summ, refs, text = run_ladder(out, ctrls, paths, rungs, speed=speed, trials=trials, seed=seed, oracle=oracle,
                                  lead_s=lead_s, scenario=scenario, baselines=base, progress=_line)
    emit({"controllers": summ, "baselines": refs, "out": str(out)}, as_json, text.rstrip("\n"))


@eval_app.command("matrix")
def eval_matrix(task: str = typer.Argument(..., help="task TOML (or a built-in name: quick, paper-sim, …)"),
                out: Optional[Path] = typer.Option(None, help="results folder (default runs/TASK)"),
                executor: str = typer.Option("local", help="local | ray"),
                workers: int = typer.Option(2, min=1), address: Optional[str] = typer.Option(None, help="Ray address"),
                ray_address: Optional[str] = typer.Option(None, "--ray", help="= --executor ray --address ADDRESS: "
                                                          "trainings and cells on that Ray cluster (HOST:PORT)"),
                resume: bool = typer.Option(False, help="skip cells already stored"),
                cache: Optional[Path] = typer.Option(None, help="cache for training data and models"),
                trials: Optional[int] = typer.Option(None, help="override the task's trials"),
                train_seeds: Optional[int] = typer.Option(None, min=1, help="override the task's training seeds "
                                                                        "with 0..N-1"),
                lockstep: bool = typer.Option(True, help="fly the trials of a cell in lockstep (one model call per step)"),
                models_preset: Optional[str] = typer.Option(None, help="override every model's preset (paper | cpu | tiny)"),
                threads: int = typer.Option(1, "--threads", min=1, help="torch threads of each worker (workers × "
                                            "threads should not exceed the cores)"),
                adapt: Optional[str] = typer.Option(None, help="override every model method's online adaptation: "
                                                    "none | rls | kalman (ddbench/models/online.py)"),
                adapt_basis: Optional[str] = typer.Option(None, help="override what every adapted method adapts: "
                                                          "output | features (the model's own last layer)"),
                as_json: bool = typer.Option(False, "--json")) -> None:
    """Run a task matrix (cells × trials) and print its table."""

    if ray_address is not None:
        executor, address = "ray", ray_address
    if executor == "ray" and address is not None:
        check_ray_address(address, "--ray" if ray_address is not None else "--address")
    cfg = load_task(task)
    if trials is not None:
        cfg.trials = trials
    if train_seeds is not None:
        cfg.train_seeds = list(range(train_seeds))
    if adapt is not None:

        check_adapt(adapt, "--adapt")
        for ms in cfg.methods.values():          # recorded with the task (task.json, provenance)
            if ms.model is not None:
                ms.adapt = adapt
                if adapt == "none":
                    ms.adapt_basis = "output"
    if adapt_basis is not None:

        check_adapt_basis(adapt_basis, "--adapt-basis")
        for meth, ms in cfg.methods.items():
            if ms.adapt != "none":
                if adapt_basis == "features":
                    check_feature_layer(cfg, ms.model, f"--adapt-basis features: methods.{meth}")
                ms.adapt_basis = adapt_basis
    if models_preset is not None:
        if models_preset not in ("paper", "cpu", "tiny"):
            raise UserError(f"--models-preset: expected paper, cpu or tiny (got {models_preset!r})")
        for m in cfg.models.values():
            m.preset = models_preset
    out = out or Path("runs") / cfg.name
    _out_dir(out)

    def note() -> str:      # Ctrl-C: what is stored and the command that resumes it
        n = len(list((out / "records").glob("*.parquet")))
        cmd = _resume_command(_STATE.get("argv") or sys.argv[1:], out)
        if not n:
            return f"no cell was stored yet (collected data and trained models stay in the cache); run again: {cmd}"
        return f"{n} cells stored in {out / 'records'}; resume with: {cmd}"

    _STATE["interrupt_note"] = note
    with _progress() as prog:
        holder = {}

        def factory(total):
            holder["t"] = prog.add_task("cells", total=total)
            return lambda cell_id: prog.advance(holder["t"])

        summ = run_matrix(cfg, out, executor=executor, workers=workers, resume=resume, address=address,
                          cache=cache, log=_log, progress_factory=factory, debug=_STATE["debug"], lockstep=lockstep,
                          threads=threads)

    tables = make_tables(out, "md")
    summ["tables"] = tables
    human = "\n\n".join(tables.values()) + (f"\n\n{summ['records']} records ({summ['run']} cells run, "
                                            f"{summ['skipped']} resumed) in {summ['wall_s']:.1f} s -> {out}")
    emit(summ, as_json, human)


# ---- tune --------------------------------------------------------------------------------------
@app.command()
def tune(task: str = typer.Argument(..., help="task TOML (or a built-in name)"),
         method: str = typer.Option(..., help="the task's method whose controller gains are tuned"),
         budget: int = typer.Option(..., help="flights to spend (each trial flies the training flights)"),
         out: Path = typer.Option(..., help="folder for the study (resumable) and tuned_gains.json"),
         seed: int = typer.Option(0, help="TPE sampler seed"),
         flights: Optional[int] = typer.Option(None, help="fly a fixed spread subset of this many training flights per trial"),
         cache: Optional[Path] = typer.Option(None, help="cache for training data and models (as eval matrix)"),
         train_seed: Optional[int] = typer.Option(None, help="fly the model of this training seed (default the "
                                                  "task's first); name each seed's folder in a task with "
                                                  "gains = \"tuned:DIR/seed-{train_seed}\""),
         as_json: bool = typer.Option(False, "--json")) -> None:
    """Tune a method's controller gains with Optuna on the task's training trajectories (never its test ones)."""

    res = run_tune(task, method, budget, out, seed=seed, flights=flights, cache=cache, log=_log, train_seed=train_seed)
    human = (f"{res['method']} ({res['controller']}): mean training RMSE {res['best_value']:.4f} m "
             f"(configured gains {res['baseline_value']}) after {res['trials']} trials, "
             f"{res['flights_flown']} flights -> {Path(out) / 'tuned_gains.json'}")
    emit({k: v for k, v in res.items() if k != "provenance"}, as_json, human)


# ---- report ------------------------------------------------------------------------------------
def _check_finished_run(directory: Path) -> None:
    """A run folder without ``records.parquet`` whose ``records/`` holds cells is an interrupted run:
    say how many cells are stored and the command that finishes it."""
    if not directory.is_dir() or (directory / "records.parquet").is_file():
        return
    n = len([p for p in (directory / "records").glob("*.parquet") if not p.name.startswith(".")])
    if n:

        name = None
        try:
            name = json.loads((directory / "task.json").read_text()).get("name")
        except (OSError, ValueError):
            pass
        task, which = (name, "") if name in builtin_tasks() else ("TASK", f" (TASK: the task file of {name!r})"
                                                                  if name else " (TASK: its task file)")
        raise UserError(f"{directory}: an unfinished run ({n} cells stored in {directory / 'records'}, no "
                        f"records.parquet yet); finish it with: ddbench eval matrix {task} --out {directory} "
                        f"--resume{which}")


@report_app.command("tables")
def report_tables(directory: Path = typer.Argument(...), fmt: str = typer.Option("md", "--format", help="md | latex | csv"),
                  as_json: bool = typer.Option(False, "--json")) -> None:
    """Paper-shaped tables: mean ± 95% two-level bootstrap CI, best in bold, paired test vs the reference
    (Holm-corrected), crashes."""

    if fmt not in ("md", "latex", "csv"):
        raise UserError(f"--format: expected md, latex or csv (got {fmt!r})")
    _check_finished_run(directory)
    tables = make_tables(directory, fmt)
    emit({"tables": tables}, as_json, "\n\n".join(tables.values()))


@report_app.command("figures")
def report_figures(directory: Path = typer.Argument(...), out: Optional[Path] = typer.Option(None),
                   max_flights: int = typer.Option(40, "--max-flights",
                                                   help="per-flight tracking plots at most (first replicates first)"),
                   as_json: bool = typer.Option(False, "--json")) -> None:
    """Tracking plots, error over time and per-cell bars (PNG)."""

    if max_flights < 0:
        raise UserError(f"--max-flights: expected a count >= 0 (got {max_flights})")
    _out_dir(out)
    files = make_figures(directory, out, max_flights=max_flights)
    emit({"files": [str(f) for f in files]}, as_json, "\n".join(f"wrote {f}" for f in files))


@report_app.command("html")
def report_html(directory: Path = typer.Argument(..., help="run folder (output of `eval matrix`)"),
                out: Optional[Path] = typer.Option(None, "-o", "--out", help="HTML file (default DIRECTORY/report.html)"),
                as_json: bool = typer.Option(False, "--json")) -> None:
    """One self-contained HTML page: sortable tables with verdicts, a drill-down per cell, provenance."""

    _out_dir(out, file=True)
    path = write_html(directory, out)
    size = path.stat().st_size
    emit({"out": str(path), "bytes": size}, as_json, f"wrote {path} ({size / 1e6:.2f} MB)")


@report_app.command("compare")
def report_compare(results: Path = typer.Argument(Path("results"), help="folder written by `reproduce paper`"),
                   out: Optional[Path] = typer.Option(None, help="write the Markdown here as well"),
                   as_json: bool = typer.Option(False, "--json")) -> None:
    """Our Tables I–III and horizon study beside the paper's published figures, with the orderings."""

    if not results.is_dir():
        raise UserError(f"{results}: no such results folder (run `ddbench reproduce paper` first)")
    _out_dir(out, file=True)
    md = compare_results(results)
    if out is not None:
        write_text(out, md)
    emit({"markdown": md, "out": str(out) if out else None}, as_json, md)


@report_app.command("benchmarks")
def report_benchmarks(bench_json: Path = typer.Argument(..., help="output of `ddbench bench all --json`"),
                      out: Path = typer.Option(Path("docs/benchmarks.md"), help="Markdown page to write"),
                      as_json: bool = typer.Option(False, "--json")) -> None:
    """The speed page (docs/benchmarks.md), generated from `bench all --json` with the machine in its header."""

    _out_dir(out, file=True)
    p = write_benchmarks(bench_json, out)
    emit({"out": str(p)}, as_json, f"wrote {p}")


@report_app.command("readme")
def report_readme(results: Path = typer.Argument(Path("results"), help="results folder"),
                  readme: Path = typer.Option(Path("README.md"), help="README holding the headline markers"),
                  check: bool = typer.Option(False, "--check", help="write nothing; exit 1 if either file differs"),
                  as_json: bool = typer.Option(False, "--json")) -> None:
    """The results index (RESULTS/README.md) and README's headline, generated from RESULTS between their
    markers (ddbench/report/readme.py)."""

    _file_arg(readme, "the README file holding the headline markers")
    index = results / INDEX_NAME
    same = write_readme(results, readme, check=check)
    if check and not same:
        emit({"up_to_date": False}, as_json,
             f"{index} or {readme}: differs from `ddbench report readme {results}`")
        raise typer.Exit(1)
    emit({"up_to_date": True, "readme": str(readme), "index": str(index)}, as_json,
         f"{index} and {readme}: {'match' if check else 'written from'} {results}")


# ---- analyses ----------------------------------------------------------------------------------
@mm_app.command("analysis")
def multimodality_analysis(logs: Path = typer.Argument(..., help="folder of repeated flights of one path"),
                           segments: int = typer.Option(100, min=1, help="segments along the path"),
                           alpha: float = typer.Option(0.05, help="significance level"),
                           fmt: str = typer.Option("md", "--format", help="md | latex | csv"),
                           out: Optional[Path] = typer.Option(None, help="folder for tables and figures"),
                           density_segments: str = typer.Option("", help="comma-separated segments to plot (density)"),
                           models: list[Path] = typer.Option([], "--models", help="checkpoints for the t-SNE figure"),
                           tsne_segment: Optional[int] = typer.Option(None, help="segment of the t-SNE figure (default: middle)"),
                           conditional: bool = typer.Option(False, "--conditional", help=(
                               "also test H_(t+k) after a cross-fitted ridge map of (zeta_t, u_(t-1)), beside "
                               "the marginal test of H_(t+k)")),
                           ks: str = typer.Option("0,8,16", "--k", help="steps ahead for --conditional (outer steps)"),
                           seed: int = typer.Option(0), as_json: bool = typer.Option(False, "--json")) -> None:
    """Hartigan dip test per path segment and axis of H, combined (Fisher, Stouffer, Tippett), plus
    detrended and aerodynamic-only tests, the test's power and a BIC second opinion; with
    --conditional the marginal and conditional tests of H k steps ahead side by side."""

    if fmt not in ("md", "latex", "csv"):
        raise UserError(f"--format: expected md, latex or csv (got {fmt!r})")
    _out_dir(out)
    try:
        k_list = [int(x) for x in ks.split(",") if x.strip()] if conditional else None
    except ValueError:
        raise UserError(f"--k: expected comma-separated integers, e.g. 0,8,16 (got {ks!r})") from None
    flights = load_logs(logs)
    res = analyse(flights, segments=segments, alpha=alpha, seed=seed, conditional=k_list)
    files = []
    if out is not None:

        out.mkdir(parents=True, exist_ok=True)
        files.append(str(write_text(out / "multimodality.md", res.to_markdown())))
        files.append(str(write_text(out / "multimodality.tex", res.to_latex())))
        res.to_csv(out / "multimodality-segments.csv")
        files.append(str(out / "multimodality-segments.csv"))
        segs = [int(x) for x in density_segments.split(",") if x.strip()] or [segments // 4, segments // 2]
        for sgm in segs:
            files.append(str(density_figure(flights, sgm, segments, out / f"density-seg{sgm}.png")))
        if models:

            loaded = {}
            for ck in models:
                mdl = load_checkpoint(ck)
                loaded[mdl.name if mdl.name not in loaded else f"{mdl.name}:{ck.name}"] = mdl
            sgm = segments // 2 if tsne_segment is None else tsne_segment
            observed, samples = segment_model_samples(flights, loaded, sgm, segments, seed)
            files.append(str(tsne_figure(observed, samples, out / f"tsne-seg{sgm}.png", seed=seed)))
    elif models:
        raise UserError("--models (t-SNE figure) needs --out DIR for the figure")
    obj = {**res.to_json(), "files": files}
    text = {"md": res.to_markdown, "latex": res.to_latex}.get(fmt, res.to_markdown)()
    if fmt == "csv":
        text = res.per_segment.to_csv(index=False)
    emit(obj, as_json, text)


@app.command()
def calibrate(targets: Path = typer.Argument(..., help="force-statistics TOML (e.g. "
                                             "tasks/calibration/wind-tunnel.toml, or its name)"),
              out: Path = typer.Option(..., help="folder for calibration.json and calibration.png"),
              workers: int = typer.Option(1, min=1, help="processes flying the calibration flights"),
              as_json: bool = typer.Option(False, "--json")) -> None:
    """Fit a task's vehicle drag, still-air offset and fan turbulence to real force statistics (never to a
    tracking result), verify on fresh seeds, and write calibration.json + a figure of simulated vs target."""


    if not targets.is_file() and (builtin_tasks_dir() / "calibration" / f"{targets}.toml").is_file():
        targets = builtin_tasks_dir() / "calibration" / f"{targets}.toml"
    _file_arg(targets, "a force-statistics TOML")
    tg = cal.load_targets(targets)
    cal.Setup(tg)                                  # the task, its winds and method exist: before any output
    _out_dir(out)
    with tempfile.TemporaryDirectory(prefix="ddbench-calibrate-") as tmp:
        record = cal.calibrate(tg, Path(tmp), workers=workers, log=_log)
    files = cal.write_outputs(record, out)
    lines = [f"{r['wind']:>18} {r['statistic']:>12}: simulated {r['simulated']:+.3f}, target {r['target']}, "
             f"{'met' if r['met'] else 'MISSED'}" for r in record["checks"]]
    lines.append(f"vehicle {record['vehicle']}: " + ", ".join(f"{k} = {v}" for k, v in record["vehicle_fields"].items()))
    lines += [f"wind {n}: {w}" for n, w in record["winds"].items()]
    lines += [f"wrote {p}" for p in files.values()]
    emit({"all_met": record["all_met"], "checks": record["checks"], "vehicle_fields": record["vehicle_fields"],
          "winds": record["winds"], "files": [str(p) for p in files.values()]}, as_json, "\n".join(lines))
    if not record["all_met"]:
        raise typer.Exit(1)


@app.command()
def toy(config: Path = typer.Option(Path("toy"), help="toy experiment TOML, or a built-in's name"),
        out: Path = typer.Option(Path("runs/toy"), help="output folder"),
        device: Optional[str] = typer.Option(None, help="cpu | cuda | auto (default auto: a GPU when torch sees one)"),
        as_json: bool = typer.Option(False, "--json")) -> None:
    """The paper's toy 1-D system (Fig. 2): x' = a x + u + d, Gaussian vs Cauchy d; GP, DNN, DDPM."""

    if not config.is_file() and str(config) in builtin_tasks(matrix_only=False):
        config = builtin_tasks(matrix_only=False)[str(config)]

    cfg = toy_mod.load_toy_config(config)
    dev = resolve_device(device)
    _out_dir(out)
    with _progress() as prog:                      # one tick per fitted model
        task = prog.add_task("toy fits", total=len(cfg.noises) * len(cfg.seeds) * len(cfg.models))
        res = toy_mod.run_toy(cfg, progress=lambda msg: prog.advance(task), device=dev)
    files = toy_mod.write_toy_outputs(res, out)
    emit({"table": res["table"].to_dict(orient="records"), "files": [str(f) for f in files.values()]}, as_json,
         toy_mod.toy_markdown(res))


#: where :class:`_BenchCommand` keeps the arguments after a script's name (``ctx.meta``)
_SCRIPT_ARGV = "ddbench.benchmarks.script_argv"


class _BenchCommand(typer.core.TyperCommand):
    """``ddbench bench``: a script's name (:data:`ddbench.benchmarks.SCRIPTS`) given first takes every
    argument after it unparsed, for the script's own parser (``--help`` included); the help lists the
    scripts, each with its docstring's first line."""

    def parse_args(self, ctx, args):

        if args and args[0] in SCRIPTS:
            ctx.meta[_SCRIPT_ARGV], args = list(args[1:]), args[:1]
        return super().parse_args(ctx, args)

    def format_help(self, ctx, formatter):

        rows = [(name, description(name).replace("``", "")) for name in SCRIPTS]
        title = "Scripts: ddbench bench NAME [ITS ARGS]... (NAME --help: its usage)"
        if not (typer.core.HAS_RICH and self.rich_markup_mode):
            super().format_help(ctx, formatter)
            with formatter.section(title):
                formatter.write_dl(rows)
            return

        super().format_help(ctx, formatter)          # typer prints the usage, docstring, arguments and options
        table = Table(show_header=False, expand=True, box=None, pad_edge=False)
        table.add_column(style="bold cyan", no_wrap=True)
        table.add_column()
        for name, text in rows:
            table.add_row(name, escape(text))
        Console().print(Panel(table, border_style="dim", title=escape(title), title_align="left"))


@app.command(cls=_BenchCommand)
def bench(ctx: typer.Context,
          what: str = typer.Argument("all", help="sampler | train | sim | flight | all | lockstep | few-step, "
                                     "or a script's name (below) followed by its own arguments"),
          repeats: int = typer.Option(20, help="timed repeats (medians reported)"),
          model: Optional[Path] = typer.Option(None, "--model", help="few-step: a trained ddpm checkpoint"),
          data: Optional[Path] = typer.Option(None, "--data", help="few-step: flight logs to evaluate on"),
          backend: str = typer.Option("auto", help=BACKEND_HELP),
          isa: str = typer.Option("native", "--isa", help="instruction-set build of the native kernels: "
                                  "native | x86-64-v4 | x86-64-v3 | x86-64-v2"),
          as_json: bool = typer.Option(False, "--json")) -> None:
    """Speed figures as ratios against a baseline measured in the same run."""

    if what in benchmarks.SCRIPTS:
        benchmarks.run_script(what, ctx.meta.get(_SCRIPT_ARGV, []))
        return
    if what not in benchmarks.SUITE:
        raise benchmarks.unknown(what)
    res = benchmarks.suite.run(what, repeats=repeats, log=_log, model=str(model) if model else None,
                               data=str(data) if data else None, backend=_check_backend(backend), isa=isa)
    emit(res, as_json, "\n".join(f"{k}: {v}" for k, v in res.items()))


def _cache_dir(cache: Optional[Path]) -> Path:

    return cache if cache is not None else default_cache()


@cache_app.command("export")
def cache_export(file: Path = typer.Argument(..., help="the .tar.gz to write"),
                 cache: Optional[Path] = typer.Option(None, help="cache folder (default: DDBENCH_CACHE or "
                                                                 ".ddbench-cache)"),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """Write every trained model and collected data set of the cache, with the code hash they need, to FILE."""

    man = export_cache(_cache_dir(cache), file)
    emit({"file": str(file), **man}, as_json, f"{len(man['entries'])} cache entries -> {file} "
                                             f"(code hash {man['code_hash']})")


@cache_app.command("import")
def cache_import(file: Path = typer.Argument(..., help="a file of ddbench cache export"),
                 cache: Optional[Path] = typer.Option(None, help="cache folder (default: DDBENCH_CACHE or "
                                                                 ".ddbench-cache)"),
                 as_json: bool = typer.Option(False, "--json")) -> None:
    """Add the entries of FILE the cache lacks (same code hash only; entries already there are kept)."""

    res = import_cache(file, _cache_dir(cache))
    emit(res, as_json, f"{len(res['added'])} entries added, {len(res['kept'])} already there -> {res['cache']}")


@app.command("reproduce")
def reproduce_cmd(budget: str = typer.Option("paper", help="smoke (minutes, CI) | quick (every table's shape, small "
                                             "models) | paper (the tasks as written, >= 5 training seeds)"),
                  out: Path = typer.Option(Path("results"), help="results folder"),
                  workers: int = typer.Option(2, min=1, help="local processes (ignored with --ray)"),
                  resume: bool = typer.Option(True, help="skip stages whose outputs match their config"),
                  ray_address: Optional[str] = typer.Option(None, "--ray", help="run the trainings and cells on the "
                                                            "Ray cluster at this address (HOST:PORT; docs/usage.md)"),
                  device: Optional[str] = typer.Option(None, help="where models train: cpu | cuda | auto (default "
                                                       "auto: a GPU when torch sees one)"),
                  cache: Optional[Path] = typer.Option(None, help="cache for training data and models"),
                  plan: bool = typer.Option(False, "--plan", help="print the plan with its estimates and stop"),
                  as_json: bool = typer.Option(False, "--json")) -> None:
    """Every table, figure and analysis of the paper and of this benchmark into OUT, last the README's
    generated sections (claims checked); prints its plan first and records reproduce.json."""

    check_reproduce(budget, ray_address, device)        # before anything is written
    if not plan:
        _out_dir(out)
    res = reproduce(out, budget=budget, workers=workers, resume=resume, log=_log, cache=cache, address=ray_address,
                    device=device, plan_only=plan)
    emit(res, as_json, "\n".join(f"{k}: {v}" for k, v in res.items() if not isinstance(v, dict)))
    if res.get("claims", {}).get("ok") is False:
        raise typer.Exit(1)


def main(argv: Optional[list[str]] = None) -> None:
    """Console-script entry (:func:`_main`); a command that fails leaves no empty ``--out`` folder behind."""
    try:
        _main(argv)
    except SystemExit as e:
        if e.code not in (0, None):
            _remove_empty_outs()
        raise
    except BaseException:
        _remove_empty_outs()
        raise


def _main(argv: Optional[list[str]] = None) -> None:
    """Map UserError to one line + its exit code (2 for bad input; ddbench.errors lists them; traceback
    with --debug)."""
    argv = _expand_multi(list(sys.argv[1:] if argv is None else argv))
    debug = "--debug" in argv
    _STATE["argv"], _STATE["interrupt_note"], _STATE["created"] = argv, None, []
    try:
        rc = app(args=argv, standalone_mode=False)
        if rc == 130:                    # click turns Ctrl-C into a returned 130 (standalone_mode=False)
            raise KeyboardInterrupt
        if isinstance(rc, int) and rc:   # typer.Exit(code) inside a command (standalone_mode=False returns it)
            sys.exit(rc)
    except UserError as err:
        if debug:
            raise
        err_console.print(f"error: {err}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(err.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err_console.print(f"interrupted: {_interrupted_note(argv)}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(130)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except Exception as err:  # click (vendored by typer) usage errors: one line, exit 2
        if debug:
            raise
        if is_disk_full(err):     # a write outside ddbench.io.atomic_path (which raises DiskFullError itself)
            e = disk_full(getattr(err, "filename", None) or ".", err)
            err_console.print(f"error: {e}", markup=False, highlight=False, soft_wrap=True)
            sys.exit(e.exit_code)
        if hasattr(err, "format_message") and hasattr(err, "exit_code"):
            ctx = getattr(err, "ctx", None)
            where = f"{ctx.command_path}: " if ctx is not None else ""
            err_console.print(f"error: {where}{err.format_message()}", markup=False, highlight=False, soft_wrap=True)
            sys.exit(2)
        raise


def _interrupted_note(argv: list[str]) -> str:
    """What an interrupted command kept and how to go on: one line (a command may leave its own in
    ``_STATE["interrupt_note"]``, a callable; eval matrix counts its stored cells)."""

    note = _STATE.get("interrupt_note")
    if callable(note):
        try:
            return note()
        except Exception:  # never let the note hide the interrupt
            pass
    args = [a for a in argv if a != "--debug"]
    if args[:1] == ["train"]:
        cmd = shlex.join(["ddbench", *args, *([] if "--resume" in args else ["--resume"])])
        return f"the last training checkpoint is kept; continue with: {cmd}"
    if args[:2] == ["data", "collect"]:
        return f"the flights written so far are kept; continue with: {shlex.join(['ddbench', *args])}"
    return "files are written whole or not at all, so nothing half-written was kept; run the command again"


def _resume_command(argv: list[str], out: Path) -> str:

    args = [a for a in argv if a != "--debug"]
    if "--out" not in args and not any(a.startswith("--out=") for a in args):
        args += ["--out", str(out)]
    if "--resume" not in args:
        args.append("--resume")
    return shlex.join(["ddbench", *args])


#: options that take several values after one flag (``--models A B C``)
MULTI_OPTIONS = ("--models",)


def _expand_multi(argv: list[str]) -> list[str]:
    """Rewrite ``--models A B`` as ``--models A --models B`` (typer wants one value per flag)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        out.append(tok)
        i += 1
        if tok in MULTI_OPTIONS:
            first = True
            while i < len(argv) and not argv[i].startswith("-"):
                if not first:
                    out.append(tok)
                out.append(argv[i])
                first = False
                i += 1
    return out


if __name__ == "__main__":
    main()
