"""Residual models behind one contract: :class:`ddbench.models.base.ResidualModel`."""

from ddbench.models.base import FitReport, ResidualModel, load_checkpoint

__all__ = ["ResidualModel", "FitReport", "load_checkpoint"]
