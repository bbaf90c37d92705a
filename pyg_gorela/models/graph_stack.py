"""A stack of heterogeneous graph layers: GoRela's HMP or a PyG baseline."""

from typing import Dict, List, Optional

from torch import Tensor
from torch.nn import Module, ModuleList
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.models.baselines import GRAPH_LAYERS
from pyg_gorela.models.fast_hmp import edge_terms, fast_hmp
from pyg_gorela.nn import HeteroHMP

#: ``"hmp"`` or a name of :data:`~pyg_gorela.models.baselines.GRAPH_LAYERS`.
LayerKind = str


def _expand(edge_attr_dict, edge_attr_index_dict):
    """Per-edge attributes (the baselines have no shared-geometry path)."""
    out = dict(edge_attr_dict)
    for edge_type, index in edge_attr_index_dict.items():
        out[edge_type] = edge_attr_dict[edge_type].index_select(0, index)
    return out


class GraphStack(Module):
    r"""``num_layers`` heterogeneous graph layers of one kind with the same
    call signature, so that GoRela's graph layer can be swapped (the paper's
    graph-layer ablation):

    * ``"hmp"``: :class:`~pyg_gorela.nn.HeteroHMP` (GoRela).
    * ``"gatv2"``: :class:`~pyg_gorela.models.baselines.GATv2Stack`.
    * ``"heat"``: :class:`~pyg_gorela.models.baselines.HEATStack`.
    * any name given to
      :func:`~pyg_gorela.models.baselines.register_graph_layer`.

    Args:
        kind (str): ``"hmp"``, ``"gatv2"``, ``"heat"`` or a registered name.
        channels (int): Node width (inputs and outputs).
        edge_types (list): Relations.
        num_layers (int): Depth.
        edge_dim (int, optional): Edge attribute width; :obj:`None` for no
            edge attributes (``"heat"`` needs them). (default: :obj:`None`)
        node_types (list, optional): Node types to update; defaults to every
            type of ``edge_types``.
    """

    def __init__(
        self,
        kind: LayerKind,
        channels: int,
        edge_types: List[EdgeType],
        num_layers: int,
        edge_dim: Optional[int] = None,
        node_types: Optional[List[NodeType]] = None,
    ):
        super().__init__()
        if kind != "hmp" and kind not in GRAPH_LAYERS:
            raise ValueError(f"kind must be one of {['hmp', *GRAPH_LAYERS]}, got {kind!r}")
        self.kind = kind
        self.num_layers = num_layers
        self.edge_types = [tuple(e) for e in edge_types]
        self.node_types = node_types or sorted({t for e in self.edge_types for t in (e[0], e[-1])})
        self.layers = ModuleList()
        self.baseline = None
        if kind != "hmp":
            self.baseline = GRAPH_LAYERS[kind](channels, self.edge_types, num_layers, edge_dim, self.node_types)
            return
        for _ in range(num_layers):
            self.layers.append(HeteroHMP({t: channels for t in self.node_types}, channels, self.edge_types, edge_dim))

    def reset_parameters(self):
        for module in [*self.layers, self.baseline]:
            if module is not None:
                module.reset_parameters()

    def forward(
        self,
        x_dict: Dict[NodeType, Tensor],
        edge_index_dict: Dict[EdgeType, Tensor],
        edge_attr_dict: Optional[Dict[EdgeType, Tensor]] = None,
        edge_attr_index_dict: Optional[Dict[EdgeType, Tensor]] = None,
        x_index_dict: Optional[Dict[NodeType, Tensor]] = None,
        edge_term_dicts: Optional[List[Dict[EdgeType, Tensor]]] = None,
        row_edge_index_dict: Optional[Dict[EdgeType, Tensor]] = None,
    ) -> Dict[NodeType, Tensor]:
        r"""As :func:`~pyg_gorela.models.fast_hmp.fast_hmp`;
        ``x_index_dict``
        (nodes that are copies of feature rows) and ``row_edge_index_dict``
        (relations whose copies hold every edge of their rows) are used by
        the first HMP layer, the baselines gather the copies up front and
        use the copies' edges; ``edge_term_dicts`` (HMP only) are the
        :meth:`edge_terms` of relations whose edge attributes are then left
        out of ``edge_attr_dict``."""
        edge_attr_dict = edge_attr_dict or {}
        edge_attr_index_dict = edge_attr_index_dict or {}
        x_index_dict = x_index_dict or {}
        edge_index_dict = {e: v for e, v in edge_index_dict.items() if e in self.edge_types}
        if edge_term_dicts is not None:
            self._check_kind("edge_term_dicts")
            if len(edge_term_dicts) != len(self.layers):
                raise ValueError(f"edge_term_dicts has {len(edge_term_dicts)} entries for {len(self.layers)} layers")
        if self.kind == "hmp":
            for i, layer in enumerate(self.layers):
                # The graph does not change between layers: check it once.
                x_dict = fast_hmp(
                    layer,
                    x_dict,
                    edge_index_dict,
                    edge_attr_dict,
                    edge_attr_index_dict,
                    validate=i == 0,
                    x_index_dict=x_index_dict if i == 0 else None,
                    edge_term_dict=edge_term_dicts[i] if edge_term_dicts is not None else None,
                    row_edge_index_dict=row_edge_index_dict if i == 0 else None,
                )
            return x_dict
        # The baselines have no shared-row path: gather the copies up front
        # and give every edge its attributes.
        x_dict = {t: x.index_select(0, x_index_dict[t]) if t in x_index_dict else x for t, x in x_dict.items()}
        edge_attr_dict = _expand(edge_attr_dict, edge_attr_index_dict)
        return self.baseline(x_dict, edge_index_dict, edge_attr_dict or None)

    def edge_terms(self, edge_attr_dict: Dict[EdgeType, Tensor]) -> List[Dict[EdgeType, Tensor]]:
        r"""Per layer, :func:`~pyg_gorela.models.fast_hmp.edge_terms` of
        ``edge_attr_dict`` (HMP only): for relations whose geometry is fixed,
        computed once and passed as ``edge_term_dicts``."""
        self._check_kind("edge terms")
        return [edge_terms(layer, edge_attr_dict) for layer in self.layers]

    def _check_kind(self, what: str) -> None:
        if self.kind != "hmp":
            raise ValueError(f"{what} are HMP's message terms; this stack is kind={self.kind!r}")

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(kind='{self.kind}', "
            f"num_layers={self.num_layers}, "
            f"num_relations={len(self.edge_types)})"
        )
