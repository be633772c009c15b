"""The timing harness behind `bench sampler` and `bench isa-builds` (ddbench.benchmarks.ddpm)."""

from __future__ import annotations

import pytest

from ddbench.benchmarks.ddpm import timed_calls


def test_timed_calls_interleaves_warm_blocks():
    """Every repeat calls each function in turn: one untimed call, then ``block`` timed ones, so a
    timed call follows a call of the same function, never another function's."""
    order: list[str] = []
    fns = {k: (lambda k=k: order.append(k)) for k in ("a", "b")}
    res = timed_calls(fns, repeats=2, warmup=1, block=3)
    assert order == ["a", "b"] + (["a"] * 4 + ["b"] * 4) * 2
    assert all(v["wall"].shape == (2,) and v["cpu"].shape == (2,) and (v["wall"] >= 0).all() for v in res.values())
    with pytest.raises(ValueError, match="block"):
        timed_calls(fns, repeats=1, block=0)
