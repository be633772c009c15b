"""The residual-model contract as a check suite (in the spirit of scikit-learn's estimator checks).

:func:`check_model` trains only the model it is given (twice: the second fit checks that training
is seeded) on a synthetic data set (:mod:`ddbench.testing.synthetic`: a smooth, learnable residual
H = −0.8·v + 0.3·tanh(u_prev + g_v) + [0, 0, −0.5] N plus noise) and runs each check:

* ``fit``: ``fit`` returns a FitReport and sets ``self.norm``;
* ``shapes``: ``predict`` → (B, horizon, 3) and ``sample`` → (B, n, horizon, 3), finite, also for
  a context without history;
* ``batch-rows-independent``: a row's prediction does not depend on the other rows (deterministic
  models; the closed loop predicts every trial in one call);
* ``save-load``: a checkpoint loads (through the registry when the model is registered under its
  name) and predicts and samples bit-for-bit what the fitted model does;
* ``deterministic``: the same seed gives the same predictions and samples, and a second fit on the
  same data the same model (to 1e-6);
* ``beats-zero-and-mean`` (``learns=True``): first-step validation RMSE below 0.9 × that of Ĥ = 0
  and of Ĥ = the training mean;
* ``feature-layer`` (a model that overrides ``feature_layer``; skipped otherwise): φ (B, k) ends in the
  constant 1, W is (k, 3), and for a deterministic model φ W is its first-step estimate;
* ``bad-condition``: a condition of the wrong width is a UserError naming the expected 12;
* ``nan-training-data``: NaN in the training set is a DataError naming NaN;
* ``other-model-checkpoint``: a checkpoint whose model.json names another model, or whose weight
  files are foreign, is a DataError;
* ``truncated-weights``: truncated weight files are a one-line DataError.

A plugin's own pytest calls ``ddbench.testing.check_model("my-model")`` (or the class); the CLI is
``ddbench check model NAME``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ddbench import registry
from ddbench.errors import DataError, UserError
from ddbench.metrics.errors import first_step_rmse
from ddbench.models.base import FitReport, construct, exposes_features
from ddbench.models.checkpoint import load_checkpoint
from ddbench.testing.synthetic import synthetic_dataset
from ddbench.types import Context

HORIZON = 16
#: built-in reference predictors, not meant to beat zero (the ``learns`` default is False for them):
#: zero and mean, and the physics references nominal (m̄ g ẑ) and indi (u_{t−1} − m̄ â_t), whose laws
#: hold for flight logs but not for the synthetic residual
REFERENCE = ("zero", "mean", "nominal", "indi")


@dataclass
class CheckResult:
    check: str
    status: str          # "pass" | "fail" | "skip"
    message: str = ""


@dataclass
class ContractReport:
    model: str
    results: list[CheckResult] = field(default_factory=list)
    fit_s: float = 0.0

    @property
    def failures(self) -> list[CheckResult]:
        return [r for r in self.results if r.status == "fail"]

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model, "ok": self.ok, "fit_s": self.fit_s,
                "results": [dataclasses.asdict(r) for r in self.results]}

    def format(self) -> str:
        lines = [f"{r.status.upper():4s} {r.check}" + (f": {r.message}" if r.message else "") for r in self.results]
        n_fail = len(self.failures)
        lines.append(f"{self.model}: {'all checks passed' if not n_fail else f'{n_fail} check(s) failed'}")
        return "\n".join(lines)


class _Skip(Exception):
    pass


def _weight_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.rglob("*") if p.is_file() and p.name != "model.json")


@dataclasses.dataclass
class _Subject:
    """The model under check and what every check reads: its class and name, the data, a work folder,
    the report being filled, and ``state`` (the fitted model, its checkpoint) handed from check to check."""

    name: str
    cls: type
    horizon: int
    preset: str
    config: dict[str, Any] | None
    data: Any
    tmp: Path
    learns: bool
    registered: bool
    report: ContractReport
    state: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def truth(self) -> bool:
        """Whether the model reads the simulator's truth (the oracle)."""
        return bool(getattr(self.cls, "requires_truth", False))

    def build(self):
        return construct(self.cls, self.name, horizon=self.horizon, preset=self.preset, seed=0, config=self.config)

    def context_of(self, split, idx=None) -> Context:
        """The split's Context; a model that reads the simulator's truth (the oracle) gets
        ``h_true`` = the first target step, as a simulated flight would give it."""
        c = split.context(idx)
        if self.truth:
            c.h_true = split.target[slice(None) if idx is None else idx, 0].astype(float)
        return c


