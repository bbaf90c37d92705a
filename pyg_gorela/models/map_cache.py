"""Everything GoRela computes from the map alone, kept for reuse."""

import pickle
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Union

import torch
from torch import Tensor
from torch.optim.optimizer import register_optimizer_step_post_hook
from torch_geometric.data import HeteroData
from torch_geometric.typing import EdgeType

from pyg_gorela.serialization import safe_load

_KEY_SEP = "__"
STALE_MESSAGE = (
    "the map cache was computed with other weights than the "
    "model's (it was trained or loaded since): compute it "
    "again with cache_map"
)
_optimizer_steps = 0


def _count_optimizer_step(optimizer, args, kwargs) -> None:
    global _optimizer_steps
    _optimizer_steps += 1


# Every optimizer step may change a model's map weights: GoRela recomputes their digest after one.
register_optimizer_step_post_hook(_count_optimizer_step)


def optimizer_steps() -> int:
    r"""How many optimizer steps (of any :class:`torch.optim.Optimizer`) this process has taken."""
    return _optimizer_steps


@dataclass
class MapCache:
    r"""The map-only part of a GoRela forward, computed once per map by
    :meth:`~pyg_gorela.models.GoRela.cache_map` and passed as
    ``cache`` to the forward of every scene on that map.

    Besides the lane-graph encoder's output it holds, for every HMP layer of
    the scene encoder and of the goal decoder, the edge part of the messages
    of every lane-lane relation (:func:`~pyg_gorela.models.fast_hmp.edge_terms`
    of their PairPose embeddings). All of it is viewpoint invariant, so one
    cache serves every frame. It is about
    ``num_layers x hidden x 4`` bytes per lane edge in float32 (18 MB on the
    real AV2 scenario's 5,983 lane edges and six layers), against
    ``hidden x 4`` bytes per lane node for the embedding alone.

    **Staleness.** A cache belongs to the weights it was computed with: it records a digest of the model's
    map weights (``weights``) and the forward refuses it when the model's digest differs. The model
    recomputes its digest only after something that may have changed its weights: an optimizer step (of any
    :class:`torch.optim.Optimizer`), :meth:`~torch.nn.Module.load_state_dict`, a move or cast (``to``,
    ``double``, ...) or a call to :meth:`~pyg_gorela.models.GoRela.weights_changed` (for weights written by
    other means, e.g. by hand under :func:`torch.no_grad`). Compute the cache again after training or
    loading other weights.

    Attributes:
        embedding (Tensor): ``[N, hidden]`` lane-graph encoder output
            (:meth:`~pyg_gorela.models.GoRela.encode_map`).
        edge_index_dict (dict): The lane relations ``{rel: [2, E_rel]}`` of
            the lane graph the cache was computed on; a scene must have the
            same.
        edge_terms (dict): ``{"scene" | "decoder": [{rel: [E_rel, hidden]}
            per layer]}`` (empty for the baselines' layers and for M4).
        weights (str, optional): Digest of the weights the cache was
            computed with (:meth:`~pyg_gorela.models.GoRela.map_weights_digest`);
            :obj:`None` skips that check.
    """

    embedding: Tensor
    edge_index_dict: Dict[EdgeType, Tensor]
    edge_terms: Dict[str, List[Dict[EdgeType, Tensor]]] = field(default_factory=dict)
    weights: Optional[str] = None

    def __repr__(self) -> str:
        layers = {stack: len(v) for stack, v in self.edge_terms.items()}
        return (
            f"{self.__class__.__name__}(lane_nodes="
            f"{self.embedding.size(0)}, relations="
            f"{len(self.edge_index_dict)}, layers={layers}, "
            f"dtype={self.embedding.dtype})"
        )

    def check(self, data: HeteroData, weights: Optional[str] = None) -> None:
        r"""Raises a :class:`ValueError` unless ``data`` has the lane graph
        this cache was computed on (same node count, same lane relations
        with the same edges) on the same device and, where both are known,
        the model's map weights digest ``weights`` is the cache's."""
        device = data["lane"].pose.device
        if self.embedding.device != device:
            raise ValueError(
                f"the map cache is on {self.embedding.device} but the scene on {device}: use cache.to({str(device)!r})"
            )
        num_lanes = data["lane"].num_nodes
        if self.embedding.size(0) != num_lanes:
            raise ValueError(
                f"the map cache holds {self.embedding.size(0)} lane nodes but the scene has {num_lanes}: a batch "
                f"needs the caches of its scenes' maps joined in batch order, MapCache.cat([cache of scene 0, "
                f"cache of scene 1, ...]) (data.map_index names each HighwaySim scene's map)"
            )
        relations = {e for e in data.edge_types if e[0] == "lane" and e[2] == "lane"}
        if relations != set(self.edge_index_dict):
            raise ValueError(
                f"the map cache was computed for the lane relations "
                f"{sorted(self.edge_index_dict)} but the scene has "
                f"{sorted(relations)}"
            )
        for edge_type, edge_index in self.edge_index_dict.items():
            if not torch.equal(data[edge_type].edge_index, edge_index):
                raise ValueError(
                    f"the map cache was computed for another lane graph: the edges of relation {edge_type} differ"
                )
        if weights is not None and self.weights is not None and weights != self.weights:
            raise ValueError(STALE_MESSAGE)

    def to(self, device: Optional[Union[str, torch.device]] = None, dtype: Optional[torch.dtype] = None) -> "MapCache":
        r"""A copy on ``device`` with the embeddings cast to ``dtype``
        (edge indices keep theirs)."""
        return MapCache(
            self.embedding.to(device, dtype),
            {e: v.to(device) for e, v in self.edge_index_dict.items()},
            {
                stack: [{e: t.to(device, dtype) for e, t in layer.items()} for layer in layers]
                for stack, layers in self.edge_terms.items()
            },
            self.weights,
        )

    @staticmethod
    def cat(caches: Sequence["MapCache"]) -> "MapCache":
        r"""The cache of a batch (:class:`torch_geometric.data.Batch`) of
        scenes with these caches, in that order: lane rows and edges
        concatenated, node indices offset as PyG batches them."""
        if not caches:
            raise ValueError("MapCache.cat needs at least one cache")
        first = caches[0]
        for cache in caches[1:]:
            if set(cache.edge_index_dict) != set(first.edge_index_dict) or {
                s: len(v) for s, v in cache.edge_terms.items()
            } != {s: len(v) for s, v in first.edge_terms.items()}:
                raise ValueError("MapCache.cat needs caches of the same model: their relations or layers differ")
            if cache.weights != first.weights:
                raise ValueError("MapCache.cat needs caches computed with the same weights")
        offsets = torch.tensor([0] + [c.embedding.size(0) for c in caches]).cumsum(0).tolist()
        edge_index = {
            e: torch.cat([c.edge_index_dict[e] + o for c, o in zip(caches, offsets)], dim=1)
            for e in first.edge_index_dict
        }
        terms = {
            stack: [
                {e: torch.cat([c.edge_terms[stack][i][e] for c in caches]) for e in layer}
                for i, layer in enumerate(layers)
            ]
            for stack, layers in first.edge_terms.items()
        }
        return MapCache(torch.cat([c.embedding for c in caches]), edge_index, terms, first.weights)

    def save(self, path) -> None:
        r"""Saves the cache with :func:`torch.save` as plain tensors and
        dicts, which :meth:`load` reads back with ``weights_only=True``."""
        torch.save(
            {
                "embedding": self.embedding,
                "edge_index_dict": {_KEY_SEP.join(e): v for e, v in self.edge_index_dict.items()},
                "edge_terms": {
                    stack: [{_KEY_SEP.join(e): t for e, t in layer.items()} for layer in layers]
                    for stack, layers in self.edge_terms.items()
                },
                "weights": self.weights,
            },
            path,
        )

    @classmethod
    def load(cls, path, map_location=None) -> "MapCache":
        r"""Loads a cache written by :meth:`save` with ``weights_only=True`` (a file cannot run code); any
        other file raises a :class:`ValueError` that names it, one holding other objects than tensors and
        plain containers an :class:`~pyg_gorela.serialization.UnsafeFileError` that also names the type."""
        try:
            state = safe_load(path, map_location=map_location, what="map cache")
        except (pickle.UnpicklingError, RuntimeError, EOFError) as e:
            raise ValueError(f"{path} is not a MapCache file (torch.load failed: {str(e).splitlines()[0]})") from e
        missing = [
            k for k in ("embedding", "edge_index_dict", "edge_terms") if not isinstance(state, dict) or k not in state
        ]
        if missing:
            raise ValueError(f"{path} is not a MapCache file written by MapCache.save: it lacks {missing}")

        def relation(key: str) -> EdgeType:
            return tuple(key.split(_KEY_SEP))

        return cls(
            state["embedding"],
            {relation(k): v for k, v in state["edge_index_dict"].items()},
            {
                stack: [{relation(k): t for k, t in layer.items()} for layer in layers]
                for stack, layers in state["edge_terms"].items()
            },
            state.get("weights"),
        )
