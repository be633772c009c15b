"""Baseline residual models compared against DroneDiffusion, each a
:class:`ddbench.models.base.ResidualModel` registered by entry point:

* ``gp``     — :class:`baselines.gp.GPResidualModel` (sparse-subset ARD GP per axis, Torrente et al.)
* ``sn-dnn`` — :class:`baselines.sn_dnn.SNDNNResidualModel` (spectrally normalised MLP, Neural Lander)
* ``gpt``    — :class:`baselines.gpt2.GPTResidualModel` (causal transformer over the history)

Modules are imported lazily by the registry; importing this package imports nothing heavy.
"""