def _run_check(subj: _Subject, check: str, fn: Callable[[_Subject], None], needs: tuple[str, ...]) -> None:
    """Run one check and append its pass / skip / fail (the failure's first line) to the report."""
    report = subj.report
    if any(k not in subj.state for k in needs):
        report.results.append(CheckResult(check, "skip", "needs a fitted model (fit failed)"))
        return
    try:
        fn(subj)
        report.results.append(CheckResult(check, "pass"))
    except _Skip as s:
        report.results.append(CheckResult(check, "skip", str(s)))
    except Exception as err:  # noqa: BLE001 — a check's failure, whatever it is, is reported
        msg = f"{type(err).__name__}: {err}" if not isinstance(err, AssertionError) else str(err)
        report.results.append(CheckResult(check, "fail", msg.strip().splitlines()[0] if msg.strip() else
                                          type(err).__name__))


def _check_fit(subj: _Subject) -> None:
    m = subj.build()
    t0 = time.perf_counter()
    rep = m.fit(subj.data)
    subj.report.fit_s = round(time.perf_counter() - t0, 2)

    assert isinstance(rep, FitReport), f"fit() returned {type(rep).__name__}, not a FitReport"
    assert m.norm is not None, "fit() did not set self.norm (set it to data.norm)"
    assert m.horizon == subj.horizon, f"model horizon {m.horizon} != requested {subj.horizon}"
    subj.state["fitted"] = m


def _check_shapes(subj: _Subject) -> None:
    m = subj.state["fitted"]
    ctx = subj.context_of(subj.data.val, slice(0, 5))
    p = m.predict(ctx)
    assert p.shape == (5, subj.horizon, 3), f"predict shape {p.shape}, expected (5, {subj.horizon}, 3)"
    assert np.all(np.isfinite(p)), "predict returned NaN or inf"
    s = m.sample(ctx, 4, np.random.default_rng(0))
    assert s.shape == (5, 4, subj.horizon, 3), f"sample shape {s.shape}, expected (5, 4, {subj.horizon}, 3)"
    assert np.all(np.isfinite(s)), "sample returned NaN or inf"
    p0 = m.predict(Context(subj.data.val.cond[:2], h_true=subj.data.val.target[:2, 0].astype(float) if subj.truth else None))
    assert p0.shape == (2, subj.horizon, 3), f"predict without history: shape {p0.shape}"


def _check_rows(subj: _Subject) -> None:
    m = subj.state["fitted"]
    if m.stochastic:
        raise _Skip("stochastic model: rows share one generator")
    idx = np.array([3, 50, 200, 7]) % len(subj.data.val)
    together = m.predict(subj.context_of(subj.data.val, idx))
    alone = np.concatenate([m.predict(subj.context_of(subj.data.val, idx[i:i + 1])) for i in range(len(idx))])
    np.testing.assert_allclose(together, alone, rtol=1e-5, atol=1e-5,
                               err_msg="a row's prediction depends on the other rows of the batch")


def _check_save_load(subj: _Subject) -> None:
    m = subj.state["fitted"]
    ck = m.save(subj.tmp / "checkpoint")
    subj.state["checkpoint"] = ck
    m2 = load_checkpoint(ck) if subj.registered else subj.cls.load(ck)
    assert type(m2) is type(m) and m2.horizon == subj.horizon, "loaded model differs in class or horizon"
    ctx = subj.context_of(subj.data.val, slice(0, 32))
    m.seed(11)
    m2.seed(11)
    np.testing.assert_array_equal(m.predict(ctx), m2.predict(ctx), err_msg="loaded model predicts differently")
    np.testing.assert_array_equal(m.sample(ctx, 3, np.random.default_rng(5)),
                                  m2.sample(ctx, 3, np.random.default_rng(5)),
                                  err_msg="loaded model samples differently")


