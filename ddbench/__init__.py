"""ddbench — benchmark learned quadrotor residual-dynamics models and the controllers that use them.

Conventions (see DESIGN.md): SI units, world frame ENU z-up with g_v = [0, 0, -g], body frame FLU,
quaternions (w, x, y, z). Residual (paper eq. 3): H = u - m_bar * p_ddot.
"""

__version__ = "0.1.0"

GRAVITY = 9.81  # m/s^2, magnitude of g; the gravity vector is g_v = [0, 0, -GRAVITY]
#: the outer-loop (controller and model) rate, Hz, of every flight, task, collection and import that does
#: not set its own ``rate_hz`` (the paper's 30 Hz); the one place it is written
OUTER_RATE_HZ = 30.0
