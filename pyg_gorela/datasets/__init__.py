"""Datasets of pyg-gorela: Argoverse 2, CommonRoad and the built-in HighwaySim."""

from pyg_gorela.datasets.argoverse2 import Argoverse2
from pyg_gorela.datasets.commonroad import CommonRoad
from pyg_gorela.datasets.highway_sim import HighwaySim
from pyg_gorela.datasets.protocol import AV2_PROTOCOL, HIGHWAY_SIM_PROTOCOL, ForecastProtocol, protocol_from_checkpoint

__all__ = [
    "Argoverse2",
    "CommonRoad",
    "HighwaySim",
    "ForecastProtocol",
    "AV2_PROTOCOL",
    "HIGHWAY_SIM_PROTOCOL",
    "protocol_from_checkpoint",
]
