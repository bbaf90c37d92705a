"""HighwaySim's simulator: procedural highway maps and vectorised reactive IDM/MOBIL traffic."""

from pyg_gorela.sim.highway_map import HighwayMap, HighwayMapConfig, ReferenceLine, Road, generate_highway_map
from pyg_gorela.sim.scenes import SceneProtocol, SimScene, extract_scenes, simulate_scenes
from pyg_gorela.sim.traffic import Network, Recording, TrafficConfig, TrafficSimulator

__all__ = [
    "HighwayMap",
    "HighwayMapConfig",
    "ReferenceLine",
    "Road",
    "generate_highway_map",
    "TrafficConfig",
    "TrafficSimulator",
    "Network",
    "Recording",
    "SceneProtocol",
    "SimScene",
    "simulate_scenes",
    "extract_scenes",
]
