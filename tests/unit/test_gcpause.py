"""Python's collector paused over hot loops (ddbench/gcpause.py): off inside, restored after, and
cycles made inside still freed (by the young collections every N ticks and at the end)."""

from __future__ import annotations

import gc
import weakref

from ddbench.accel.gcpause import young_collections_only


class _Node:
    pass


def _cycle() -> weakref.ref:
    a, b = _Node(), _Node()
    a.other, b.other = b, a
    return weakref.ref(a)


def test_collector_is_off_inside_and_restored_after():
    was = gc.isenabled()
    try:
        for start in (True, False):
            (gc.enable if start else gc.disable)()
            with young_collections_only(10):
                assert not gc.isenabled()
            assert gc.isenabled() == start
    finally:
        (gc.enable if was else gc.disable)()


def test_cycles_made_inside_are_freed():
    with young_collections_only(3) as tick:
        ref = _cycle()
        tick()
        tick()
        assert ref() is not None             # no collection yet: the automatic collector is off
        tick()                               # the 3rd tick collects the young generations
        assert ref() is None
        late = _cycle()
    assert late() is None                    # and so does leaving the block


def test_a_flight_leaves_the_collector_as_it_found_it():
    from ddbench.control.pid import PIDController
    from ddbench.eval.closed_loop import FlightSpec, fly

    assert gc.isenabled()
    fly(FlightSpec(trajectory="hover", duration=0.5), PIDController(), None, [0])
    assert gc.isenabled()
