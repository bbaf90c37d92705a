"""GoRela's graph-layer stack: HMP layers run through the fast path."""

from typing import Dict, List, Optional

from torch import Tensor
from torch.nn import Module, ModuleList
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.models.fast_hmp import edge_terms, fast_hmp
from pyg_gorela.models.shared_inputs import SharedInputs
from pyg_gorela.nn import HeteroHMP


class HMPStack(Module):
    r"""``num_layers`` :class:`~pyg_gorela.nn.HeteroHMP` layers (GoRela's graph layer, registered as
    ``"hmp"`` in :data:`~pyg_gorela.models.graph_layers.GRAPH_LAYERS`), each run by
    :func:`~pyg_gorela.models.fast_hmp.fast_hmp`, which uses the graph's :class:`SharedInputs
    <pyg_gorela.models.shared_inputs.SharedInputs>` to compute the same numbers with less work.

    Args:
        channels (int): Node width (inputs and outputs).
        edge_types (list): Relations.
        num_layers (int): Depth.
        edge_dim (int, optional): Edge attribute width; :obj:`None` for no edge attributes.
            (default: :obj:`None`)
        node_types (list, optional): Node types to update. (default: every type of ``edge_types``)

    Shapes:
        - **input:** ``x_dict`` ``{t: (N_t, C)}`` (rows of the copied types: see ``shared.x_index``),
          ``edge_index_dict`` ``{rel: (2, E_rel)}``, ``edge_attr_dict`` ``{rel: (E_rel or rows, edge_dim)}``
        - **output:** ``{t: (N_t, C)}``
    """

    def __init__(
        self,
        channels: int,
        edge_types: List[EdgeType],
        num_layers: int,
        edge_dim: Optional[int] = None,
        node_types: Optional[List[NodeType]] = None,
    ):
        super().__init__()
        self.channels = channels
        self.edge_types = [tuple(e) for e in edge_types]
        self.node_types = node_types or sorted({t for e in self.edge_types for t in (e[0], e[-1])})
        self.layers = ModuleList(
            HeteroHMP({t: channels for t in self.node_types}, channels, self.edge_types, edge_dim)
            for _ in range(num_layers)
        )

    def reset_parameters(self):
        for layer in self.layers:
            layer.reset_parameters()

    def forward(
        self,
        x_dict: Dict[NodeType, Tensor],
        edge_index_dict: Dict[EdgeType, Tensor],
        edge_attr_dict: Optional[Dict[EdgeType, Tensor]] = None,
        shared: Optional[SharedInputs] = None,
    ) -> Dict[NodeType, Tensor]:
        r"""The node features after the stack; ``shared`` describes what the graph's nodes and edges share
        (copies are used by the first layer, which returns one row per node)."""
        shared = shared or SharedInputs()
        terms = shared.edge_terms
        if terms is not None and len(terms) != len(self.layers):
            raise ValueError(f"the edge terms have {len(terms)} entries for {len(self.layers)} layers")
        edge_index_dict = {e: v for e, v in edge_index_dict.items() if e in self.edge_types}
        for i, layer in enumerate(self.layers):
            first = i == 0
            x_dict = fast_hmp(
                layer,
                x_dict,
                edge_index_dict,
                edge_attr_dict or {},
                shared.edge_attr_index,
                validate=first,  # the graph does not change between layers: check it once
                x_index_dict=shared.x_index if first else None,
                edge_term_dict=terms[i] if terms is not None else None,
                row_edge_index_dict=shared.row_edge_index if first else None,
            )
        return x_dict

    def edge_terms(self, edge_attr_dict: Dict[EdgeType, Tensor]) -> List[Dict[EdgeType, Tensor]]:
        r"""Per layer, :func:`~pyg_gorela.models.fast_hmp.edge_terms` of ``edge_attr_dict``: for relations
        whose geometry is fixed, computed once and passed as :attr:`SharedInputs.edge_terms
        <pyg_gorela.models.shared_inputs.SharedInputs.edge_terms>`."""
        return [edge_terms(layer, edge_attr_dict) for layer in self.layers]

    def __repr__(self) -> str:
        name = self.__class__.__name__
        return f"{name}({self.channels}, num_layers={len(self.layers)}, num_relations={len(self.edge_types)})"
