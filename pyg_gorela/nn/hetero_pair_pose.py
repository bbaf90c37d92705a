"""PairPose edge embeddings for every relation of a heterogeneous graph."""

from typing import Dict, List, Optional, Tuple

import torch
from torch import Tensor
from torch.nn import Module, ModuleDict
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.nn.pair_pose import Displacement, FreqMode, PairPose, _features_of_checked
from pyg_gorela.nn.validation import check_edge_indices, check_poses, check_relations


class HeteroPairPose(Module):
    r"""Computes :class:`PairPose` embeddings
    :math:`\mathbf{e}_{i \to j} = \mathrm{MLP}(\mathbf{g}_{i \to j})` for
    every relation of a heterogeneous graph, ready to be passed as
    ``edge_attr_dict`` to :class:`~pyg_gorela.nn.HeteroHMP` (or to a
    :class:`torch_geometric.nn.HeteroConv`).

    With ``shared=True`` one MLP serves all relations and runs once over the
    concatenated edges (the edge class enters through the relation-specific
    weights of the message layer); with ``shared=False`` each relation has
    its own MLP.

    Args:
        out_channels (int): Width of the edge embeddings.
        edge_types (list): Relations ``(src, rel, dst)``.
        num_freqs (int, optional): Distance frequencies. (default: :obj:`16`)
        hidden_channels (int, optional): MLP hidden width; :obj:`None` uses
            ``out_channels``. (default: :obj:`None`)
        num_layers (int, optional): MLP depth. (default: :obj:`2`)
        freq_mode (str, optional): See
            :func:`~pyg_gorela.nn.pair_pose_frequencies`.
            (default: :obj:`"inverse"`)
        shared (bool, optional): One MLP for all relations.
            (default: :obj:`True`)
        displacement (str, optional): :obj:`"polar"` (the paper) or
            :obj:`"polar+cartesian"`, see
            :func:`~pyg_gorela.nn.pair_pose_features`.
            (default: :obj:`"polar"`)

    Shapes:
        - **input:** ``pose_dict`` ``{type: (|V_t|, 3)}``, ``edge_index_dict``
          ``{rel: (2, |E_r|)}``
        - **output:** ``{rel: (|E_r|, F_out)}`` for every relation present

    Relations of ``edge_types`` missing from the input are left out of the
    output; a relation the layer does not know is an error.
    """

    def __init__(
        self,
        out_channels: int,
        edge_types: List[EdgeType],
        num_freqs: int = 16,
        hidden_channels: Optional[int] = None,
        num_layers: int = 2,
        freq_mode: FreqMode = "inverse",
        shared: bool = True,
        displacement: Displacement = "polar",
    ):
        super().__init__()
        self.out_channels = out_channels
        self.edge_types = [tuple(e) for e in edge_types]
        self.shared = shared

        def make() -> PairPose:
            return PairPose(out_channels, num_freqs, hidden_channels, num_layers, freq_mode, displacement=displacement)

        if shared:
            self.encoder = make()
        else:
            self.encoders = ModuleDict({"__".join(e): make() for e in self.edge_types})

    def reset_parameters(self):
        for module in self.children():
            module.reset_parameters()

    def _check(self, pose_dict: Dict[NodeType, Tensor], edge_index_dict: Dict[EdgeType, Tensor]) -> None:
        """Raises unless every pose tensor is finite ``[N, 3]``, every
        relation's node types have poses and its edge indices fit them."""
        for node_type, pose in pose_dict.items():
            check_poses(pose, f"pose_dict['{node_type}']")
        for src, rel, dst in edge_index_dict:
            for node_type in (src, dst):
                if node_type not in pose_dict:
                    raise ValueError(
                        f"pose_dict has no poses for node type '{node_type}' of relation {(src, rel, dst)}"
                    )
        check_edge_indices(
            [
                (ei, pose_dict[e[0]].size(0), pose_dict[e[2]].size(0), f"edge_index_dict[{e}]")
                for e, ei in edge_index_dict.items()
            ]
        )

    def _endpoints(
        self, pose_dict: Dict[NodeType, Tensor], edge_type: EdgeType, edge_index: Tensor
    ) -> Tuple[Tensor, Tensor]:
        """Source and target poses of one relation's (checked) edges."""
        src, _, dst = edge_type
        return (pose_dict[src].index_select(0, edge_index[0]), pose_dict[dst].index_select(0, edge_index[1]))

    def features(self, pose_dict: Dict[NodeType, Tensor], edge_type: EdgeType, edge_index: Tensor) -> Tensor:
        r"""The raw invariant features :math:`\mathbf{g}` of one relation."""
        self._check(pose_dict, {edge_type: edge_index})
        return self._features(pose_dict, edge_type, edge_index)

    def _features(self, pose_dict: Dict[NodeType, Tensor], edge_type: EdgeType, edge_index: Tensor) -> Tensor:
        """:meth:`features` of checked inputs."""
        encoder = self.encoder if self.shared else self.encoders["__".join(edge_type)]
        return _features_of_checked(
            *self._endpoints(pose_dict, edge_type, edge_index),
            encoder.num_freqs,
            encoder.freq_mode,
            encoder.displacement,
        )

    def forward(
        self, pose_dict: Dict[NodeType, Tensor], edge_index_dict: Dict[EdgeType, Tensor]
    ) -> Dict[EdgeType, Tensor]:
        check_relations(edge_index_dict, self.edge_types, "edge_index_dict")
        present = [e for e in self.edge_types if e in edge_index_dict]
        if not present:
            return {}
        self._check(pose_dict, {e: edge_index_dict[e] for e in present})
        # Poses may be float64 (e.g. a map frame kilometres from its origin):
        # the geometry is computed in their dtype, the MLP in its own.
        dtype = next(self.parameters()).dtype
        if not self.shared:
            return {
                e: self.encoders["__".join(e)].mlp(self._features(pose_dict, e, edge_index_dict[e]).to(dtype))
                for e in present
            }
        # One feature computation and one MLP call over the edges of all
        # relations: many small relations cost kernel launches, not FLOPs.
        ends = [self._endpoints(pose_dict, e, edge_index_dict[e]) for e in present]
        feats = _features_of_checked(
            torch.cat([s for s, _ in ends]),
            torch.cat([d for _, d in ends]),
            self.encoder.num_freqs,
            self.encoder.freq_mode,
            self.encoder.displacement,
        )
        out = self.encoder.mlp(feats.to(dtype))
        return dict(zip(present, out.split([s.size(0) for s, _ in ends])))

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.out_channels}, "
            f"num_relations={len(self.edge_types)}, shared={self.shared})"
        )
