r"""What GoRela's graphs share between their nodes and edges, given to a graph-layer stack beside the graph.

The goal decoder's graph holds one copy of the scene's map per predicted agent, and a map's geometry does
not change between scenes. A stack can use that to do less work (the HMP stack does, through
:func:`~pyg_gorela.models.fast_hmp.fast_hmp`); any other stack gets the same graph by
:meth:`SharedInputs.expand`.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from torch import Tensor
from torch_geometric.typing import EdgeType, NodeType

__all__ = ["SharedInputs"]


@dataclass
class SharedInputs:
    r"""The sharing in a heterogeneous graph that a stack may exploit. Every field is optional: an empty
    :class:`SharedInputs` is the graph as given.

    Args:
        x_index (dict, optional): Node types whose nodes are copies of feature rows: node ``k`` of type
            ``t`` has the features ``x_dict[t][x_index[t][k]]`` (the goal decoder's map copies).
        edge_attr_index (dict, optional): Relations whose edges share geometry: edge ``k`` of ``rel`` has
            the attributes ``edge_attr_dict[rel][edge_attr_index[rel][k]]`` (the copies' map-map edges take
            the scene's).
        row_edge_index (dict, optional): Relations whose copies hold every edge of their rows: the edges
            of the feature rows themselves, so that a row's messages are computed once for all its copies.
        edge_terms (list, optional): Per layer, the precomputed edge terms of relations whose geometry is
            fixed (a :class:`~pyg_gorela.models.MapCache`); those relations are then left out of
            ``edge_attr_dict``. Only stacks with an ``edge_terms`` method (HMP) make or take them.
    """

    x_index: Dict[NodeType, Tensor] = field(default_factory=dict)
    edge_attr_index: Dict[EdgeType, Tensor] = field(default_factory=dict)
    row_edge_index: Optional[Dict[EdgeType, Tensor]] = None
    edge_terms: Optional[List[Dict[EdgeType, Tensor]]] = None

    def expand(
        self, x_dict: Dict[NodeType, Tensor], edge_attr_dict: Optional[Dict[EdgeType, Tensor]]
    ) -> Tuple[Dict[NodeType, Tensor], Optional[Dict[EdgeType, Tensor]]]:
        r"""The graph without sharing: every copy's features gathered and every edge given its attributes,
        for stacks that take a plain ``(x_dict, edge_index_dict, edge_attr_dict)``.

        Raises:
            ValueError: :attr:`edge_terms` is set (they are HMP's message terms and cannot be undone).
        """
        if self.edge_terms is not None:
            raise ValueError(
                "edge terms are HMP's message terms: a stack without an edge_terms method cannot take them"
            )
        x_dict = {t: x.index_select(0, self.x_index[t]) if t in self.x_index else x for t, x in x_dict.items()}
        if edge_attr_dict is None or not self.edge_attr_index:
            return x_dict, edge_attr_dict
        edge_attr_dict = dict(edge_attr_dict)
        for edge_type, index in self.edge_attr_index.items():
            edge_attr_dict[edge_type] = edge_attr_dict[edge_type].index_select(0, index)
        return x_dict, edge_attr_dict
