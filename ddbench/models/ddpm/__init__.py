"""DroneDiffusion's DDPM residual model (``model.DDPMResidualModel``): temporal U-Net (``unet``), cosine
schedule and training (``core.DiffusionCore``), DDPM/DDIM/DPM-Solver++ samplers (``samplers``).

The package imports nothing itself: the compiled paths (``ddbench.accel``) import its U-Net, and the model
imports them, so re-exports here would form a loop on import.
"""
