r"""Testing tools for viewpoint invariance: for any forecaster
(:func:`assert_se2_invariant`) and for any model on any heterogeneous graph
(:func:`assert_graph_invariant`).

Modelled on ``e3nn.util.test.assert_equivariant``: transform the input, run
the model, map the output back, and report the largest difference.
"""

import copy
import itertools
import math
import re
from typing import Any, Callable, Dict, Iterable, List, Literal, Mapping, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor
from torch_geometric.data import HeteroData
from torch_geometric.typing import EdgeType, NodeType

from pyg_gorela.geometry import rotate_vectors, wrap_angle
from pyg_gorela.models.forecast import Forecast

#: The library's scene schema: its poses and points in the scene frame (all
#: other attributes of :func:`~pyg_gorela.data.build_scene_graph` are
#: viewpoint invariant by construction). ``agent.y`` is a position that no
#: name rule finds.
POSE_KEYS = (("lane", "pose"), ("agent", "pose"), ("agent", "history_pose"))
POINT_KEYS = (("agent", "y"),)
#: Largest number of modes matched exactly (by trying every permutation).
MAX_MATCHED_MODES = 8

#: ``(store, attribute)``: a node type or an edge type, and an attribute name.
AttrKey = Tuple[Union[NodeType, EdgeType], str]
OutputKind = Literal["invariant", "points", "poses", "vectors"]
OUTPUT_KINDS = ("invariant", "points", "poses", "vectors")

# Names taken for poses ([..., 3]: x, y, yaw) and positions ([..., 2]) of the
# graph's frame: an attribute that looks like one is moved or named.
_POSE_NAME = re.compile(r"^(.*_)?poses?$")
_POINT_NAME = re.compile(r"^(.*_)?(pos|positions?)$")
# Attributes that hold zeros where a mask is off: they stay zeros when moved.
_MASKS = {"history_pose": "history_observed", "y": "y_valid"}


def _store_keys(data: HeteroData) -> List[Union[NodeType, EdgeType]]:
    return list(data.node_types) + list(data.edge_types)


def geometric_attributes(data: HeteroData) -> Tuple[List[AttrKey], List[AttrKey]]:
    r"""The attributes of ``data`` whose names say they are poses or
    positions in the graph's frame: ``(poses, points)``, each a list of
    ``(node or edge type, name)``. A pose is named ``pose``, ``poses`` or
    ``*_pose`` (``history_pose``); a position ``pos``, ``position``,
    ``positions`` or ``*_pos`` / ``*_position(s)``."""
    poses, points = [], []
    for key in _store_keys(data):
        for name, value in data[key].items():
            if not isinstance(value, Tensor):
                continue
            if _POSE_NAME.match(name):
                poses.append((key, name))
            elif _POINT_NAME.match(name):
                points.append((key, name))
    return poses, points


def _keys(keys: Optional[Iterable[AttrKey]], argument: str, data: HeteroData) -> Optional[List[AttrKey]]:
    """Checks that every named attribute exists."""
    if keys is None:
        return None
    out = []
    for item in keys:
        if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], str)):
            raise TypeError(f"{argument} takes (node or edge type, attribute name) pairs, got {item!r}")
        store, name = item
        store = tuple(store) if isinstance(store, list) else store
        if store not in _store_keys(data):
            raise ValueError(f"{argument} names {item!r}, but the graph has no node or edge type {store!r}")
        if name not in data[store]:
            raise ValueError(f"{argument} names {item!r}, but data[{store!r}] has no attribute {name!r}")
        out.append((store, name))
    return out


