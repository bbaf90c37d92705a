"""Agent history inputs and the scene graph (paper Sec. IV "Agent history encoder", "Heterogeneous scene
encoder", appendix "Input features" and "Training").

Work happens in float64 in the map frame; the scene is then re-centred on a local origin (a translation,
no rotation) and only then cast to float32, so that city coordinates thousands of metres from the map
origin lose no precision.
"""

from __future__ import annotations

import copy
import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from pyg_gorela.data.spatial import nearest, radius_pairs
from pyg_gorela.data.tracks import AgentTracks
from pyg_gorela.nn.pair_pose import pair_pose_features


def history_feature_columns(num_freqs: int = 16) -> Dict[str, slice]:
    """Where each part of :func:`agent_history_features` lies along the last dimension of
    ``data['agent'].x``: ``"pair_pose"``, ``"pair_pose_step"`` (its finite difference), ``"velocity"``
    (in the agent's own frame), ``"size"`` and ``"observed"``. Modules that take a part apart read it
    through this map rather than counting columns."""
    p = 4 + 2 * num_freqs
    widths = (("pair_pose", p), ("pair_pose_step", p), ("velocity", 2), ("size", 2), ("observed", 1))
    columns, start = {}, 0
    for name, width in widths:
        columns[name] = slice(start, start + width)
        start += width
    return columns


def history_feature_dim(num_freqs: int = 16) -> int:
    """Width ``F_hist`` of ``data['agent'].x``: PairPose, its finite difference, velocity (2), box (2),
    observed flag (1)."""
    return history_feature_columns(num_freqs)["observed"].stop


def history_pair_pose_settings(data: HeteroData) -> Tuple[int, str]:
    """``(num_freqs, freq_mode)`` of the PairPose in ``data['agent'].x``, as recorded by
    :func:`build_scene_graph` in ``data.history_num_freqs`` and ``data.history_freq_mode``; works on a
    scene and on a batch of scenes.

    Raises:
        ValueError: the scene records no settings (it was not built by :func:`build_scene_graph`), or the
            scenes of a batch were built with different settings.
    """
    if "history_num_freqs" not in data or "history_freq_mode" not in data:
        raise ValueError(
            "the scene does not record the PairPose settings of data['agent'].x (data.history_num_freqs, "
            "data.history_freq_mode): build it with build_scene_graph"
        )
    num_freqs, freq_mode = data.history_num_freqs, data.history_freq_mode
    freqs = sorted({int(n) for n in num_freqs.reshape(-1).tolist()}) if torch.is_tensor(num_freqs) else [num_freqs]
    modes = sorted(set(freq_mode)) if isinstance(freq_mode, (list, tuple)) else [freq_mode]
    if len(freqs) != 1 or len(modes) != 1:
        raise ValueError(
            f"the scenes of this batch were built with different history PairPose settings "
            f"(num_freqs {freqs}, freq_mode {modes}): batch scenes built alike"
        )
    return int(freqs[0]), str(modes[0])


