"""Native (C) inference for the temporal U-Net; see :mod:`ddbench.models.ddpm.native.runner`."""

from ddbench.models.ddpm.native.runner import NativeUnet, load_library, native_disabled_reason

__all__ = ["NativeUnet", "load_library", "native_disabled_reason"]
