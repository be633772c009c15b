"""MuJoCo PX4-Iris simulator: vehicle files, named physics stages, wind, scenarios, batched sim."""

from ddbench.sim.scenario import Scenario, load_scenario, scenario_names
from ddbench.sim.sim import QuadSim
from ddbench.sim.vehicle import Vehicle, load_vehicle, vehicle_names
from ddbench.sim.wind import WindModel, make_wind, wind_names

__all__ = ["QuadSim", "Scenario", "Vehicle", "WindModel", "load_scenario", "load_vehicle", "make_wind",
           "scenario_names", "vehicle_names", "wind_names"]
