"""Datasets of pyg-gorela: Argoverse 2 and the built-in HighwaySim."""
from pyg_gorela.datasets.argoverse2 import Argoverse2
from pyg_gorela.datasets.highway_sim import HighwaySim

__all__ = ["Argoverse2", "HighwaySim"]
