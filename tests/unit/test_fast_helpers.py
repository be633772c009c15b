"""The cheaper helpers of the control step compute exactly what the definitions they replace compute
(equal to the bit), so a flight does not depend on which one a code path calls."""

from __future__ import annotations

import numpy as np
import pytest

from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import load_vehicle
from ddbench.types import State, body_z, quat_to_rot, row_norm


@pytest.mark.parametrize("shape", [(1, 3), (7, 3), (5, 4), (4, 6, 3), (3,)])
def test_row_norm_is_numpy_norm_to_the_bit(shape):
    x = np.random.default_rng(0).normal(size=shape) * np.logspace(-8, 8, shape[-1])
    assert np.array_equal(row_norm(x), np.linalg.norm(x, axis=-1))
    assert np.array_equal(row_norm(x, keepdims=True), np.linalg.norm(x, axis=-1, keepdims=True))


def test_body_z_is_the_third_column_of_the_rotation_matrix():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4)) * rng.uniform(0.1, 10.0, (200, 1))     # not normalised: both normalise
    R = quat_to_rot(q)
    assert np.array_equal(body_z(q), R[:, :, 2])
    assert np.array_equal(body_z(q[3]), R[3, :, 2])
    z = np.zeros((1, 3))
    st = State(z, z, z, q[:1], z)
    assert np.array_equal(st.body_z(), st.rotation()[:, :, 2])
    assert np.allclose(np.einsum("bij,bj->bi", R, np.tile([0.0, 0.0, 1.0], (200, 1))), body_z(q), atol=0)


@pytest.mark.parametrize("dt,outer_hz", [(0.002, 30.0), (0.003, 33.3), (0.0025, 7.0), (0.001, 1000.0)])
def test_outer_ticks_count_the_physics_steps_as_the_step_loop_does(dt, outer_hz):
    """t after each outer step is n dt, n the first count with n dt >= k / outer_hz (to 1e-9 dt)."""
    sim = QuadSim(load_vehicle("iris"), 1, dt=dt, outer_hz=outer_hz)
    n = 0
    for k in range(1, 40):
        while n * dt < k / outer_hz - 1e-9 * dt:
            n += 1
        sim.step(np.array([sim.mass[0] * 9.81]), np.array([[1.0, 0.0, 0.0, 0.0]]))
        assert sim.t == n * dt