def _check_deterministic(subj: _Subject) -> None:
    m = subj.state["fitted"]
    ctx = subj.context_of(subj.data.val, slice(0, 16))
    m.seed(3)
    a = m.predict(ctx)
    m.seed(3)
    np.testing.assert_array_equal(a, m.predict(ctx), err_msg="same seed, different predictions")
    np.testing.assert_array_equal(m.sample(ctx, 2, np.random.default_rng(9)),
                                  m.sample(ctx, 2, np.random.default_rng(9)),
                                  err_msg="same generator, different samples")
    again = subj.build()
    again.fit(subj.data)
    again.seed(3)
    np.testing.assert_allclose(again.predict(ctx), a, rtol=1e-6, atol=1e-6,
                               err_msg="a second fit on the same data gives another model (unseeded training)")


def _check_beats(subj: _Subject) -> None:
    if not subj.learns:
        raise _Skip("reference predictor (learns=False)")
    val = subj.data.val
    err = first_step_rmse(subj.state["fitted"].predict(subj.context_of(val)), val.target)
    zero = first_step_rmse(np.zeros_like(val.target), val.target)
    mean = first_step_rmse(np.broadcast_to(subj.data.train.target[:, 0].mean(axis=0), val.target.shape), val.target)
    for ref, ref_err in (("zero", zero), ("train mean", mean)):
        assert err < 0.9 * ref_err, f"first-step RMSE {err:.3f} N not below 0.9 x {ref} {ref_err:.3f} N"


def _check_bad_condition(subj: _Subject) -> None:
    try:
        subj.state["fitted"].predict(Context(np.zeros((4, 11))))
    except UserError as err:
        assert "12" in str(err), f"the UserError does not name the expected width 12: {err}"
        return
    raise AssertionError("a (4, 11) condition was accepted (expected a UserError naming 12)")


def _check_nan(subj: _Subject) -> None:
    cond = subj.data.train.cond.copy()
    cond[min(10, len(cond) - 1), 4] = np.nan
    bad = dataclasses.replace(subj.data, train=dataclasses.replace(subj.data.train, cond=cond))
    try:
        subj.build().fit(bad)
    except DataError as err:
        assert "NaN" in str(err), f"the DataError does not say NaN: {err}"
        return
    raise AssertionError("fit() accepted NaN in the training data (expected a DataError)")


def _check_other_checkpoint(subj: _Subject) -> None:
    ck = subj.state["checkpoint"]
    fake = subj.tmp / "other-model"
    shutil.copytree(ck, fake)
    meta = json.loads((fake / "model.json").read_text())
    meta["model"] = f"not-{subj.name}"
    (fake / "model.json").write_text(json.dumps(meta))
    _expect_data_error(lambda: subj.cls.load(fake), "a checkpoint of another model", "checkpoint is of model")
    own = _weight_files(ck)
    if not own:
        return  # nothing foreign to put under this model's file names
    foreign = subj.tmp / "foreign-weights"
    shutil.copytree(ck, foreign)
    _write_foreign(_weight_files(foreign))
    _expect_data_error(lambda: subj.cls.load(foreign), "foreign weight files")


