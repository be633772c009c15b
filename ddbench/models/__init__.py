"""Residual models behind one contract: :class:`ddbench.models.base.ResidualModel`."""

from ddbench.models.base import FitReport, ResidualModel
from ddbench.models.checkpoint import load_checkpoint

__all__ = ["ResidualModel", "FitReport", "load_checkpoint"]
