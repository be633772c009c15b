"""Acceleration, apart from the science: the compiled paths of the DDPM behind an explicit backend.

* :mod:`.backend`       — ``native | eager | auto``, chosen once when a model is built, recorded in provenance;
* :mod:`.native_unet`   — the U-Net program builder and runner for ``unet.c`` (from ``TemporalUnet.program``);
* :mod:`.sampler`       — the native sampler (a whole reverse process in one C call);
* :mod:`.tape`          — the U-Net's training forward/backward as one autograd node (from the same program);
* :mod:`.train_kernels` — the compiled training kernels (``train.c``);
* :mod:`.flat`          — Adam, clipping and EMA on flat buffers;
* :mod:`.gcpause`       — Python's collector paused over hot loops.

The network itself is defined once, in :mod:`ddbench.models.ddpm.unet`; nothing here restates it.
"""
