"""Everything GoRela computes from the map alone, kept for reuse."""

import pickle
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor
from torch_geometric.data import HeteroData
from torch_geometric.typing import EdgeType

from pyg_gorela.serialization import safe_load

_KEY_SEP = "__"
STALE_MESSAGE = (
    "the map cache was computed with other weights than the "
    "model's (they were trained, loaded, written, moved or "
    "cast since): compute it again with cache_map"
)
#: What :meth:`GoRela.map_weights_state <pyg_gorela.models.GoRela.map_weights_state>` returns: the model's count of
#: announced writes, moves and casts, and per map weight its data pointer and autograd version counter.
WeightsState = Tuple[int, Tuple[Tuple[int, int], ...]]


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

    **Staleness.** A cache belongs to the weights it was computed with: it records the state of the model's
    map weights (``weights_state``, :meth:`~pyg_gorela.models.GoRela.map_weights_state`: each tensor's data
    pointer and autograd version counter, and the model's count of moves and casts) and the forward refuses it
    when the model's state differs. Every in-place write to a weight raises its version counter (an optimizer step,
    :meth:`~torch.nn.Module.load_state_dict`, ``p.add_(...)`` under :func:`torch.no_grad`), and a move or cast
    (``to``, ``double``, ...) gives it new data, so any of them makes the cache stale; nothing is hashed and
    nothing outside the model is watched. Writes that bypass the version counter (through ``p.data``, or the
    ``fused=True`` optimizers of torch 2.13) and modules replaced inside a stage are not seen: call
    :meth:`~pyg_gorela.models.GoRela.weights_changed` after them. The state only has a meaning in the process
    that computed it, so :meth:`save` stores a digest of the map weights' values instead
    (``weights_fingerprint``, :meth:`~pyg_gorela.models.GoRela.map_weights_fingerprint`), and the first forward
    that uses a loaded cache compares it with the model's and then records the model's state: a cache saved from
    one checkpoint is refused by a model with other weights, and checked by hashing once, not on every use.

    Attributes:
        embedding (Tensor): ``[N, hidden]`` lane-graph encoder output
            (:meth:`~pyg_gorela.models.GoRela.encode_map`).
        edge_index_dict (dict): The lane relations ``{rel: [2, E_rel]}`` of
            the lane graph the cache was computed on; a scene must have the
            same.
        edge_terms (dict): ``{"scene" | "decoder": [{rel: [E_rel, hidden]}
            per layer]}`` (empty for the baselines' layers and for M4).
        weights_state (tuple, optional): The state of the map weights the
            cache was computed with
            (:meth:`~pyg_gorela.models.GoRela.map_weights_state`);
            :obj:`None` skips that check.
        weights_fingerprint (str, optional): A digest of the values of
            those weights (:meth:`~pyg_gorela.models.GoRela.map_weights_fingerprint`),
            written by :meth:`save` and checked when a loaded cache is
            first used; :obj:`None` skips that check.
    """

    embedding: Tensor
    edge_index_dict: Dict[EdgeType, Tensor]
    edge_terms: Dict[str, List[Dict[EdgeType, Tensor]]] = field(default_factory=dict)
    weights_state: Optional[WeightsState] = None
    weights_fingerprint: Optional[str] = None

    def __repr__(self) -> str:
        layers = {stack: len(v) for stack, v in self.edge_terms.items()}
        return (
            f"{self.__class__.__name__}(lane_nodes="
            f"{self.embedding.size(0)}, relations="
            f"{len(self.edge_index_dict)}, layers={layers}, "
            f"dtype={self.embedding.dtype})"
        )

    def check(self, data: HeteroData, weights_state: Optional[WeightsState] = None) -> None:
        r"""Raises a :class:`ValueError` unless ``data`` has the lane graph
        this cache was computed on (same node count, same lane relations
        with the same edges) on the same device and, where both are known,
        the model's map weights state ``weights_state`` is the cache's."""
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
        if weights_state is not None and self.weights_state is not None and weights_state != self.weights_state:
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
            self.weights_state,
            self.weights_fingerprint,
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
            if (cache.weights_state, cache.weights_fingerprint) != (first.weights_state, first.weights_fingerprint):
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
        return MapCache(
            torch.cat([c.embedding for c in caches]), edge_index, terms, first.weights_state, first.weights_fingerprint
        )

    def save(self, path) -> None:
        r"""Saves the cache with :func:`torch.save` as plain tensors, dicts
        and strings, which :meth:`load` reads back with ``weights_only=True``:
        without ``weights_state``, which has no meaning in another process,
        but with ``weights_fingerprint`` (:obj:`None` for a cache built by
        hand, which is not checked once loaded either)."""
        torch.save(
            {
                "weights_fingerprint": self.weights_fingerprint,
                "embedding": self.embedding,
                "edge_index_dict": {_KEY_SEP.join(e): v for e, v in self.edge_index_dict.items()},
                "edge_terms": {
                    stack: [{_KEY_SEP.join(e): t for e, t in layer.items()} for layer in layers]
                    for stack, layers in self.edge_terms.items()
                },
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
            weights_fingerprint=state.get("weights_fingerprint"),
        )
