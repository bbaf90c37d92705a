"""Datasets of pyg-gorela."""
from pyg_gorela.datasets.argoverse2 import Argoverse2

__all__ = ["Argoverse2"]
from pyg_gorela.datasets.highway_sim import HighwaySim
