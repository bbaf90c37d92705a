r"""Testing tools for viewpoint invariance, usable on any forecaster.

Modelled on ``e3nn.util.test.assert_equivariant``: transform the input, run
the model, map the output back, and report the largest difference.
"""

import copy
import itertools
import math
from typing import Callable, Iterable, Optional, Sequence, Tuple

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from pyg_gorela.geometry import rotate_vectors, wrap_angle
from pyg_gorela.models.forecast import Forecast

# Attributes of the scene schema that are positions or poses in the scene
# frame (everything else is viewpoint invariant by construction).
POSE_KEYS = (("lane", "pose"), ("agent", "pose"), ("agent", "history_pose"))
POINT_KEYS = (("agent", "y"),)
#: Largest number of modes matched exactly (by trying every permutation).
MAX_MATCHED_MODES = 8


def transform_scene(data: HeteroData, angle: float, translation: Sequence[float] = (0.0, 0.0)) -> HeteroData:
    r"""The scene seen after the rigid motion
    :math:`p \mapsto R(\theta) p + t` of the map (city) frame.

    Scene-frame coordinates are re-centred on the moved origin, so they only
    rotate: every pose and point of the schema is rotated about the scene
    origin, yaws shift by :math:`\theta`, and ``data.origin`` (float64)
    becomes :math:`R(\theta)\,o + t`. Works on single scenes and batches.
    """
    out = copy.copy(data)
    for node_type, key in POSE_KEYS + POINT_KEYS:
        store = data[node_type]
        if key not in store:
            continue
        value = store[key]
        theta = torch.tensor(angle, dtype=value.dtype, device=value.device)
        moved = rotate_vectors(value[..., :2], theta)
        if (node_type, key) in POSE_KEYS:
            yaw = wrap_angle(value[..., 2:] + theta)
            moved = torch.cat([moved, yaw], dim=-1)
        if key == "history_pose" and "history_observed" in store:
            # Unobserved steps carry zeros, which stay zeros.
            moved = moved * store.history_observed.unsqueeze(-1)
        out[node_type][key] = moved
    if "origin" in data:
        origin = data.origin.to(torch.float64)
        theta = torch.tensor(angle, dtype=torch.float64)
        out.origin = rotate_vectors(origin, theta) + torch.as_tensor(translation, dtype=torch.float64)
    return out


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
        gen = torch.Generator().manual_seed(seed)
        transforms = []
        for scale in (0.0, 100.0, 10_000.0):
            angle = float(torch.rand(1, generator=gen)) * 2 * math.pi
            t = (torch.rand(2, generator=gen, dtype=torch.float64) - 0.5) * 2
            transforms.append((angle, (t * scale).tolist()))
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
