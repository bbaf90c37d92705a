"""Input checks shared by the layers: clear errors instead of silent NaNs."""

from typing import Iterable, Optional, Sequence, Tuple

import torch
from torch import Tensor


def checking_values() -> bool:
    r"""Whether the checks that read tensor values back run: not while ``torch.compile`` or
    ``torch.export`` traces (a read-back would split the compiled graph); shapes and types are checked
    either way, and an eager call checks everything."""
    return not torch.compiler.is_compiling()


def check_poses(pose: Tensor, name: str = "pose") -> None:
    r"""Raises if ``pose`` is not a finite floating ``[N, 3]`` tensor."""
    if not isinstance(pose, Tensor):
        raise TypeError(f"{name} must be a tensor, got {type(pose).__name__}")
    if pose.dim() != 2 or pose.size(-1) != 3:
        raise ValueError(f"{name} must have shape [N, 3] (x, y, yaw), got {list(pose.shape)}")
    if not pose.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor, got {pose.dtype}")
    if checking_values() and not bool(torch.isfinite(pose).all()):
        bad = int((~torch.isfinite(pose)).any(dim=-1).sum())
        raise ValueError(f"{name} holds {bad} non-finite (NaN or inf) poses")


def check_index(index: Tensor, size: int, name: str) -> None:
    r"""Raises if ``index`` is not a 1-D integer tensor with values in
    ``[0, size)``."""
    if not isinstance(index, Tensor):
        raise TypeError(f"{name} must be a tensor, got {type(index).__name__}")
    if index.dim() != 1 or index.dtype not in (torch.long, torch.int32):
        raise ValueError(f"{name} must be a 1-D int64 or int32 tensor, got shape {list(index.shape)} and {index.dtype}")
    if checking_values() and index.numel() and (int(index.min()) < 0 or int(index.max()) >= size):
        raise IndexError(f"{name} holds indices outside [0, {size})")


def check_edge_index(edge_index: Tensor, num_src: int, num_dst: int, name: str = "edge_index") -> None:
    r"""Raises if ``edge_index`` is not a ``[2, E]`` integer tensor whose
    sources lie in ``[0, num_src)`` and targets in ``[0, num_dst)``."""
    check_edge_indices([(edge_index, num_src, num_dst, name)])


def check_edge_indices(checks: Sequence[Tuple[Tensor, int, int, str]]) -> None:
    r""":func:`check_edge_index` of several ``(edge_index, num_src, num_dst,
    name)``, with one host synchronisation in all (the range reductions of
    every relation are read back together), not three per relation: on a GPU
    each read-back stalls the stream. Raises for the first bad one."""
    ranges = []
    for edge_index, _, _, name in checks:
        if not isinstance(edge_index, Tensor):
            raise TypeError(f"{name} must be a tensor, got {type(edge_index).__name__}")
        if edge_index.dim() != 2 or edge_index.size(0) != 2:
            raise ValueError(f"{name} must have shape [2, E], got {list(edge_index.shape)}")
        if edge_index.dtype not in (torch.long, torch.int32):
            raise TypeError(f"{name} must be int64 or int32, got {edge_index.dtype}")
        if edge_index.numel() and checking_values():
            # [smallest index, largest source, largest target]
            ranges.append(torch.cat([edge_index.min().view(1), edge_index.amax(dim=1)]).long())
    if not ranges:
        return
    found = iter(torch.stack(ranges).tolist())
    for edge_index, num_src, num_dst, name in checks:
        if not edge_index.numel():
            continue
        lo, hi_src, hi_dst = next(found)
        if lo < 0:
            raise IndexError(f"{name} holds negative node indices")
        if hi_src >= num_src:
            raise IndexError(f"{name} source index {hi_src} is out of range for {num_src} source nodes")
        if hi_dst >= num_dst:
            raise IndexError(f"{name} target index {hi_dst} is out of range for {num_dst} target nodes")


def check_edge_attr(
    edge_attr: Optional[Tensor], num_edges: int, edge_dim: Optional[int], name: str = "edge_attr"
) -> None:
    r"""Raises if ``edge_attr`` does not match ``[num_edges, edge_dim]``
    (``num_edges=-1`` checks the width only, ``edge_dim=-1``, a width to be
    inferred, the number of rows only)."""
    if edge_dim is None:
        if edge_attr is not None:
            raise ValueError(f"{name} was given but the layer was built with edge_dim=None")
        return
    if edge_attr is None:
        raise ValueError(f"{name} is required (the layer was built with edge_dim={edge_dim})")
    if edge_attr.dim() != 2 or edge_dim >= 0 and edge_attr.size(1) != edge_dim:
        width = edge_dim if edge_dim >= 0 else "D"
        raise ValueError(f"{name} must have shape [E, {width}], got {list(edge_attr.shape)}")
    if num_edges >= 0 and edge_attr.size(0) != num_edges:
        raise ValueError(f"{name} has {edge_attr.size(0)} rows but there are {num_edges} edges")


def check_relations(given: Iterable, relations: Sequence[Tuple[str, str, str]], name: str) -> None:
    r"""Raises a :class:`ValueError` naming the relations of ``given`` (the
    keys of an ``*_dict``) that are not among the layer's ``relations``."""
    unknown = [e for e in given if tuple(e) not in relations]
    if unknown:
        raise ValueError(
            f"{name} has relations {unknown} that this layer has no weights for; its relations are {list(relations)}"
        )


#: Largest magnitude a node feature may have: GoRela's features are metres, seconds and flags, so a value
#: beyond this is a unit or data error (and overflows float32 in the layers' products before long).
MAX_FEATURE_MAGNITUDE = 1e6


def check_features(x: Tensor, name: str, scene_of_row: Optional[Tensor] = None, scene_ids=None) -> None:
    r"""Raises a :class:`ValueError` naming ``name`` (``"data['agent'].x"``), the first bad row (and its
    step and column) if ``x`` holds a NaN, an infinity or a value of magnitude above
    :data:`MAX_FEATURE_MAGNITUDE`. ``scene_of_row`` (``[rows]``, e.g. ``data['agent'].batch``) and
    ``scene_ids`` (one per scene) add the scene of that row to the message."""
    if not x.is_floating_point() or x.numel() == 0 or not checking_values():
        return
    bad = ~torch.isfinite(x) | (x.abs() > MAX_FEATURE_MAGNITUDE)
    if not bool(bad.any()):
        return
    where = bad.nonzero()[0].tolist()  # the first bad element, rows first
    value = float(x[tuple(where)])
    what = "a non-finite value" if not torch.isfinite(torch.tensor(value)) else "a value of magnitude above 1e6"
    place = f"row {where[0]}" + (f", step {where[1]}" if x.dim() == 3 else "") + f", column {where[-1]}"
    if scene_ids is not None:
        ids = [scene_ids] if isinstance(scene_ids, str) else list(scene_ids)
        scene = int(scene_of_row[where[0]]) if scene_of_row is not None else 0
        if scene < len(ids) and ids[scene] and (scene_of_row is not None or len(ids) == 1):
            place += f" (scene {ids[scene]!r})"
    rows = int(bad.reshape(x.size(0), -1).any(dim=1).sum())
    raise ValueError(
        f"{name} has {what} ({value:g}) at {place}; bad rows: {rows} of {x.size(0)}: check the scene's inputs "
        f"(positions, headings, velocities and sizes of build_scene_graph, the map of build_lane_graph)"
    )
