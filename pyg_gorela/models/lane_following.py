r"""Constant velocity along the lane: the physics baseline of highway forecasting."""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from pyg_gorela.geometry import wrap_angle
from pyg_gorela.models.constant_velocity import finite_difference_velocity
from pyg_gorela.models.forecast import Forecast

__all__ = ['ConstantVelocityAlongLane']

#: Below this speed (m/s) the direction of motion is noise: the lane is matched on the agent's yaw instead.
_HEADING_SPEED = 0.5
#: Agents per block of the agent x lane-node distance matrix (bounds its memory on large batches).
_BLOCK = 128


class ConstantVelocityAlongLane(torch.nn.Module):
    r"""Keeps each predicted agent's current speed and moves it along the centreline of the lane it is on
    (one mode, probability 1); where no lane is near, plain constant velocity
    (:class:`~pyg_gorela.models.ConstantVelocity`).

    The speed :math:`v = \|c_{t_1} - c_{t_0}\| / ((t_1 - t_0)\,\Delta t_h)` is that of
    :class:`~pyg_gorela.models.ConstantVelocity` (the last two observed history poses), so the two
    baselines differ only in their path. The path is read from the scene's lane nodes
    (``data['lane'].pose``: a point on the centreline and the centreline's heading there, see
    :func:`~pyg_gorela.data.build_lane_graph`):

    1. **The lane the agent is on**: the lane node (crosswalk nodes excluded) whose segment (its pose
       :math:`\pm` half its ``length`` along its heading) is nearest to the agent's current position, among
       the nodes whose heading is within ``max_heading_difference`` of the agent's direction of motion
       (its yaw below 0.5 m/s) and no farther than ``max_lane_distance``; the lowest node index on ties.
    2. **The centreline** between consecutive lane nodes :math:`a \to b` is the circular arc from the
       point of :math:`a` to the point of :math:`b` that turns by :math:`\Delta = \mathrm{wrap}(\psi_b -
       \psi_a)`; its length is :math:`|p_b - p_a|\, (\Delta/2) / \sin(\Delta/2)` (a straight segment for
       :math:`\Delta = 0`). It is exact where the centreline is a straight line or a circular arc.
    3. **Which way at a lane's end**: the successor node (``('lane', 'successor_1', 'lane')``) whose
       heading differs least from the current node's, ties to the lower lane id (``data['lane'].map_id``)
       and then the lower node index; inside a lane the next node is the only successor. Going back (an
       agent behind the point of its node) uses the predecessor by the same rule. Beyond the last node of a
       path with no successor, the path goes straight on along that node's heading.
    4. **The forecast**: the agent's position projected on that path, then :math:`v\, n\, \Delta t_f`
       further along it at future step :math:`n`. With ``keep_offset=True`` the agent keeps its signed
       lateral offset :math:`d` from the centreline instead of starting on it, and moves at :math:`v` along
       its own offset path (a parallel curve: on an arc of curvature :math:`\kappa` it covers
       :math:`(1 - \kappa d)` metres per metre of centreline).

    The forecast is invariant to rotations and translations of the scene (every step uses relative
    positions and heading differences only).

    Args:
        num_future_steps (int, optional): :math:`T_f`. (default: :obj:`60`)
        future_dt (float, optional): :math:`\Delta t_f` in seconds. (default: :obj:`0.1`)
        history_dt (float, optional): :math:`\Delta t_h` in seconds. (default: :obj:`0.1`)
        max_lane_distance (float, optional): An agent farther than this (m) from every lane node's segment
            of a compatible heading moves at plain constant velocity. (default: :obj:`2.5`, a little more
            than half a lane's width)
        max_heading_difference (float, optional): Largest angle (radians) between the agent's direction and
            a lane node's heading for the agent to be on that lane. (default: :obj:`pi / 4`)
        keep_offset (bool, optional): Keep the lateral offset from the centreline instead of moving on it.
            (default: :obj:`False`)

    Shapes:
        - **input:** a scene or a batch with ``data['agent'].history_pose [A, T_h, 3]``,
          ``history_observed [A, T_h]``, ``pose [A, 3]``, ``predict [A]``; ``data['lane'].pose [N, 3]``,
          ``length [N]`` (``is_crosswalk [N]``, ``map_id [N]`` when present) and the ``successor_1``
          edges; ``batch`` vectors for a batch.
        - **output:** :class:`~pyg_gorela.models.Forecast` with trajectories ``[P, 1, T_f, 2]`` (scene
          frame) of the ``P`` predicted agents.
    """

    def __init__(
        self,
        num_future_steps: int = 60,
        future_dt: float = 0.1,
        history_dt: float = 0.1,
        max_lane_distance: float = 2.5,
        max_heading_difference: float = math.pi / 4,
        keep_offset: bool = False,
    ) -> None:
        super().__init__()
        if isinstance(num_future_steps, bool) or int(num_future_steps) != num_future_steps or num_future_steps < 1:
            raise ValueError(f"'num_future_steps' must be an integer >= 1 (got {num_future_steps})")
        for name, value in (("future_dt", future_dt), ("history_dt", history_dt)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"'{name}' must be a finite number > 0 (got {value})")
        if not (math.isfinite(max_lane_distance) and max_lane_distance > 0):
            raise ValueError(f"'max_lane_distance' must be a finite number > 0 (got {max_lane_distance})")
        if not 0 < max_heading_difference < math.pi / 2:
            raise ValueError(f"'max_heading_difference' must lie in (0, pi/2) radians (got {max_heading_difference})")
        self.num_future_steps = int(num_future_steps)
        self.future_dt = float(future_dt)
        self.history_dt = float(history_dt)
        self.max_lane_distance = float(max_lane_distance)
        self.max_heading_difference = float(max_heading_difference)
        self.keep_offset = bool(keep_offset)

    def forward(self, data: HeteroData) -> Forecast:
        agent = data['agent']
        for key in ('history_pose', 'history_observed', 'pose', 'predict'):
            if key not in agent:
                raise ValueError(f"data['agent'] has no '{key}' (needed by {self.__class__.__name__})")
        if 'lane' not in data.node_types or 'pose' not in data['lane'] or 'length' not in data['lane']:
            raise ValueError(
                f"data['lane'] has no 'pose' and 'length' (needed by {self.__class__.__name__}): pass a scene "
                f"of build_scene_graph"
            )
        agent_index = agent.predict.nonzero().view(-1)
        hist = agent.history_pose[agent_index]
        observed = agent.history_observed[agent_index].bool()
        if hist.dim() != 3 or hist.size(-1) != 3 or observed.shape != hist.shape[:2]:
            raise ValueError(
                f"'history_pose' must be [A, T_h, 3] and 'history_observed' [A, T_h] (got "
                f"{list(agent.history_pose.shape)}, {list(agent.history_observed.shape)})"
            )
        out_dtype = hist.dtype
        pose = agent.pose[agent_index].double()
        vel = finite_difference_velocity(hist.double(), observed, self.history_dt)
        speed = vel.norm(dim=-1)
        direction = torch.where(speed >= _HEADING_SPEED, torch.atan2(vel[:, 1], vel[:, 0]), pose[:, 2])
        t = torch.arange(1, self.num_future_steps + 1, dtype=torch.float64, device=hist.device) * self.future_dt
        traj = pose[:, None, :2] + vel[:, None] * t[None, :, None]  # plain constant velocity

        lane = data['lane']
        lane_pose = lane.pose.double()
        agent_batch = agent.batch[agent_index] if 'batch' in agent else None
        node = self._lane_node(pose[:, :2], direction, agent_batch, data)
        on = (node >= 0).nonzero().view(-1)
        if on.numel():
            nxt, prev = _successor_choice(data, lane_pose)
            traj[on] = self._along_lane(pose[on, :2], speed[on], node[on], nxt, prev, lane_pose, t)
        batch = agent.batch[agent_index] if 'batch' in agent else None
        return Forecast(
            trajectories=traj.to(out_dtype)[:, None],
            probabilities=torch.ones(agent_index.numel(), 1, dtype=out_dtype, device=hist.device),
            agent_index=agent_index,
            batch=batch,
        )

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(num_future_steps={self.num_future_steps}, future_dt={self.future_dt}, "
            f"max_lane_distance={self.max_lane_distance}, keep_offset={self.keep_offset})"
        )

    def _lane_node(self, xy: Tensor, direction: Tensor, agent_batch: Optional[Tensor], data: HeteroData) -> Tensor:
        """``[P]`` index of the lane node each agent is on, ``-1`` where none is near (step 1)."""
        lane = data['lane']
        pose = lane.pose.double()
        half = 0.5 * lane.length.double()
        usable = ~lane.is_crosswalk.bool() if 'is_crosswalk' in lane else torch.ones_like(half, dtype=torch.bool)
        lane_batch = lane.batch if 'batch' in lane else None
        cos, sin = pose[:, 2].cos(), pose[:, 2].sin()
        out = torch.full((xy.size(0),), -1, dtype=torch.long, device=xy.device)
        for start in range(0, xy.size(0), _BLOCK):
            sl = slice(start, start + _BLOCK)
            d = xy[sl, None] - pose[None, :, :2]  # [p, N, 2]
            along = d[..., 0] * cos + d[..., 1] * sin
            across = -d[..., 0] * sin + d[..., 1] * cos
            dist = torch.hypot((along.abs() - half).clamp_min(0.0), across)
            ok = usable[None] & (
                wrap_angle(direction[sl, None] - pose[None, :, 2]).abs() <= self.max_heading_difference
            )
            if agent_batch is not None and lane_batch is not None:
                ok &= agent_batch[sl, None] == lane_batch[None]
            dist = torch.where(ok, dist, torch.full_like(dist, math.inf))
            if dist.size(1) == 0:
                continue
            best, idx = dist.min(dim=1)  # the first (lowest) index among equal distances
            out[sl] = torch.where(best <= self.max_lane_distance, idx, torch.full_like(idx, -1))
        return out

    def _along_lane(
        self, xy: Tensor, speed: Tensor, node: Tensor, nxt: Tensor, prev: Tensor, lane_pose: Tensor, t: Tensor
    ) -> Tensor:
        """``[p, T_f, 2]`` positions of agents on lane nodes ``node`` moving at ``speed`` (steps 2-4)."""
        pts, yaw = lane_pose[:, :2], lane_pose[:, 2]
        # the chain starts one node back when the agent is behind its node's point and a predecessor exists
        rel = xy - pts[node]
        behind = (rel[:, 0] * yaw[node].cos() + rel[:, 1] * yaw[node].sin() < 0) & (prev[node] >= 0)
        first = torch.where(behind, prev[node], node)
        second = torch.where(behind, node, nxt[node])
        # where the agent starts: its arc length s0 and signed offset d on the chain's first piece
        start_pt, start_dir, curv, length = _piece(pts, yaw, first, second)
        s0, offset = _project(xy, start_pt, start_dir, curv)
        if not self.keep_offset:
            offset = torch.zeros_like(offset)
        # the pieces needed to cover each agent's travel; a piece whose node has no successor is a ray
        travel = speed[:, None] * t[None]  # [p, T_f] metres along the agent's own path
        pieces = [(start_pt, start_dir, curv, length)]
        covered = _path_length(length - s0, curv, offset)
        cur = second
        for _ in range(nxt.numel() + 1):
            more = (cur >= 0) & (covered < travel[:, -1])
            if not bool(more.any()):
                break
            node_now = cur.clamp_min(0)
            ahead = torch.where(more, nxt[node_now], torch.full_like(cur, -1))
            p0, direction, kappa, piece_len = _piece(pts, yaw, node_now, ahead)
            # agents that need no more pieces get zero-length ones, never reached
            piece_len = torch.where(more, piece_len, torch.zeros_like(piece_len))
            pieces.append((p0, direction, kappa, piece_len))
            covered = covered + _path_length(piece_len, kappa, offset)
            cur = ahead
        start_pt, start_dir, curv, length = (torch.stack(x, dim=1) for x in zip(*pieces))  # [p, M(, 2)]
        own = _path_length(length, curv, offset[:, None])  # piece lengths on the agent's own path
        own[:, -1] = math.inf  # the last piece runs on (needed only when the pieces ran out)
        begin = torch.cat([torch.zeros_like(own[:, :1]), torch.cumsum(own[:, :-1], dim=1)], dim=1)
        target = _path_length(s0, curv[:, 0], offset)[:, None] + travel  # [p, T_f] from piece 0's start
        k = (torch.searchsorted(begin.contiguous(), target.contiguous(), right=True) - 1).clamp_min(0)
        kappa = curv.gather(1, k)
        # back from the agent's own path to arc length along the piece's centreline
        s = (target - begin.gather(1, k)) / _offset_factor(kappa, offset[:, None])
        p0 = torch.stack([start_pt[..., 0].gather(1, k), start_pt[..., 1].gather(1, k)], dim=-1)
        return _point_on_arc(p0, start_dir.gather(1, k), kappa, s, offset[:, None])


