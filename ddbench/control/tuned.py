"""Gains a method flies from a file ``ddbench tune`` wrote: ``gains = "tuned:PATH"`` (:func:`method_gains`).
The study that writes them is :mod:`ddbench.tune`; reading them belongs to the controllers' layer, so that
a task, its matrix and its checks read them without importing the tuner."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ddbench.errors import UserError

#: the file ``ddbench tune`` writes in its ``--out`` folder
RESULT_FILE = "tuned_gains.json"
#: a method's ``gains`` value that names such a file (``tuned:PATH``)
TUNED_PREFIX = "tuned:"
#: in a ``tuned:PATH``, the training seed of the model flown: each seed's model flies the gains tuned with it
TRAIN_SEED_FIELD = "{train_seed}"


def method_gains(gains: str, controller: str, params: dict[str, Any], where: str,
                 train_seed: int | None = None) -> tuple[str, dict[str, Any]]:
    """(gain preset, controller keyword arguments) of a task method. ``gains = "tuned:PATH"`` (PATH a
    ``tuned_gains.json`` or the ``--out`` folder holding one) flies the tuned gains: the file's preset and
    params, the method's own params, then the tuned gains; a method param that names a tuned gain is an
    error. Any other value is a preset name, with the method's params.

    ``train_seed``: the training seed of the model the gains are flown with (None: no model). PATH may
    hold ``{train_seed}`` (e.g. ``tuned:tune/DM_AC/seed-{train_seed}``, each folder written by
    ``ddbench tune --train-seed N``), so that every seed's model flies the gains tuned with it; gains
    tuned with one seed's model (the file records it) flown with another seed's model are an error."""
    if not gains.startswith(TUNED_PREFIX):
        return gains, dict(params)

    spec = gains[len(TUNED_PREFIX):]
    if TRAIN_SEED_FIELD in spec:
        if train_seed is None:
            raise UserError(f"{where}: {gains}: {TRAIN_SEED_FIELD} needs the training seed the gains are flown at")
        spec = spec.replace(TRAIN_SEED_FIELD, str(int(train_seed)))
    path = Path(spec)
    if path.is_dir():
        path = path / RESULT_FILE
    try:
        tuned = json.loads(path.read_text())
        preset, tparams, tgains, tctrl = tuned["preset"], tuned["params"], tuned["gains"], tuned["controller"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UserError(f"{where}: {path}: expected a tuned_gains.json written by `ddbench tune` ({err})") from None
    if tctrl != controller:
        raise UserError(f"{where}: {path} holds gains of controller '{tctrl}', not '{controller}'")
    tuned_seed = tuned.get("train_seed")
    if tuned_seed is not None and train_seed is not None and int(tuned_seed) != int(train_seed):
        raise UserError(f"{where}: {path} was tuned for training seed {tuned_seed}, not seed {train_seed}; "
                        f"tune each seed (`ddbench tune --train-seed N`) and name the folders with {TRAIN_SEED_FIELD}")
    clash = sorted(set(params) & set(tgains))
    if clash:
        raise UserError(f"{where}: params {', '.join(clash)} conflict with the tuned gains of {path}")
    return preset, {**tparams, **params, **tgains}
