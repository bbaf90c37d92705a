r"""The graph layers GoRela's scene encoder and goal decoder can be built from (the paper's graph-layer
ablation), by name: ``"hmp"`` (GoRela), ``"gatv2"``, ``"heat"`` and any name given to
:func:`register_graph_layer`.

Every stack is called the same way, ``stack(x_dict, edge_index_dict, edge_attr_dict, shared)``, with the
graph's :class:`~pyg_gorela.models.shared_inputs.SharedInputs`; a stack with an ``edge_terms`` method
(HMP) can also have a map's edge terms precomputed (:attr:`SharedInputs.edge_terms
<pyg_gorela.models.shared_inputs.SharedInputs.edge_terms>`).
"""

import inspect
from typing import Callable, Dict, List, Optional

from torch import Tensor
from torch.nn import Module
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.models.baselines import GATv2Stack, HEATStack
from pyg_gorela.models.hmp_stack import HMPStack
from pyg_gorela.models.shared_inputs import SharedInputs

__all__ = ["GRAPH_LAYERS", "register_graph_layer", "graph_stack", "PlainStack"]

#: Graph-layer stacks by name: a factory ``(channels, edge_types, num_layers, edge_dim, node_types) ->
#: Module`` whose module maps ``(x_dict, edge_index_dict, edge_attr_dict, shared)`` to the updated
#: ``x_dict``.
GRAPH_LAYERS: Dict[str, Callable[..., Module]] = {"hmp": HMPStack, "gatv2": GATv2Stack, "heat": HEATStack}
_BUILT_IN = frozenset(GRAPH_LAYERS)


class PlainStack(Module):
    r"""A stack called as ``stack(x_dict, edge_index_dict, edge_attr_dict)`` (the form a user's
    :func:`register_graph_layer` factory returns), given the graph without sharing
    (:meth:`SharedInputs.expand <pyg_gorela.models.shared_inputs.SharedInputs.expand>`).

    Args:
        module (Module): The user's stack.
        edge_types (list): Its relations (only these are passed on).
    """

    def __init__(self, module: Module, edge_types: List[EdgeType]):
        super().__init__()
        self.module = module
        self.edge_types = [tuple(e) for e in edge_types]

    def reset_parameters(self):
        if hasattr(self.module, "reset_parameters"):
            self.module.reset_parameters()

    def forward(
        self,
        x_dict: Dict[NodeType, Tensor],
        edge_index_dict: Dict[EdgeType, Tensor],
        edge_attr_dict: Optional[Dict[EdgeType, Tensor]] = None,
        shared: Optional[SharedInputs] = None,
    ) -> Dict[NodeType, Tensor]:
        if shared is not None:
            x_dict, edge_attr_dict = shared.expand(x_dict, edge_attr_dict)
        edge_index_dict = {e: v for e, v in edge_index_dict.items() if e in self.edge_types}
        return self.module(x_dict, edge_index_dict, edge_attr_dict or None)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.module!r})"


def register_graph_layer(name: str, factory: Callable[..., Module]) -> None:
    r"""Makes ``GoRelaConfig(layer=name)`` build its scene encoder and goal decoder from ``factory(channels,
    edge_types, num_layers, edge_dim, node_types)``. Its module is called as ``stack(x_dict,
    edge_index_dict, edge_attr_dict)`` (``edge_attr_dict`` holds the PairPose embeddings, or is
    :obj:`None` in the M4 ablation) and returns the updated ``x_dict``; a module whose ``forward`` also
    takes ``shared`` gets the :class:`~pyg_gorela.models.shared_inputs.SharedInputs` instead of the
    expanded graph. The lane-graph encoder stays HMP, as in the paper's ablation.

    Raises:
        ValueError: ``name`` is empty or a built-in layer's.
        TypeError: ``factory`` is not callable.
    """
    if not isinstance(name, str) or not name or name in _BUILT_IN:
        raise ValueError(f"a graph layer needs a new name other than {sorted(_BUILT_IN)}, got {name!r}")
    if not callable(factory):
        raise TypeError(f"factory must be callable, got {type(factory).__name__}")
    GRAPH_LAYERS[name] = factory


def graph_stack(
    kind: str,
    channels: int,
    edge_types: List[EdgeType],
    num_layers: int,
    edge_dim: Optional[int] = None,
    node_types: Optional[List[NodeType]] = None,
) -> Module:
    r"""The stack of graph layers registered as ``kind`` (see :data:`GRAPH_LAYERS`), wrapped in a
    :class:`PlainStack` when its ``forward`` takes no ``shared``.

    Raises:
        ValueError: ``kind`` is not registered.
    """
    if kind not in GRAPH_LAYERS:
        raise ValueError(f"kind must be one of {list(GRAPH_LAYERS)}, got {kind!r}")
    stack = GRAPH_LAYERS[kind](channels, edge_types, num_layers, edge_dim, node_types)
    if "shared" in inspect.signature(stack.forward).parameters:
        return stack
    return PlainStack(stack, edge_types)