def _piece(pts: Tensor, yaw: Tensor, a: Tensor, b: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """The path piece from node ``a`` to node ``b``: ``(start point [p, 2], start direction [p], curvature
    [p], centreline length [p])``; for ``b < 0`` (no successor) a ray along ``a``'s heading, of infinite
    length."""
    has = b >= 0
    bb = b.clamp_min(0)
    turn = torch.where(has, wrap_angle(yaw[bb] - yaw[a]), torch.zeros_like(yaw[a]))
    chord = pts[bb] - pts[a]
    # the arc's length: the chord over sin(turn / 2) / (turn / 2)
    length = torch.where(has, chord.norm(dim=-1) / torch.sinc(turn / (2 * math.pi)), torch.full_like(turn, math.inf))
    direction = torch.where(has, torch.atan2(chord[:, 1], chord[:, 0]) - 0.5 * turn, yaw[a])
    curv = torch.where(has & (length > 0), turn / length.clamp_min(1e-12), torch.zeros_like(turn))
    return pts[a], direction, curv, length


def _project(xy: Tensor, p0: Tensor, direction: Tensor, curv: Tensor) -> Tuple[Tensor, Tensor]:
    """Arc length (from ``p0``, negative behind it) and signed left offset of points on the circle (a line for
    zero curvature) that starts at ``p0`` in ``direction`` with curvature ``curv``."""
    d = xy - p0
    c, s = direction.cos(), direction.sin()
    x, y = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    straight = curv.abs() < 1e-12
    k = torch.where(straight, torch.ones_like(curv), curv)
    arc = torch.where(straight, x, torch.atan2(k * x, 1.0 - k * y) / k)
    radial = torch.hypot(k * x, 1.0 - k * y)  # |centre -> point| / radius
    offset = torch.where(straight, y, (1.0 - radial) / k)
    return arc, offset


def _offset_factor(curv: Tensor, offset: Tensor) -> Tensor:
    """Metres of path at lateral ``offset`` per metre of centreline of curvature ``curv`` (kept above 0.1 where
    an offset reaches past the centre of a tight kink of the lane graph)."""
    return (1.0 - curv * offset).clamp_min(0.1)


def _path_length(s: Tensor, curv: Tensor, offset: Tensor) -> Tensor:
    """Length of the path at lateral ``offset`` alongside ``s`` metres of centreline of curvature ``curv``."""
    return s * _offset_factor(curv, offset)


def _point_on_arc(p0: Tensor, direction: Tensor, curv: Tensor, s: Tensor, offset: Tensor) -> Tensor:
    """Points ``s`` metres of centreline along the arc from ``p0`` (``[p, T, 2]``), then ``offset`` to its left."""
    half = 0.5 * curv * s
    chord = s * torch.sinc(half / math.pi)  # 2 sin(kappa s / 2) / kappa, exact as kappa -> 0
    heading = direction + half
    tangent = direction + curv * s
    x = p0[..., 0] + chord * heading.cos() - offset * tangent.sin()
    y = p0[..., 1] + chord * heading.sin() + offset * tangent.cos()
    return torch.stack([x, y], dim=-1)


def _successor_choice(data: HeteroData, lane_pose: Tensor) -> Tuple[Tensor, Tensor]:
    """``(next [N], prev [N])``: each lane node's chosen successor and predecessor node, ``-1`` for none
    (step 3 of :class:`ConstantVelocityAlongLane`)."""
    n = lane_pose.size(0)
    et = ('lane', 'successor_1', 'lane')
    if et in data.edge_types:
        edge = data[et].edge_index
    else:
        edge = torch.zeros(2, 0, dtype=torch.long, device=lane_pose.device)
    lane_id = data['lane'].map_id if 'map_id' in data['lane'] else torch.zeros(n, dtype=torch.long)
    lane_id = lane_id.to(lane_pose.device)
    yaw = lane_pose[:, 2]
    turn = wrap_angle(yaw[edge[1]] - yaw[edge[0]]).abs()

    def choose(owner: Tensor, other: Tensor) -> Tensor:
        best = torch.full((n,), -1, dtype=torch.long, device=lane_pose.device)
        if owner.numel() == 0:
            return best
        # sort by owner, then turn, then lane id, then node index: stable sorts from the last key to the first
        order = torch.argsort(other, stable=True)
        for key in (lane_id[other], turn):
            order = order[torch.argsort(key[order], stable=True)]
        order = order[torch.argsort(owner[order], stable=True)]
        owner_sorted = owner[order]
        first = torch.ones_like(owner_sorted, dtype=torch.bool)
        first[1:] = owner_sorted[1:] != owner_sorted[:-1]
        best[owner_sorted[first]] = other[order][first]
        return best

    return choose(edge[0], edge[1]), choose(edge[1], edge[0])
