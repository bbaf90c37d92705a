"""A stack of heterogeneous graph layers: GoRela's HMP or a PyG baseline."""
from typing import Dict, List, Literal, Optional

import torch
from torch import Tensor
from torch.nn import LayerNorm, Module, ModuleDict, ModuleList
from torch_geometric.nn import GATv2Conv, HEATConv, HeteroConv
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.nn import HeteroHMP

LayerKind = Literal["hmp", "gatv2", "heat"]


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
    * ``"gatv2"``: :class:`torch_geometric.nn.HeteroConv` over
      :class:`~torch_geometric.nn.GATv2Conv` (``edge_dim`` enters the
      attention only), ``aggr="max"``, with a residual connection and
      LayerNorm per node type.
    * ``"heat"``: :class:`~torch_geometric.nn.HEATConv` on the graph made
      homogeneous once per forward, with a residual connection and
      LayerNorm.

    Args:
        kind (str): ``"hmp"``, ``"gatv2"`` or ``"heat"``.
        channels (int): Node width (inputs and outputs).
        edge_types (list): Relations.
        num_layers (int): Depth.
        edge_dim (int, optional): Edge attribute width; :obj:`None` for no
            edge attributes (``"heat"`` needs them). (default: :obj:`None`)
        node_types (list, optional): Node types to update; defaults to every
            type of ``edge_types``.
    """
    def __init__(self, kind: LayerKind, channels: int,
                 edge_types: List[EdgeType], num_layers: int,
                 edge_dim: Optional[int] = None,
                 node_types: Optional[List[NodeType]] = None):
        super().__init__()
        if kind not in ("hmp", "gatv2", "heat"):
            raise ValueError(f"kind must be 'hmp', 'gatv2' or 'heat', got "
                             f"{kind!r}")
        if kind == "heat" and edge_dim is None:
            raise ValueError("kind='heat' needs edge attributes (edge_dim)")
        self.kind = kind
        self.edge_types = [tuple(e) for e in edge_types]
        self.node_types = node_types or sorted(
            {t for e in self.edge_types for t in (e[0], e[-1])})
        self.layers = ModuleList()
        self.norms = ModuleList()
        for _ in range(num_layers):
            if kind == "hmp":
                self.layers.append(
                    HeteroHMP({t: channels
                               for t in self.node_types}, channels,
                              self.edge_types, edge_dim))
                continue
            if kind == "gatv2":
                self.layers.append(HeteroConv({
                    e: GATv2Conv(channels, channels, edge_dim=edge_dim,
                                 add_self_loops=False)
                    for e in self.edge_types
                }, aggr="max"))
            else:
                self.layers.append(
                    HEATConv(channels, channels, len(self.node_types),
                             len(self.edge_types), edge_type_emb_dim=16,
                             edge_dim=edge_dim, edge_attr_emb_dim=16))
            self.norms.append(
                ModuleDict({t: LayerNorm(channels)
                            for t in self.node_types}))

    def reset_parameters(self):
        for module in [*self.layers, *self.norms]:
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
        r"""As :meth:`~pyg_gorela.nn.HeteroHMP.forward`; ``x_index_dict``
        (nodes that are copies of feature rows) and ``row_edge_index_dict``
        (relations whose copies hold every edge of their rows) are used by
        the first HMP layer, the baselines gather the copies up front and
        use the copies' edges; ``edge_term_dicts`` (HMP only) are the
        :meth:`edge_terms` of relations whose edge attributes are then left
        out of ``edge_attr_dict``."""
        edge_attr_dict = edge_attr_dict or {}
        edge_attr_index_dict = edge_attr_index_dict or {}
        x_index_dict = x_index_dict or {}
        edge_index_dict = {e: v for e, v in edge_index_dict.items()
                           if e in self.edge_types}
        if edge_term_dicts is not None:
            self._check_kind("edge_term_dicts")
            if len(edge_term_dicts) != len(self.layers):
                raise ValueError(f"edge_term_dicts has {len(edge_term_dicts)} "
                                 f"entries for {len(self.layers)} layers")
        if self.kind == "hmp":
            for i, layer in enumerate(self.layers):
                # The graph does not change between layers: check it once.
                x_dict = layer(x_dict, edge_index_dict, edge_attr_dict,
                               edge_attr_index_dict, validate=i == 0,
                               x_index_dict=x_index_dict if i == 0 else None,
                               edge_term_dict=edge_term_dicts[i]
                               if edge_term_dicts is not None else None,
                               row_edge_index_dict=row_edge_index_dict
                               if i == 0 else None)
            return x_dict
        x_dict = {t: x.index_select(0, x_index_dict[t]) if t in x_index_dict
                  else x for t, x in x_dict.items()}
        edge_attr_dict = _expand(edge_attr_dict, edge_attr_index_dict)
        if self.kind == "gatv2":
            for layer, norms in zip(self.layers, self.norms):
                kwargs = {}
                if edge_attr_dict:
                    kwargs["edge_attr_dict"] = {
                        e: edge_attr_dict[e] for e in edge_index_dict}
                out = layer(x_dict, edge_index_dict, **kwargs)
                x_dict = {t: norms[t](x + out[t]) if t in out else x
                          for t, x in x_dict.items()}
            return x_dict
        return self._heat(x_dict, edge_index_dict, edge_attr_dict)

    def edge_terms(self, edge_attr_dict: Dict[EdgeType, Tensor]
                   ) -> List[Dict[EdgeType, Tensor]]:
        r"""Per layer, :meth:`~pyg_gorela.nn.HeteroHMP.edge_terms` of
        ``edge_attr_dict`` (HMP only): for relations whose geometry is fixed,
        computed once and passed as ``edge_term_dicts``."""
        self._check_kind("edge terms")
        return [layer.edge_terms(edge_attr_dict) for layer in self.layers]

    def _check_kind(self, what: str) -> None:
        if self.kind != "hmp":
            raise ValueError(f"{what} are HMP's message terms; this stack is "
                             f"kind={self.kind!r}")

    def _heat(self, x_dict, edge_index_dict, edge_attr_dict):
        types = [t for t in self.node_types if t in x_dict]
        sizes = [x_dict[t].size(0) for t in types]
        offset = dict(zip(types, torch.tensor([0] + sizes).cumsum(0).tolist()))
        device = x_dict[types[0]].device
        node_type = torch.cat([
            torch.full((n, ), self.node_types.index(t), device=device)
            for t, n in zip(types, sizes)
        ])
        present = list(edge_index_dict)
        edge_index = torch.cat([
            edge_index_dict[e] + torch.tensor(
                [[offset[e[0]]], [offset[e[2]]]], device=device)
            for e in present
        ], dim=1)
        edge_type = torch.cat([
            torch.full((edge_index_dict[e].size(1), ),
                       self.edge_types.index(e), device=device)
            for e in present
        ])
        edge_attr = torch.cat([edge_attr_dict[e] for e in present])
        x = torch.cat([x_dict[t] for t in types])
        for layer, norms in zip(self.layers, self.norms):
            out = layer(x, edge_index, node_type, edge_type, edge_attr)
            parts = (x + out).split(sizes)
            x = torch.cat([norms[t](p) for t, p in zip(types, parts)])
        return dict(zip(types, x.split(sizes)))

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}(kind='{self.kind}', "
                f"num_layers={len(self.layers)}, "
                f"num_relations={len(self.edge_types)})")
