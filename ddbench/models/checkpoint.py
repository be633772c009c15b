"""``load_checkpoint``: any checkpoint directory ``ddbench train`` writes, a linear-head one included. It
sits above :mod:`ddbench.models.base` and :mod:`ddbench.models.linear_head`, so that neither imports the
other back."""

from __future__ import annotations

from pathlib import Path

from ddbench.models.base import ResidualModel, load_registered, read_model_json
from ddbench.models.linear_head import LinearHead


def load_checkpoint(path: str | Path, backend: str | None = None) -> ResidualModel:
    """Load any registered model's checkpoint directory (``backend``: see :meth:`ResidualModel.load`)."""
    if read_model_json(Path(path)).get("linear_head"):
        return LinearHead.load(path, backend=backend)
    return load_registered(path, backend=backend)
