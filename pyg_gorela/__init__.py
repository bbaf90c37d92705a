r"""pyg-gorela: viewpoint-invariant heterogeneous GNNs (GoRela) on PyTorch
Geometric."""

from pyg_gorela import geometry, nn

__version__ = "0.1.0"

__all__ = ["geometry", "nn", "__version__"]
