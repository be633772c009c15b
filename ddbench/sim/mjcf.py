"""Build the MuJoCo model of a vehicle: one free rigid body at the CoM, no contacts, no fluid drag.

All forces (thrust, aerodynamics, wind, disturbances) are computed by the simulator's stages and
applied through ``xfrc_applied`` as a world-frame wrench at the CoM, so the model carries only the
mass and principal inertia. The integrator is RK4: with a wrench held over a step it integrates
constant accelerations exactly (free fall z = z0 - g t^2/2 to rounding), and the linear momentum
balance m (v_{k+1} - v_k)/dt = m g_v + F_k holds exactly.
"""

from __future__ import annotations

import mujoco

from ddbench import GRAVITY
from ddbench.sim.vehicle import Vehicle


def build_mjcf(vehicle: Vehicle, dt: float = 0.002) -> str:
    """MJCF XML string for ``vehicle`` (a free body with explicit inertial, rotor sites for display)."""
    ixx, iyy, izz = vehicle.inertia
    sites = "\n".join(
        f'      <site name="rotor{i}" pos="{r.position[0]} {r.position[1]} {r.position[2]}" size="{vehicle.rotor_radius}"/>'
        for i, r in enumerate(vehicle.rotors))
    return f"""<mujoco model="{vehicle.name}">
  <compiler inertiafromgeom="false" angle="radian"/>
  <size nuserdata="1"/>
  <option timestep="{dt}" gravity="0 0 {-GRAVITY}" density="0" viscosity="0" integrator="RK4">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="vehicle" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{vehicle.mass}" diaginertia="{ixx} {iyy} {izz}"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
{sites}
    </body>
  </worldbody>
</mujoco>
"""


def build_model(vehicle: Vehicle, dt: float = 0.002) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf(vehicle, dt))