def agent_history_features(
    position: Tensor,
    yaw: Tensor,
    velocity: Tensor,
    observed: Tensor,
    size: Tensor,
    num_freqs: int = 16,
    freq_mode: str = "inverse",
) -> Tensor:
    r"""Viewpoint-invariant history inputs of the GoRela agent encoder (appendix "Input features").

    For each agent and past step :math:`t` (the last step is the current time 0) the row is

    .. math::
        \mathbf{e}_{t \to 0} \,\oplus\, (\mathbf{e}_{t \to 0} - \mathbf{e}_{t-1 \to 0})
        \,\oplus\, R(-\psi_t)\,\mathbf{v}_t \,\oplus\, (l, w) \,\oplus\, o_t

    with :math:`\mathbf{e}_{t \to 0}` = :func:`~pyg_gorela.nn.pair_pose_features` of the pose at
    :math:`t` against the current pose, the velocity in the agent's own frame at :math:`t`, the box size
    and the observed flag :math:`o_t`. Unobserved steps are all zeros; the finite difference is zero where
    step :math:`t-1` is unobserved (and at the first step). Nothing depends on the frame the poses are
    given in. Works in the dtype of ``position`` (use float64 for city coordinates).

    Args:
        position (torch.Tensor): ``[A, T, 2]``.
        yaw (torch.Tensor): ``[A, T]`` radians.
        velocity (torch.Tensor): ``[A, T, 2]`` in the same frame as ``position``.
        observed (torch.Tensor): ``[A, T]`` bool; the last step must be observed.
        size (torch.Tensor): ``[A, 2]`` (length, width).
        num_freqs (int, optional): PairPose frequencies. (default: :obj:`16`)
        freq_mode (str, optional): PairPose frequency mode. (default: :obj:`"inverse"`)

    Shapes:
        - **output:** ``[A, T, 2 * (4 + 2 * num_freqs) + 5]``
    """
    a, t = observed.shape
    if a and not bool(observed[:, -1].all()):
        raise ValueError("'observed': every agent must be observed at the current (last) step")
    obs = observed.to(position.dtype).unsqueeze(-1)
    # unobserved values may be NaN: replace them by the current state before any arithmetic
    pos = torch.where(observed.unsqueeze(-1), position, position[:, -1:].expand_as(position))
    yw = torch.where(observed, yaw, yaw[:, -1:].expand_as(yaw))
    vel = torch.where(observed.unsqueeze(-1), velocity, torch.zeros_like(velocity))
    pose_t = torch.cat([pos, yw.unsqueeze(-1)], dim=-1)
    pose_0 = pose_t[:, -1:].expand_as(pose_t)
    e = pair_pose_features(pose_t.reshape(-1, 3), pose_0.reshape(-1, 3), num_freqs, freq_mode)
    e = e.reshape(a, t, -1) * obs
    both = obs.clone()
    both[:, 0] = 0
    both[:, 1:] *= obs[:, :-1]
    de = torch.zeros_like(e)
    de[:, 1:] = e[:, 1:] - e[:, :-1]
    de = de * both
    cos, sin = torch.cos(yw), torch.sin(yw)
    v_local = torch.stack([cos * vel[..., 0] + sin * vel[..., 1], -sin * vel[..., 0] + cos * vel[..., 1]], -1)
    box = size.to(position.dtype).unsqueeze(1).expand(a, t, 2)
    return torch.cat([e, de, v_local * obs, box * obs, obs], dim=-1)


def _only_lanes_and_edge_index(lane_graph: HeteroData) -> bool:
    """True when a shallow copy of ``lane_graph`` holds exactly what a scene takes from it."""
    return (
        lane_graph.node_types == ["lane"]
        and len(lane_graph._global_store) == 0
        and all(list(lane_graph[et].keys()) == ["edge_index"] for et in lane_graph.edge_types)
    )


def global_goal_node(batch: HeteroData) -> Tensor:
    """``goal_node`` of a batch as indices into the batch's lane nodes (``-1`` stays ``-1``).

    ``data['agent'].goal_node`` indexes the lane nodes of its own scene and is not shifted by batching
    (a shift would corrupt the ``-1`` entries)."""
    goal = batch["agent"].goal_node
    if not hasattr(batch["lane"], "ptr"):
        return goal
    offset = batch["lane"].ptr[batch["agent"].batch]
    return torch.where(goal >= 0, goal + offset, goal)


