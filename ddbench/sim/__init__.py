"""MuJoCo PX4-Iris simulator: vehicle files, named physics stages, wind, scenarios, batched sim."""

from ddbench.sim.scenario import Scenario, load_scenario
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import Vehicle, load_vehicle
from ddbench.sim.wind import WindModel, make_wind

__all__ = ["QuadSim", "Scenario", "Vehicle", "WindModel", "load_scenario", "load_vehicle", "make_wind",
           ]
