"""The compiled training kernels (``train.c``): fused GroupNorm + Mish forward/backward, im2col /
col2im, weight packing, shift-sum convolutions, block-Toeplitz packing and the flat Adam step.

Used by the training tape (:mod:`.tape`) and the flat optimiser (:mod:`.flat`) when a DDPM's
backend is ``native`` (:mod:`.backend`). Built once per machine by :mod:`ddbench.accel.build`.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

from ddbench.accel.build import NativeLibrary

SOURCE = Path(__file__).with_name("native") / "train.c"
ABI_VERSION = 11


def _setup(lib: ctypes.CDLL) -> None:
    P, I, Fl = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    lib.dd_gn_mish_fwd.argtypes = [P, I, I, I, I, P, P, Fl, P, I, P, P, P, P]
    lib.dd_gn_mish_bwd.argtypes = [P, P, I, I, I, I, P, P, P, P, P, P, P, P, I]
    lib.dd_gn_mish_fwd.restype = lib.dd_gn_mish_bwd.restype = I
    lib.dd_im2col.argtypes = [P, I, I, I, I, I, I, I, P, I]
    lib.dd_col2im.argtypes = [P, I, I, I, I, I, I, I, P, I, I]
    lib.dd_im2col.restype = lib.dd_col2im.restype = None
    lib.dd_wpack.argtypes = [P, I, I, I, I, I, P, P, I]
    lib.dd_wunpack.argtypes = [P, I, I, I, I, I, P, I, P, I]
    lib.dd_wpack.restype = lib.dd_wunpack.restype = None
    lib.dd_shift_sum.argtypes = [P, I, I, I, I, I, P, P]
    lib.dd_shift_spread.argtypes = [P, I, I, I, I, I, P]
    lib.dd_shift_sum.restype = lib.dd_shift_spread.restype = None
    lib.dd_toep_pack.argtypes = [P, I, I, I, I, I, P]
    lib.dd_toep_unpack.argtypes = [P, I, I, I, I, I, P]
    lib.dd_toep_pack.restype = lib.dd_toep_unpack.restype = None
    D, L = ctypes.c_double, ctypes.c_long
    lib.dd_adam_step.argtypes = [P, P, P, P, P, L, D, D, D, D, D, D, D]
    lib.dd_adam_step.restype = D
    lib.dd_train_set_threads.argtypes = [I]
    lib.dd_train_set_threads.restype = None


LIBRARY = NativeLibrary(SOURCE, "ddtrain", ["-ffp-contract=fast"], "dd_train_abi_version", ABI_VERSION, _setup,
                        optional=["-fopenmp"])


def load(isa: str = "native") -> ctypes.CDLL | None:
    """The training kernels compiled for the instruction-set build ``isa`` (:data:`ddbench.accel.build.ISAS`;
    built once into the native cache), or None (see :func:`why_not`)."""
    return LIBRARY.get(isa)


def why_not(isa: str = "native") -> str | None:
    """Why :func:`load` returned None for ``isa`` (None when it loaded or was not tried)."""
    return LIBRARY.reason(isa)
