"""DroneDiffusion's DDPM residual model: temporal U-Net, cosine schedule, DDPM/DDIM/DPM-Solver++ samplers."""

from ddbench.models.ddpm.core import DiffusionCore

__all__ = ["DDPMResidualModel", "DiffusionCore"]


def __getattr__(name):
    if name == "DDPMResidualModel":
        from ddbench.models.ddpm.model import DDPMResidualModel

        return DDPMResidualModel
    raise AttributeError(name)
