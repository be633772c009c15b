"""Training presets of the DDPM residual model (``DDPMResidualModel(preset=...)``; config keys override).

* ``paper`` — DroneDiffusion §II "Implementation": Adam 2e-4, batch 256, 50 000 steps, K = 20,
  temporal U-Net dim 16, mults (1, 2, 4, 8) (≈ 0.99 M parameters at 3 output channels).
* ``cpu``   — meant to train in ≤ 15 min on 2 CPU cores: the paper's block design at dim 16 with one
  level fewer, mults (1, 2, 4) (≈ 0.25 M parameters), batch 128, 6 000 steps, lr 1e-3 (a larger lr
  compensates for fewer samples seen). Measured full runs, one thread, shared 2-core machine:
  5.0 min on paper-train with the native training backend (:mod:`ddbench.accel.tape`; 10.0 min eager, the
  same validation RMSE 0.2009 N), 11.1 min on paper-sim-train beside a second training (eager). Accuracy
  relative to ``paper``, both trained on ``paper-train`` (the paper preset took ≈ 2 h of CPU):
  validation RMSE 0.201 vs 0.203 N; held-out complex A–D at 0.4 kg RMSE 0.201 vs 0.215 N, energy
  score 0.097 vs 0.116 N — as accurate.
* ``tiny``  — tests and the 5-minute demo (≈ 30 s on one idle core): dim 16, mults (1, 2), batch 64,
  800 steps, lr 2e-3.

``backend`` (default "auto"): "native" | "eager" | "auto", the compiled sampler and training tape
or plain PyTorch (:mod:`ddbench.accel.backend`; ``--backend`` on the command line). The keys
``fast`` and ``fast_train`` of older checkpoints are read as ``backend``: false → "eager".

The linear head (H minus a ridge map of the condition) is not a DDPM option: it wraps any model
(:mod:`ddbench.models.linear_head`).

GroupNorm(8) needs ≥ 2 channels per group (dim ≥ 16): with one channel per group it normalises away
everything constant over the horizon, the condition term included (see :mod:`.unet`).
"""

from __future__ import annotations

from ddbench.errors import UserError

PRESETS: dict[str, dict] = {
    "paper": {"dim": 16, "dim_mults": (1, 2, 4, 8), "steps": 50_000, "batch": 256, "lr": 2e-4, "eval_every": 2_500},
    "cpu": {"dim": 16, "dim_mults": (1, 2, 4), "steps": 6_000, "batch": 128, "lr": 1e-3, "eval_every": 500},
    "tiny": {"dim": 16, "dim_mults": (1, 2), "steps": 800, "batch": 64, "lr": 2e-3, "eval_every": 200},
}

#: defaults shared by every preset (overridable through the model config)
COMMON: dict = {"K": 20, "prediction": "epsilon", "clip": 8.0, "film": False, "ema_decay": 0.995, "sampler": "ddpm",
                    "sampler_steps": None, "variance": "beta_tilde", "net": "unet", "seed": 0, "backend": "auto",
                    "eps_skip": True, "groups": 8, "val_rows": 512, "checkpoint_every": None}

#: keys of older checkpoints, read as ``backend`` (False → "eager"; True leaves it "auto")
LEGACY_BACKEND_KEYS = ("fast", "fast_train")


def resolve(preset: str, overrides: dict) -> dict:
    """COMMON ∪ PRESETS[preset] ∪ overrides; unknown keys and values of the wrong type raise UserError."""
    if preset not in PRESETS:
        raise UserError(f"ddpm: unknown preset '{preset}'; expected one of {', '.join(PRESETS)}")
    cfg = {**COMMON, **PRESETS[preset]}
    overrides = dict(overrides)
    for key in LEGACY_BACKEND_KEYS:
        if key in overrides:
            value = overrides.pop(key)
            _check_type(key, value, True)
            if value is False and "backend" not in overrides:
                overrides["backend"] = "eager"
    if overrides.get("backend", "auto") not in ("native", "eager", "auto"):
        raise UserError(f"ddpm: config key 'backend' must be native, eager or auto, got {overrides['backend']!r}")
    bad = sorted(set(overrides) - set(cfg))
    if bad:
        raise UserError(f"ddpm: unknown config key(s) {', '.join(bad)}; expected some of {', '.join(sorted(cfg))}")
    for key, value in overrides.items():
        _check_type(key, value, cfg[key])
    cfg.update(overrides)
    cfg["dim_mults"] = tuple(cfg["dim_mults"])
    return cfg


#: keys whose value may be None although their default is not (clip = None: no x̂0 clipping)
_NULLABLE = {"clip"}


def _check_type(key: str, value, default) -> None:
    """An override must have its default's type (ints where an int is expected, true/false for
    switches, …): a string such as "yes" would otherwise switch an option on silently."""
    if value is None and (default is None or key in _NULLABLE):
        return
    if isinstance(default, bool):
        ok, want = isinstance(value, bool), "true or false"
    elif isinstance(default, int) or default is None:       # None defaults: sampler_steps, checkpoint_every
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok, want = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
    elif isinstance(default, str):
        ok, want = isinstance(value, str), "a string"
    else:                                                    # dim_mults
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        want = "a list of integers"
    if not ok:
        raise UserError(f"ddpm: config key '{key}' must be {want}, got {value!r}")