def _check_truncated(subj: _Subject) -> None:
    broken = subj.tmp / "truncated"
    shutil.copytree(subj.state["checkpoint"], broken)
    files = _weight_files(broken)
    if not files:
        raise _Skip("no weight files")
    for f in files:
        raw = f.read_bytes()
        f.write_bytes(raw[: len(raw) // 2])
    msg = _expect_data_error(lambda: subj.cls.load(broken), "truncated weight files")
    assert "\n" not in msg, "the DataError for truncated weights spans several lines"


def _check_feature_layer(subj: _Subject) -> None:
    if not exposes_features(subj.cls):
        raise _Skip("exposes no feature layer (optional)")
    m = subj.state["fitted"]
    ctx = subj.context_of(subj.data.val, slice(0, 16))
    phi, W = m.feature_layer(ctx)
    assert phi.shape[0] == ctx.batch and W.shape == (phi.shape[1], 3), \
        f"feature_layer gave φ {phi.shape} and W {W.shape}; expected ({ctx.batch}, k) and (k, 3)"
    assert np.all(phi[:, -1] == 1.0), "the last feature is not the constant 1 (the bias)"
    if not m.stochastic:        # a deterministic model's first step is φ W (float32 networks: 1e-4 relative)
        h1 = m.predict(ctx)[:, 0]
        np.testing.assert_allclose(phi @ W, h1, rtol=0, atol=1e-4 * max(1.0, float(np.abs(h1).max())),
                                   err_msg="φ W is not the model's first-step estimate")


#: (name, check, what it needs from an earlier check) in the order they run
CHECKS: tuple[tuple[str, Callable[[_Subject], None], tuple[str, ...]], ...] = (
    ("fit", _check_fit, ()),
    ("shapes", _check_shapes, ("fitted",)),
    ("batch-rows-independent", _check_rows, ("fitted",)),
    ("save-load", _check_save_load, ("fitted",)),
    ("deterministic", _check_deterministic, ("fitted",)),
    ("beats-zero-and-mean", _check_beats, ("fitted",)),
    ("feature-layer", _check_feature_layer, ("fitted",)),
    ("bad-condition", _check_bad_condition, ("fitted",)),
    ("nan-training-data", _check_nan, ()),
    ("other-model-checkpoint", _check_other_checkpoint, ("checkpoint",)),
    ("truncated-weights", _check_truncated, ("checkpoint",)),
)


def check_model(model: str | type, *, horizon: int = HORIZON, preset: str = "tiny",
                config: dict[str, Any] | None = None, data=None, learns: bool | None = None,
                workdir: str | Path | None = None, raise_on_failure: bool = True) -> ContractReport:
    """Run the contract on one model: a registered name or a ResidualModel subclass.

    ``config``: constructor keys (as a task's ``[models.X.config]``); ``data``: a SequenceDataset
    (default: the synthetic one, 8 flights × 8 s at 30 Hz); ``learns=False`` for reference
    predictors that are not meant to beat zero (default: False for :data:`REFERENCE`, else True). Raises
    AssertionError listing the failed checks unless ``raise_on_failure=False``; returns the report."""

    if isinstance(model, str):
        name, cls = model, registry.models.get(model)
    else:
        name, cls = getattr(model, "name", model.__qualname__), model
    data = data if data is not None else synthetic_dataset(n_flights=8, steps=240, horizon=horizon, context=20,
                                                            seed=0)
    tmp = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix=f"ddbench-check-{name}-"))
    subj = _Subject(name=name, cls=cls, horizon=horizon, preset=preset, config=config, data=data, tmp=tmp,
                    learns=name not in REFERENCE if learns is None else learns,
                    registered=name in registry.models and _safe_get(registry, name) is cls,
                    report=ContractReport(name))
    try:
        for check, fn, needs in CHECKS:
            _run_check(subj, check, fn, needs)
    finally:
        if workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    if raise_on_failure and not subj.report.ok:
        raise AssertionError(f"model {name} fails the contract:\n" + subj.report.format())
    return subj.report


def _safe_get(registry, name: str):
    try:
        return registry.models.get(name)
    except UserError:
        return None


def _write_foreign(files: list[Path]) -> None:
    """Replace each weight file with a well-formed torch pickle of some other model's format."""
    for f in files:
        torch.save({"format": "another-model", "version": -1, "state": {"w": torch.zeros(3)}}, f)


def _expect_data_error(fn: Callable[[], Any], what: str, match: str | None = None) -> str:
    try:
        fn()
    except DataError as err:
        if match is not None:
            assert match in str(err), f"{what}: the DataError does not say '{match}': {err}"
        return str(err)
    raise AssertionError(f"{what} loaded without a DataError")
