"""Replacing a function for a test everywhere it is bound.

Modules import what they use at module level (issue #35: no function-level imports), so a module that did
``from ddbench.trajectories import get_trajectory`` holds its own reference: patching the defining module
alone would not reach it. :func:`patch_everywhere` replaces every module attribute that *is* the
original object, in every loaded ``ddbench`` / ``baselines`` module, through ``monkeypatch`` (undone
after the test).
"""

from __future__ import annotations

import sys
from typing import Any


def patch_everywhere(monkeypatch, original: Any, replacement: Any) -> int:
    """Replace ``original`` by ``replacement`` in every loaded ddbench and baselines module; the count."""
    n = 0
    for name, mod in list(sys.modules.items()):
        if mod is None or not (name == "ddbench" or name.startswith(("ddbench.", "baselines"))):
            continue
        for attr, value in list(vars(mod).items()):
            if value is original:
                monkeypatch.setattr(mod, attr, replacement)
                n += 1
    assert n, f"{original!r} is bound nowhere: nothing patched"
    return n
