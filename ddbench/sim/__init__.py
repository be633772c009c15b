"""MuJoCo PX4-Iris simulator: vehicle files, named physics stages, wind, scenarios, batched sim (``sim.sim.QuadSim``).

The package imports nothing itself: its modules sit in different layers (``sim.rng`` with core, ``sim.vehicle`` /
``sim.wind`` / ``sim.scenario`` with the catalog, the rest with the simulator), and importing one of them runs
this file first (tests/unit/test_layers.py counts that edge too).
"""