def build_scene_graph(
    lane_graph: HeteroData,
    tracks: AgentTracks,
    origin: Optional[Sequence[float]] = None,
    agent_radius: float = 100.0,
    num_freqs: int = 16,
    freq_mode: str = "inverse",
    supervise_radius: float = 10.0,
    scenario_id: str = "",
    validate: bool = True,
) -> HeteroData:
    r"""Builds the heterogeneous scene graph of `"GoRela" <https://arxiv.org/abs/2211.02545>`_: the lane
    graph plus ``agent`` nodes with their history inputs, agent-agent edges and agent <-> lane edges.

    Agents not observed at t = 0 (the last history step; this includes agents with no observed step) are
    dropped and counted in ``data.num_dropped_agents``. Every remaining agent is linked to its nearest
    lane node at t = 0, however far it is (``data['agent'].lane_distance`` says how far).
    Positions go to the *scene frame*: the map frame translated by ``-origin``, computed in float64 and
    cast to float32 afterwards. ``lane_graph`` is not modified, so one lane graph serves every scene of
    its map.

    Args:
        lane_graph (HeteroData): Output of :func:`~pyg_gorela.data.build_lane_graph` (map frame).
        tracks (AgentTracks): Agents in the same map frame.
        origin (sequence of float, optional): Map-frame origin of the scene frame. (default: mean current
            position of the predicted agents, of all agents if none is predicted)
        agent_radius (float, optional): Agent-agent edges join pairs closer than this (m). (default: ``100``)
        num_freqs (int, optional): PairPose frequencies of the history inputs. (default: ``16``)
        freq_mode (str, optional): PairPose frequency mode. (default: ``"inverse"``)
        supervise_radius (float, optional): ``supervise`` is False for agents whose valid future leaves
            this distance (m) of every lane node. (default: ``10``)
        scenario_id (str, optional): Stored as ``data.scenario_id``. (default: ``""``)
        validate (bool, optional): Call :meth:`AgentTracks.validate` first. (default: :obj:`True`)

    Returns:
        :class:`~torch_geometric.data.HeteroData`; see ``docs/data.md`` for every attribute.
    """
    if not isinstance(lane_graph, HeteroData) or "lane" not in lane_graph.node_types:
        raise TypeError("'lane_graph' must be a HeteroData with a 'lane' node type (see build_lane_graph)")
    if not isinstance(tracks, AgentTracks):
        raise TypeError(f"'tracks' must be an AgentTracks, got {type(tracks).__name__}")
    lane_pose64 = lane_graph["lane"].pose
    if lane_pose64.numel() == 0:
        raise ValueError("'lane_graph' has no lane nodes: a scene needs at least one lane")
    if lane_pose64.dtype != torch.float64:
        raise TypeError(
            "'lane_graph': lane.pose must be float64 in the map frame (pass a graph from "
            "build_lane_graph, not a scene graph)"
        )
    for name, val in (("agent_radius", agent_radius), ("supervise_radius", supervise_radius)):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"'{name}' must be finite and > 0, got {val}")
    if validate:
        tracks.validate()
    elif tracks.num_agents == 0:
        raise ValueError("'tracks' has no agents: a scene needs at least one agent")

    current = tracks.history_observed[:, -1]
    num_dropped = int((~current).sum())
    if not current.any():
        raise ValueError(
            f"'tracks': none of the {tracks.num_agents} agents is observed at t = 0 (the last "
            "history step); a scene needs at least one"
        )
    if num_dropped:
        tracks = tracks.select(current)

    cur_pos = tracks.history_position[:, -1]  # [A, 2] float64 map frame
    if origin is None:
        sel = tracks.predict if tracks.predict.any() else np.ones(tracks.num_agents, dtype=bool)
        origin_np = cur_pos[sel].mean(0)
    else:
        origin_np = np.asarray(origin, dtype=np.float64).reshape(-1)
        if origin_np.shape != (2,) or not np.isfinite(origin_np).all():
            raise ValueError(f"'origin' must be two finite numbers (x, y), got {origin!r}")
    shift = np.array([origin_np[0], origin_np[1], 0.0])

    if _only_lanes_and_edge_index(lane_graph):
        data = copy.copy(lane_graph)  # the same stores, several times faster than re-assigning them
    else:
        data = HeteroData()
        for key, value in lane_graph["lane"].items():
            data["lane"][key] = value
        for et in lane_graph.edge_types:
            data[et].edge_index = lane_graph[et].edge_index
    lane_np = lane_pose64.numpy()
    data["lane"].pose = torch.from_numpy(lane_np - shift).float()

    # agents --------------------------------------------------------------------------------------
    hist = agent_history_features(
        torch.from_numpy(tracks.history_position),
        torch.from_numpy(tracks.history_yaw),
        torch.from_numpy(tracks.history_velocity),
        torch.from_numpy(tracks.history_observed),
        torch.from_numpy(tracks.size),
        num_freqs,
        freq_mode,
    )
    obs = tracks.history_observed
    hp = np.concatenate([tracks.history_position - origin_np, tracks.history_yaw[..., None]], axis=-1)
    hp[..., 2] = (hp[..., 2] + np.pi) % (2 * np.pi) - np.pi
    hp = np.where(obs[..., None], hp, 0.0)
    agent = data["agent"]
    agent.num_nodes = tracks.num_agents
    agent.x = hist.float()
    agent.velocity = hist[:, -1, history_feature_columns(num_freqs)["velocity"]].float()
    agent.pose = torch.from_numpy(hp[:, -1]).float()
    agent.history_pose = torch.from_numpy(hp).float()
    agent.history_observed = torch.from_numpy(obs.copy())
    agent.type = torch.from_numpy(tracks.object_type.copy())
    agent.size = torch.from_numpy(tracks.size).float()
    agent.predict = torch.from_numpy(tracks.predict.copy())
    if tracks.focal is not None:
        agent.focal = torch.from_numpy(tracks.focal.copy())

    # agent-agent (< agent_radius, no self loops), agent <-> nearest lane node at t = 0
    qi, pj, _ = radius_pairs(cur_pos, cur_pos, agent_radius)
    keep = qi != pj
    data["agent", "to_agent", "agent"].edge_index = torch.from_numpy(np.stack([pj[keep], qi[keep]]))
    lane_xy = lane_np[:, :2]
    # the nearest lane node of each current position and of each goal in one query (results are per
    # query point, so batching them changes nothing)
    goal_pts = np.zeros((0, 2))
    if tracks.future_position is not None:
        goal_pts = tracks.future_position[tracks.future_valid[:, -1], -1]
    near_all, near_d_all = nearest(np.concatenate([cur_pos, goal_pts]), lane_xy)
    near, near_d = near_all[: tracks.num_agents], near_d_all[: tracks.num_agents]
    ar = np.arange(tracks.num_agents)
    data["agent", "to_lane", "lane"].edge_index = torch.from_numpy(np.stack([ar, near]))
    data["lane", "to_agent", "agent"].edge_index = torch.from_numpy(np.stack([near, ar]))
    agent.lane_distance = torch.from_numpy(near_d).float()

    # targets -------------------------------------------------------------------------------------
    if tracks.future_position is not None:
        fut, valid = tracks.future_position, tracks.future_valid
        y = np.where(valid[..., None], fut - origin_np, 0.0)
        agent.y = torch.from_numpy(y).float()
        agent.y_valid = torch.from_numpy(valid.copy())
        goal_node = np.full(tracks.num_agents, -1, dtype=np.int64)
        goal_offset = np.zeros((tracks.num_agents, 2))
        has_goal = valid[:, -1]
        if has_goal.any():
            g = fut[has_goal, -1]
            gn = near_all[tracks.num_agents :]
            goal_node[has_goal] = gn
            d = g - lane_xy[gn]
            c, s = np.cos(lane_np[gn, 2]), np.sin(lane_np[gn, 2])
            goal_offset[has_goal] = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)
        agent.goal_node = torch.from_numpy(goal_node)
        agent.goal_offset = torch.from_numpy(goal_offset).float()
        # supervise: predicted, some valid future, and every valid future step near the lane graph
        supervise = tracks.predict & valid.any(1)
        cand = np.flatnonzero(supervise)
        if len(cand):
            pts = fut[cand][valid[cand]]
            owner = np.repeat(cand, valid[cand].sum(1))
            # a point is near when some lane node is closer than supervise_radius (what nearest() with
            # exact=False reports as a finite distance): the pairs themselves suffice, no sorting needed
            qi, _, _ = radius_pairs(pts, lane_xy, supervise_radius)
            near_pt = np.zeros(len(pts), dtype=bool)
            near_pt[qi] = True
            far = np.zeros(tracks.num_agents, dtype=bool)
            far[owner[~near_pt]] = True
            supervise &= ~far
        agent.supervise = torch.from_numpy(supervise)
    data.origin = torch.from_numpy(origin_np.reshape(1, 2).copy())
    data.scenario_id = str(scenario_id)
    data.track_ids = list(tracks.track_ids)
    data.num_dropped_agents = num_dropped
    data.history_num_freqs = int(num_freqs)
    data.history_freq_mode = str(freq_mode)
    return data