def _resolve(
    data: HeteroData,
    poses: Optional[Iterable[AttrKey]],
    points: Optional[Iterable[AttrKey]],
    vectors: Optional[Iterable[AttrKey]],
    fixed: Iterable[AttrKey],
) -> Tuple[List[AttrKey], List[AttrKey], List[AttrKey]]:
    """The attributes to move as poses, points and vectors; raises for one
    that looks geometric and is neither moved nor declared ``fixed``."""
    named = {
        "poses": _keys(poses, "poses", data),
        "points": _keys(points, "points", data),
        "vectors": _keys(vectors, "vectors", data) or [],
        "fixed": _keys(fixed, "fixed", data) or [],
    }
    seen: Dict[AttrKey, str] = {}
    for argument, keys in named.items():
        for key in keys or []:
            if key in seen:
                raise ValueError(f"{key!r} is named in both {seen[key]}= and {argument}=")
            seen[key] = argument
    by_name_poses, by_name_points = geometric_attributes(data)
    if named["poses"] is None:
        named["poses"] = [k for k in by_name_poses if k not in seen]
    if named["points"] is None:
        named["points"] = [k for k in by_name_points if k not in seen and k not in named["poses"]]
    moved = set(named["poses"]) | set(named["points"]) | set(named["vectors"]) | set(named["fixed"])
    unmoved = [k for k in by_name_poses + by_name_points if k not in moved]
    if unmoved:
        listed = ", ".join(f"data[{store!r}].{name}" for store, name in unmoved)
        raise ValueError(
            f"{listed} {'looks' if len(unmoved) == 1 else 'look'} like a pose or position but would not be moved: "
            f"name {'it' if len(unmoved) == 1 else 'them'} in poses= ([..., 3] x, y, yaw), points= ([..., 2]) or "
            f"fixed= (attributes that do not depend on the frame)"
        )
    for argument, width in (("poses", 3), ("points", 2), ("vectors", 2)):
        for store, name in named[argument]:
            value = data[store][name]
            if not (
                isinstance(value, Tensor) and value.is_floating_point() and value.dim() and value.size(-1) == width
            ):
                shape = list(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(
                    f"{argument}= needs floating tensors of shape [..., {width}], but data[{store!r}].{name} is {shape}"
                )
    return named["poses"], named["points"], named["vectors"]


def transform_graph(
    data: HeteroData,
    angle: float,
    translation: Sequence[float] = (0.0, 0.0),
    poses: Optional[Iterable[AttrKey]] = None,
    points: Optional[Iterable[AttrKey]] = None,
    vectors: Optional[Iterable[AttrKey]] = None,
    fixed: Iterable[AttrKey] = (),
) -> HeteroData:
    r"""Any heterogeneous graph seen after the rigid motion
    :math:`p \mapsto R(\theta) p + t` of its frame.

    Poses ``[..., 3]`` get their centroids moved and :math:`\theta` added to
    their yaws (wrapped to :math:`[-\pi, \pi)`), points ``[..., 2]`` are
    moved, vectors ``[..., 2]`` (velocities, directions) are rotated. A graph
    with a graph-level ``origin`` ``[B, 2]`` (the library's scenes: their
    coordinates are relative to it) keeps its coordinates re-centred on the
    moved origin: they only rotate, and ``origin`` (float64) becomes
    :math:`R(\theta)\,o + t`.

    Nothing is left unmoved silently: every attribute whose name says it is
    a pose or a position (:func:`geometric_attributes`) is moved, or named in
    ``fixed``, or the call raises a :class:`ValueError` naming it.

    Args:
        data (HeteroData): A graph or a batch of graphs.
        angle (float): Rotation :math:`\theta` in radians.
        translation (sequence, optional): :math:`t` in the graph's units.
            (default: :obj:`(0, 0)`)
        poses (list, optional): ``(node or edge type, attribute)`` pairs of
            the poses to move; :obj:`None`: every attribute named ``pose``,
            ``poses`` or ``*_pose``. (default: :obj:`None`)
        points (list, optional): The positions to move; :obj:`None`: every
            attribute named ``pos``, ``position(s)``, ``*_pos`` or
            ``*_position(s)``. (default: :obj:`None`)
        vectors (list, optional): Vectors to rotate. (default: :obj:`None`)
        fixed (list, optional): Attributes named like poses or positions
            that do not depend on the frame (already relative), left as they
            are. (default: :obj:`()`)
    """
    if not isinstance(data, HeteroData):
        raise TypeError(f"'data' must be a HeteroData graph (or batch), got {type(data).__name__}")
    poses, points, vectors = _resolve(data, poses, points, vectors, fixed)
    recentred = "origin" in data
    out = copy.copy(data)
    for kind, keys in (("poses", poses), ("points", points), ("vectors", vectors)):
        for store_key, name in keys:
            store = data[store_key]
            value = store[name]
            theta = torch.tensor(angle, dtype=value.dtype, device=value.device)
            moved = rotate_vectors(value[..., :2], theta)
            if kind != "vectors" and not recentred:
                moved = moved + torch.as_tensor(translation, dtype=value.dtype, device=value.device)
            if kind == "poses":
                moved = torch.cat([moved, wrap_angle(value[..., 2:] + theta)], dim=-1)
            mask = _MASKS.get(name)
            if mask in store and store[mask].shape == value.shape[:-1]:
                # zeros where unobserved or invalid stay zeros
                moved = moved * store[mask].unsqueeze(-1)
            out[store_key][name] = moved
    if recentred:
        origin = data.origin.to(torch.float64)
        theta = torch.tensor(angle, dtype=torch.float64, device=origin.device)
        out.origin = rotate_vectors(origin, theta) + torch.as_tensor(
            translation, dtype=torch.float64, device=origin.device
        )
    return out


def transform_scene(data: HeteroData, angle: float, translation: Sequence[float] = (0.0, 0.0)) -> HeteroData:
    r"""The scene seen after the rigid motion
    :math:`p \mapsto R(\theta) p + t` of the map (city) frame
    (:func:`transform_graph` with the library's schema).

    Scene-frame coordinates are re-centred on the moved origin, so they only
    rotate: every pose of every node type (``pose``, ``*_pose``: a node type
    of your own too) and every point of the schema is rotated about the
    scene origin, yaws shift by :math:`\theta`, and ``data.origin``
    (float64) becomes :math:`R(\theta)\,o + t`. A scene without ``origin``
    is moved by :math:`R(\theta) p + t` itself. Works on single scenes and
    batches. Attributes named like positions (``pos``, ``*_position``, see
    :func:`geometric_attributes`) are moved as points; one that is not
    ``[..., 2]`` raises a :class:`ValueError` (use :func:`transform_graph`
    and say how to move it).
    """
    if not isinstance(data, HeteroData):
        raise TypeError(f"'data' must be a HeteroData scene (or batch), got {type(data).__name__}")
    _, points = geometric_attributes(data)
    points += [k for k in POINT_KEYS if k[0] in data.node_types and k[1] in data[k[0]]]
    return transform_graph(data, angle, translation, points=points)


def _city_trajectories(forecast: Forecast, data: HeteroData) -> Tensor:
    if "origin" in data:
        return forecast.to_city(data.origin.to(torch.float64))
    return forecast.trajectories.to(torch.float64)


def mode_set_distance(
    traj: Tensor, prob: Tensor, other_traj: Tensor, other_prob: Tensor, match_modes: bool = True
) -> Tensor:
    r"""``[A]`` per agent, the largest distance between two forecasts of the
    same agents: over its modes, the largest waypoint distance (metres) or
    probability difference, whichever is larger.

    With ``match_modes`` the modes are compared as a set: each agent's modes
    are matched by the permutation that minimises that largest difference
    (exact, every permutation is tried, up to :obj:`MAX_MATCHED_MODES`
    modes). The order of the modes carries no meaning for the Argoverse 2
    metrics, and two modes whose probabilities are within rounding of each
    other may swap ranks in another frame. Without it, mode :math:`k` is
    compared with mode :math:`k`.

    Args:
        traj (Tensor): ``[A, K, T, 2]`` trajectories.
        prob (Tensor): ``[A, K]`` mode probabilities.
        other_traj (Tensor): ``[A, K, T, 2]``, same frame.
        other_prob (Tensor): ``[A, K]``.
        match_modes (bool, optional): Compare the modes as a set.
            (default: :obj:`True`)
    """
    if traj.dim() != 4 or traj.shape != other_traj.shape:
        raise ValueError(
            f"traj and other_traj must both have shape "
            f"[A, K, T, 2], got {list(traj.shape)} and "
            f"{list(other_traj.shape)}"
        )
    if prob.shape != traj.shape[:2] or other_prob.shape != prob.shape:
        raise ValueError(
            f"prob and other_prob must have shape "
            f"{list(traj.shape[:2])}, got {list(prob.shape)} "
            f"and {list(other_prob.shape)}"
        )
    num_modes = traj.size(1)
    if not match_modes:
        dist = (traj - other_traj).norm(dim=-1).amax(dim=-1)
        return torch.maximum(dist, (prob - other_prob).abs().to(dist.dtype)).amax(dim=1)
    if num_modes > MAX_MATCHED_MODES:
        raise ValueError(
            f"match_modes tries every permutation of the modes, "
            f"at most {MAX_MATCHED_MODES} of them; got "
            f"{num_modes} (pass match_modes=False)"
        )
    # cost[a, k, j]: mode k of the first forecast against mode j of the other
    dist = (traj.unsqueeze(2) - other_traj.unsqueeze(1)).norm(dim=-1)
    cost = torch.maximum(dist.amax(dim=-1), (prob.unsqueeze(2) - other_prob.unsqueeze(1)).abs().to(dist.dtype))
    perms = torch.tensor(list(itertools.permutations(range(num_modes))), device=cost.device)  # [P, K]
    rows = torch.arange(num_modes, device=cost.device)
    # agents in chunks, so that [chunk, P, K] stays small for 8 modes
    chunk = max(1, (1 << 22) // perms.numel())
    return (
        torch.cat([part[:, rows, perms].amax(dim=2).amin(dim=1) for part in cost.split(chunk)])
        if cost.size(0)
        else cost.new_zeros(0)
    )


def se2_invariance_distances(
    model: Callable[[HeteroData], Forecast],
    data: HeteroData,
    angle: float,
    translation: Sequence[float] = (0.0, 0.0),
    match_modes: bool = True,
    reference: Optional[Forecast] = None,
) -> Tensor:
    r"""``[P]`` per predicted agent, how far a model's forecast moves when
    the scene is seen after the rigid motion ``(angle, translation)`` of the
    map frame (:func:`transform_scene`): the city-frame forecasts on both
    are compared by :func:`mode_set_distance` (metres, or probability),
    float64.

    Args:
        model (callable): Maps a scene (batch) to a
            :class:`~pyg_gorela.models.Forecast`.
        data (HeteroData): A scene or a batch in the library's schema.
        angle (float): Rotation in radians.
        translation (sequence, optional): Shift in metres.
            (default: :obj:`(0, 0)`)
        match_modes (bool, optional): See :func:`mode_set_distance`.
            (default: :obj:`True`)
        reference (Forecast, optional): ``model(data)`` if already computed.
    """
    with torch.no_grad():
        if reference is None:
            reference = model(data)
        moved = transform_scene(data, angle, translation)
        forecast = model(moved)
    city = _city_trajectories(forecast, moved)
    back = rotate_vectors(
        city - torch.as_tensor(translation, dtype=torch.float64), torch.tensor(-angle, dtype=torch.float64)
    )
    return mode_set_distance(
        _city_trajectories(reference, data),
        reference.probabilities.to(torch.float64),
        back,
        forecast.probabilities.to(torch.float64),
        match_modes,
    )


def se2_invariance_error(
    model: Callable[[HeteroData], Forecast],
    data: HeteroData,
    transforms: Optional[Iterable[Tuple[float, Sequence[float]]]] = None,
    seed: int = 0,
    match_modes: bool = True,
) -> float:
    r"""Largest distance in metres between a model's city-frame trajectories
    on ``data`` and on transformed copies of it, mapped back (and the largest
    absolute difference of the mode probabilities, whichever is larger);
    NaN if any forecast has a NaN. The largest of
    :func:`se2_invariance_distances` over ``transforms``.

    Args:
        model (callable): Maps a scene (batch) to a
            :class:`~pyg_gorela.models.Forecast`; e.g. a
            :class:`~pyg_gorela.models.GoRela` in ``eval()`` mode.
        data (HeteroData): A scene or a batch in the library's schema.
        transforms (iterable, optional): ``(angle, (tx, ty))`` pairs; by
            default three random rotations with translations up to 10 km.
        seed (int, optional): Seed of the default transforms.
        match_modes (bool, optional): Compare each agent's modes as a set
            (see :func:`mode_set_distance`): a trained model's near-tied
            modes may swap ranks in another frame without any trajectory
            changing. :obj:`False` compares mode :math:`k` with mode
            :math:`k`. (default: :obj:`True`)
    """
    if transforms is None:
        transforms = _default_transforms(seed, (0.0, 100.0, 10_000.0))
    with torch.no_grad():
        reference = model(data)
    errors = [torch.zeros(1, dtype=torch.float64)]
    for angle, translation in transforms:
        errors.append(se2_invariance_distances(model, data, angle, translation, match_modes, reference))
    # torch's max propagates NaN (Python's max would drop it)
    return float(torch.cat(errors).max())


def assert_se2_invariant(
    model: Callable[[HeteroData], Forecast], data: HeteroData, atol: float = 1e-3, **kwargs
) -> float:
    r"""Asserts :func:`se2_invariance_error` ``<= atol`` (metres); returns
    the error. Raises :class:`AssertionError` naming the error otherwise."""
    error = se2_invariance_error(model, data, **kwargs)
    if not error <= atol:
        raise AssertionError(
            f"model is not SE(2) invariant: its forecasts moved by "
            f"{error:.3g} m (or probability) under rotation + translation, "
            f"more than atol={atol:g}"
        )
    return error


#: Largest translations of the default transforms of
#: :func:`graph_invariance_errors` (one rotation each; the first is a pure
#: rotation).
GRAPH_TRANSLATION_SCALES = (0.0, 100.0, 1000.0)


def _default_transforms(seed: int, scales: Sequence[float]) -> List[Tuple[float, List[float]]]:
    gen = torch.Generator().manual_seed(seed)
    transforms = []
    for scale in scales:
        angle = float(torch.rand(1, generator=gen)) * 2 * math.pi
        t = (torch.rand(2, generator=gen, dtype=torch.float64) - 0.5) * 2
        transforms.append((angle, (t * scale).tolist()))
    return transforms


def _lookup(result: Any, key: Any) -> Any:
    if isinstance(result, (Mapping, tuple, list)):
        return result[key]
    return getattr(result, key)


def _named_outputs(result: Any, outputs: Optional[Union[str, Mapping[Any, str]]]) -> Dict[Any, Tuple[Tensor, str]]:
    """``{name: (tensor, kind)}`` of the outputs to compare."""
    if outputs is None or isinstance(outputs, str):
        kind = outputs or "invariant"
        if kind not in OUTPUT_KINDS:
            raise ValueError(f"outputs={kind!r} is not one of {list(OUTPUT_KINDS)}")
        if isinstance(result, Tensor):
            return {"output": (result, kind)}
        if outputs is None and isinstance(result, Mapping) and all(isinstance(v, Tensor) for v in result.values()):
            return {k: (v, "invariant") for k, v in result.items()}
        raise ValueError(
            f"the model returned a {type(result).__name__}: name the outputs to compare and how they move, e.g. "
            f"outputs={{'lane': 'invariant', 'trajectories': 'points'}} (kinds: {', '.join(OUTPUT_KINDS)})"
        )
    named = {}
    for key, kind in outputs.items():
        if kind not in OUTPUT_KINDS:
            raise ValueError(f"outputs[{key!r}] is {kind!r}, not one of {list(OUTPUT_KINDS)}")
        try:
            value = _lookup(result, key)
        except (KeyError, IndexError, AttributeError, TypeError):
            raise ValueError(f"the model's output ({type(result).__name__}) has no {key!r}") from None
        if not isinstance(value, Tensor):
            raise TypeError(f"the model's output {key!r} is a {type(value).__name__}, not a tensor")
        named[key] = (value, kind)
    return named


def _output_distance(
    key: Any, before: Tensor, after: Tensor, kind: str, angle: float, translation: Sequence[float], recentred: bool
) -> Tensor:
    """The largest distance between an output and its moved counterpart
    mapped back (float64, 0-d)."""
    if before.shape != after.shape:
        raise ValueError(
            f"the model's output {key!r} has shape {list(before.shape)} on the graph and {list(after.shape)} "
            f"on the moved graph"
        )
    width = {"points": 2, "vectors": 2, "poses": 3}.get(kind)
    if width is not None and (before.dim() == 0 or before.size(-1) != width):
        raise ValueError(
            f"output {key!r} is compared as {kind}, which needs shape [..., {width}], got {list(before.shape)}"
        )
    a, b = before.detach().to(torch.float64), after.detach().to(before.device, torch.float64)
    if kind == "invariant":
        diff = (a - b).abs()
    else:
        xy = b[..., :2]
        if kind != "vectors" and not recentred:
            xy = xy - torch.as_tensor(translation, dtype=torch.float64, device=xy.device)
        back = rotate_vectors(xy, torch.tensor(-angle, dtype=torch.float64, device=xy.device))
        diff = (a[..., :2] - back).norm(dim=-1)
        if kind == "poses":
            diff = torch.maximum(diff, wrap_angle(b[..., 2] - angle - a[..., 2]).abs())
    return diff.max() if diff.numel() else diff.new_zeros(())


def graph_invariance_errors(
    model: Callable[[HeteroData], Any],
    data: HeteroData,
    outputs: Optional[Union[str, Mapping[Any, OutputKind]]] = None,
    transforms: Optional[Iterable[Tuple[float, Sequence[float]]]] = None,
    seed: int = 0,
    poses: Optional[Iterable[AttrKey]] = None,
    points: Optional[Iterable[AttrKey]] = None,
    vectors: Optional[Iterable[AttrKey]] = None,
    fixed: Iterable[AttrKey] = (),
) -> Dict[Any, float]:
    r"""How far any model's outputs move when its heterogeneous graph is seen
    after rigid motions (:func:`transform_graph`): per named output, the
    largest difference over ``transforms`` (float64; NaN if an output has a
    NaN).

    Each output is compared as its kind says: ``"invariant"`` (node
    embeddings, logits, probabilities: the largest absolute difference),
    ``"points"`` ``[..., 2]`` (trajectories: mapped back by the inverse
    motion, the largest distance), ``"poses"`` ``[..., 3]`` (also the
    wrapped yaw difference) or ``"vectors"`` ``[..., 2]`` (rotated back).
    Outputs in a graph with an ``origin`` are taken as relative to it, like
    its coordinates.

    Args:
        model (callable): Maps the graph to its outputs: a tensor, a dict
            (e.g. ``x_dict``), a tuple or an object with attributes (e.g. a
            :class:`~pyg_gorela.models.Forecast`). Wrap a model that takes
            tensors: ``lambda d: model(d.x_dict, d.pose_dict,
            d.edge_index_dict)``. Put it in ``eval()`` mode.
        data (HeteroData): The graph (or a batch).
        outputs (str or dict, optional): ``{key: kind}`` of the outputs to
            compare, keys into the model's output; a kind alone for a model
            that returns one tensor. :obj:`None`: every tensor of the output
            (a tensor or a dict of tensors) is invariant.
            (default: :obj:`None`)
        transforms (iterable, optional): ``(angle, (tx, ty))`` pairs; by
            default three random rotations with translations up to
            :obj:`GRAPH_TRANSLATION_SCALES` (0, 100 m, 1 km).
        seed (int, optional): Seed of the default transforms.
        poses (list, optional): Poses to move, see :func:`transform_graph`.
            (default: :obj:`None`: every attribute named like a pose)
        points (list, optional): Positions to move. (default: :obj:`None`:
            every attribute named like a position)
        vectors (list, optional): Vectors to rotate. (default: :obj:`None`)
        fixed (list, optional): Attributes named like poses or positions
            that are left as they are. (default: :obj:`()`)

    Returns:
        ``{key: error}``, ``"output"`` the key of a single tensor.
    """
    transforms = _default_transforms(seed, GRAPH_TRANSLATION_SCALES) if transforms is None else list(transforms)
    moved_graphs = [(a, t, transform_graph(data, a, t, poses, points, vectors, fixed)) for a, t in transforms]
    recentred = "origin" in data
    with torch.no_grad():
        reference = _named_outputs(model(data), outputs)
        errors = {key: [torch.zeros((), dtype=torch.float64)] for key in reference}
        for angle, translation, moved in moved_graphs:
            result = _named_outputs(model(moved), outputs)
            for key, (before, kind) in reference.items():
                if key not in result:
                    raise ValueError(f"the model's output has no {key!r} on the moved graph")
                errors[key].append(
                    _output_distance(key, before, result[key][0], kind, angle, translation, recentred).cpu()
                )
    # torch's max propagates NaN (Python's max would drop it)
    return {key: float(torch.stack(values).max()) for key, values in errors.items()}


def assert_graph_invariant(
    model: Callable[[HeteroData], Any],
    data: HeteroData,
    outputs: Optional[Union[str, Mapping[Any, OutputKind]]] = None,
    atol: float = 1e-4,
    **kwargs,
) -> float:
    r"""Asserts that every output of :func:`graph_invariance_errors` moves by
    at most ``atol``; returns the largest error. Raises
    :class:`AssertionError` naming the outputs that moved more."""
    errors = graph_invariance_errors(model, data, outputs, **kwargs)
    failed = {key: error for key, error in errors.items() if not error <= atol}
    if failed:
        listed = ", ".join(f"{key!r} by {error:.3g}" for key, error in failed.items())
        raise AssertionError(
            f"model is not SE(2) invariant: under rotation + translation its outputs moved ({listed}), "
            f"more than atol={atol:g}"
        )
    return max(errors.values(), default=0.0)


#: The decoder relation whose edges carry each copy's pose relative to its
#: agent.
AGENT_TO_COPY = ("agent", "to_lane", "lane")


@torch.no_grad()
def goal_logit_change(model, data: HeteroData, seed: int = 0) -> float:
    r"""The largest change of a GoRela model's goal logits when the
    agent-to-copy relative poses of its goal decoder (the PairPose
    embeddings of :data:`AGENT_TO_COPY`) are permuted among the copies: zero
    when a copy's pose relative to its agent never reaches its goal logit,
    for example behind an attention whose softmax sees one edge per receiver
    (each copy has exactly one agent edge). The model is any
    :class:`~pyg_gorela.models.GoRela` with a goal decoder and PairPose, with
    any graph layer; runs in eval mode."""

    def permute(module, inputs, output):
        if AGENT_TO_COPY in output:
            attr = output[AGENT_TO_COPY]
            g = torch.Generator().manual_seed(seed)
            perm = torch.randperm(attr.size(0), generator=g).to(attr.device)
            output = {**output, AGENT_TO_COPY: attr[perm]}
        return output

    pair_pose = getattr(getattr(getattr(model, "decoder", None), "goal_decoder", None), "pair_pose", None)
    if pair_pose is None:
        raise ValueError(
            "goal_logit_change needs a model with a goal decoder and PairPose (decoder.goal_decoder.pair_pose)"
        )
    was_training = model.training
    model.eval()
    try:
        agent_index = model.predicted_agents(data)
        x_dict = model.encode_scene(data)
        logits = model.decode_goals(data, x_dict, agent_index)["logits"]
        hook = pair_pose.register_forward_hook(permute)
        try:
            permuted = model.decode_goals(data, x_dict, agent_index)["logits"]
        finally:
            hook.remove()
    finally:
        model.train(was_training)
    return float((logits - permuted).abs().max())


def assert_geometry_reaches_output(model, data: HeteroData, min_change: float = 1e-6, **kwargs) -> float:
    r"""Asserts that :func:`goal_logit_change` exceeds ``min_change``;
    returns the change. Raises :class:`AssertionError` naming it otherwise."""
    change = goal_logit_change(model, data, **kwargs)
    if not change > min_change:
        raise AssertionError(
            f"the goal logits changed by {change:.3g} when the agent-to-copy "
            f"relative poses were permuted among the copies (at most "
            f"min_change={min_change:g}): the agent-map geometry does not "
            f"reach the output"
        )
    return change
