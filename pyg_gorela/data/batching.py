"""Batching scene graphs: PyG's collation, after checking that the scenes carry the same attributes.

:meth:`torch_geometric.data.Batch.from_data_list` takes the attributes of the *first* scene: a batch that
starts with a scene without targets (``y``, a test-split scene) silently loses the targets of every other
scene, and one that starts with a scene with targets fails with a bare ``KeyError: 'y'``.
"""

from __future__ import annotations

from typing import Any, List, Optional, Sequence

from torch_geometric.data.data import BaseData
from torch_geometric.loader import DataLoader
from torch_geometric.loader.dataloader import Collater

__all__ = ["check_batchable", "SceneCollater", "SceneLoader"]


def _keys(data: BaseData) -> frozenset:
    """``(store, key)`` pairs of a scene; the store is ``""`` for graph-level attributes."""
    out = []
    for store in data.stores:
        key = getattr(store, "_key", None)
        name = "" if key is None else key if isinstance(key, str) else "__".join(key)
        out.extend((name, k) for k in store.keys())
    return frozenset(out)


def _name(data: BaseData, index: int) -> str:
    sid = getattr(data, "scenario_id", None)
    return f"scene {index} ({sid!r})" if sid else f"scene {index}"


def check_batchable(data_list: Sequence[BaseData]) -> None:
    r"""Raise a :class:`ValueError` naming the scenes and attributes when the scenes of ``data_list`` do
    not all carry the same attributes (for example scenes with targets ``agent.y`` mixed with test-split
    scenes without them), which :class:`~torch_geometric.data.Batch` cannot batch correctly."""
    if len(data_list) < 2:
        return
    first = _keys(data_list[0])
    for i, data in enumerate(data_list[1:], start=1):
        keys = _keys(data)
        if keys == first:
            continue
        only_first = sorted(f"{s}.{k}" if s else k for s, k in first - keys)
        only_this = sorted(f"{s}.{k}" if s else k for s, k in keys - first)
        a, b = _name(data_list[0], 0), _name(data, i)
        if ("agent", "y") in first ^ keys:
            with_y, without_y = (a, b) if ("agent", "y") in first else (b, a)
            raise ValueError(
                f"cannot batch scenes with targets and scenes without: {with_y} has 'agent.y', "
                f"{without_y} has not (a test-split scene, which has no future); batch the "
                f"test split separately or drop the scenes without 'y'"
            )
        raise ValueError(
            f"cannot batch scenes with different attributes: {a} alone has {only_first}, {b} alone has {only_this}"
        )


class SceneCollater(Collater):
    """PyG's :class:`~torch_geometric.loader.dataloader.Collater` that first runs :func:`check_batchable`
    on lists of graphs."""

    def __call__(self, batch: List[Any]) -> Any:
        if batch and isinstance(batch[0], BaseData):
            check_batchable(batch)
        return super().__call__(batch)


class SceneLoader(DataLoader):
    r"""A :class:`torch_geometric.loader.DataLoader` whose batches are checked by :func:`check_batchable`:
    scenes with and without targets in one batch raise a :class:`ValueError` naming them, never a
    ``KeyError`` or a batch that silently lacks ``y``. Takes the arguments of
    :class:`~torch_geometric.loader.DataLoader`."""

    def __init__(
        self,
        dataset: Any,
        batch_size: int = 1,
        shuffle: bool = False,
        follow_batch: Optional[List[str]] = None,
        exclude_keys: Optional[List[str]] = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(dataset, batch_size, shuffle, follow_batch=follow_batch, exclude_keys=exclude_keys, **kwargs)
        self.collate_fn = SceneCollater(dataset, follow_batch, exclude_keys)
