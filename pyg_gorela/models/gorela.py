"""GoRela (Sec. IV): the reference model assembled from pyg_gorela.nn."""

import hashlib
from dataclasses import asdict, dataclass, replace
from typing import Dict, Literal, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import Linear, Module
from torch_geometric.data import HeteroData
from torch_geometric.nn import MLP

from pyg_gorela.data.lane_graph import LANE_FEATURE_DIM, LANE_RELATIONS
from pyg_gorela.data.scene_graph import (
    global_goal_node,
    history_feature_columns,
    history_feature_dim,
    history_pair_pose_settings,
)
from pyg_gorela.geometry import to_global, to_local
from pyg_gorela.losses import GoRelaLoss, goal_candidate_index, goal_softmax, trajectory_loss
from pyg_gorela.models.baselines import GRAPH_LAYERS
from pyg_gorela.models.decoder_graph import DecoderGraph, build_decoder_graph
from pyg_gorela.models.decoder_region import current_speed, decoder_copy_mask
from pyg_gorela.models.forecast import Forecast
from pyg_gorela.models.goal_sampler import greedy_goal_sample, topk_goal_sample
from pyg_gorela.models.graph_stack import GraphStack
from pyg_gorela.models.history_encoder import AgentHistoryEncoder
from pyg_gorela.models.map_cache import MapCache
from pyg_gorela.nn import HeteroPairPose

LANE_EDGE_TYPES = [("lane", r, "lane") for r in LANE_RELATIONS]
AGENT_EDGE_TYPES = [("agent", "to_agent", "agent"), ("agent", "to_lane", "lane"), ("lane", "to_agent", "agent")]
SCENE_EDGE_TYPES = LANE_EDGE_TYPES + AGENT_EDGE_TYPES
DECODER_EDGE_TYPES = LANE_EDGE_TYPES + AGENT_EDGE_TYPES[1:]
# Global-frame inputs of the non-invariant M4 ablation (positions in units of
# GLOBAL_SCALE metres).
GLOBAL_SCALE = 100.0
GLOBAL_POSE_DIM = 4  # x, y, cos(yaw), sin(yaw)
GLOBAL_HISTORY_DIM = GLOBAL_POSE_DIM + 2 + 2 + 1  # + step, box, observed
GOAL_SCALE = 10.0  # goal coordinates enter the completion MLP in 10 m units

VARIANTS = {
    "gorela": {},
    "gatv2": {"layer": "gatv2"},
    "heat": {"layer": "heat"},
    "m1": {"scene_encoder": False},
    "m2": {"decoder": "mlp"},
    "m3": {"sampler": "topk"},
    "m4": {"relative": False},
}


@dataclass
class GoRelaConfig:
    r"""Hyper-parameters of :class:`GoRela` and its ablations.

    Args:
        hidden_channels (int): Width of every embedding. (default: 128)
        num_freqs (int): PairPose frequencies. (default: 16)
        freq_mode (str): PairPose frequencies, ``"inverse"`` or ``"paper"``.
        num_lane_layers (int): HMP layers of the lane-graph encoder.
        num_scene_layers (int): HMP layers of the scene encoder.
        num_decoder_layers (int): HMP layers of the goal decoder.
        num_history_blocks (int): Residual CNN blocks of the history encoder.
        num_future_steps (int): :math:`T_f`. (default: 60, AV2 at 10 Hz)
        num_modes (int): :math:`K`. (default: 6)
        layer (str): The graph layer of the scene encoder and the goal
            decoder: ``"hmp"`` (GoRela), ``"gatv2"``
            (:class:`~pyg_gorela.models.baselines.GATv2Stack`), ``"heat"``
            (:class:`~pyg_gorela.models.baselines.HEATStack`) or a name
            given to :func:`~pyg_gorela.models.register_graph_layer`. The
            lane-graph encoder is HMP whatever the layer, as in the paper's
            graph-layer ablation. (default: ``"hmp"``)
        scene_encoder (bool): ``False`` is ablation M1.
        decoder (str): ``"goal"`` or ``"mlp"`` (ablation M2).
        sampler (str): ``"greedy"`` or ``"topk"`` (ablation M3).
        relative (bool): ``False`` is ablation M4: geometry as node features
            in the scene frame and no edge attributes (not invariant).
        remove_radius (float): Greedy sampler :math:`\gamma`. (default: 2 m)
        downweight_radius (float): Greedy sampler :math:`\nu`. (default: 4 m)
        downweight_factor (float): Greedy sampler :math:`\tau`. (default: 10)
        decoder_radius (float, optional): Restrict each agent's map copy in
            the decoder to lane nodes within this many metres of it
            (:obj:`None`: the paper's full copies).
        decoder_reach (float, optional): Restrict each agent's map copy to
            the lane nodes it can reach within this many seconds (set it to
            the horizon): travel distance along the lane graph (downstream
            and lane changes, from the nodes within ``decoder_reach_margin``)
            of at most :math:`v T + a T^2 / 2 + \text{margin}` with
            :math:`v` the agent's current speed and :math:`a` =
            ``decoder_reach_accel``. Combines with ``decoder_radius`` (both
            apply); the mask is
            :func:`~pyg_gorela.models.decoder_region.decoder_copy_mask`.
            (:obj:`None`: the paper's full copies)
        decoder_reach_accel (float): :math:`a` in m/s². (default: 3)
        decoder_reach_margin (float): Metres around the agent always kept and
            where its travel starts. (default: 10)
        goal_interpolation (bool): The completion MLP predicts the residual
            from the straight line to the goal, ``(t / T_f) * goal``, instead
            of absolute waypoints, so that the trajectory starts out ending at
            its goal. (default: :obj:`True`)
    """

    hidden_channels: int = 128
    num_freqs: int = 16
    freq_mode: str = "inverse"
    num_lane_layers: int = 3
    num_scene_layers: int = 3
    num_decoder_layers: int = 3
    num_history_blocks: int = 2
    num_future_steps: int = 60
    num_modes: int = 6
    layer: str = "hmp"
    scene_encoder: bool = True
    decoder: Literal["goal", "mlp"] = "goal"
    sampler: Literal["greedy", "topk"] = "greedy"
    relative: bool = True
    remove_radius: float = 2.0
    downweight_radius: float = 4.0
    downweight_factor: float = 10.0
    decoder_radius: Optional[float] = None
    decoder_reach: Optional[float] = None
    decoder_reach_accel: float = 3.0
    decoder_reach_margin: float = 10.0
    goal_interpolation: bool = True

    def __post_init__(self):
        for name in ("hidden_channels", "num_freqs", "num_future_steps", "num_modes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name, allowed in (
            ("layer", ("hmp", *GRAPH_LAYERS)),
            ("decoder", ("goal", "mlp")),
            ("sampler", ("greedy", "topk")),
            ("freq_mode", ("inverse", "paper")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("decoder_radius", "decoder_reach"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0 or None, got {value!r}")
        for name in ("decoder_reach_accel", "decoder_reach_margin"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.layer == "heat" and not self.relative:
            raise ValueError("layer='heat' needs edge attributes, which the M4 ablation (relative=False) removes")


def _stack_terms(cache: Optional[MapCache], stack: str):
    """The cached per-layer edge terms of one stack, or None."""
    return None if cache is None else cache.edge_terms.get(stack)


def _without(edge_index_dict, terms):
    """The relations whose edge embeddings are not in the cached terms."""
    if not terms:
        return edge_index_dict
    return {e: v for e, v in edge_index_dict.items() if e not in terms[0]}


def _global_pose_features(pose: Tensor) -> Tensor:
    return torch.cat([pose[..., :2] / GLOBAL_SCALE, torch.cos(pose[..., 2:]), torch.sin(pose[..., 2:])], dim=-1)


class GoRela(Module):
    r"""GoRela from `"GoRela: Go Relative for Viewpoint-Invariant Motion
    Forecasting" <https://arxiv.org/abs/2211.02545>`_ (Sec. IV), and, through
    :class:`GoRelaConfig`, the paper's graph-layer swap (HEAT, GATv2) and
    ablations M1-M4 on the same code path.

    Pipeline: agent history encoder (residual 1D CNN + GRU over the
    viewpoint-invariant history inputs) and lane-graph encoder (HMP stack over
    the map relations, cacheable with :meth:`encode_map`); heterogeneous scene
    encoder (HMP stack over agents and lanes, computed once per scene); goal
    decoder (HMP stack over one component per predicted agent holding the
    agent and a copy of the map, see
    :func:`~pyg_gorela.models.decoder_graph.build_decoder_graph`) predicting a
    goal logit and an offset (in the node's frame) per map node; greedy goal
    sampler; trajectory completion MLP in the agent's frame conditioned on
    each goal. All edge geometry is PairPose, so predictions do not depend on
    the frame the scene is given in.

    Args:
        config (GoRelaConfig, optional): Hyper-parameters; keyword arguments
            override its fields. (default: :obj:`GoRelaConfig()`)

    Input: a scene :class:`~torch_geometric.data.HeteroData` (or a batch of
    them) of :func:`~pyg_gorela.data.build_scene_graph`. Output:
    :class:`~pyg_gorela.models.Forecast` of the ``predict`` agents.
    """

    def __init__(self, config: Optional[GoRelaConfig] = None, **kwargs):
        super().__init__()
        config = replace(config or GoRelaConfig(), **kwargs)
        self.config = config
        c, rel = config.hidden_channels, config.relative
        edge_dim = c if rel else None

        def pair_pose(edge_types):
            if not rel:
                return None
            return HeteroPairPose(c, edge_types, config.num_freqs, freq_mode=config.freq_mode)

        lane_dim = LANE_FEATURE_DIM + (0 if rel else GLOBAL_POSE_DIM)
        hist_dim = history_feature_dim(config.num_freqs) if rel else GLOBAL_HISTORY_DIM
        self.lane_input = Linear(lane_dim, c)
        self.lane_pair_pose = pair_pose(LANE_EDGE_TYPES)
        # HMP in every graph-layer variant: the paper swaps the layer of the
        # scene encoder and the goal decoder only.
        self.lane_encoder = GraphStack("hmp", c, LANE_EDGE_TYPES, config.num_lane_layers, edge_dim, node_types=["lane"])
        self.history_encoder = AgentHistoryEncoder(hist_dim, c, config.num_history_blocks)
        self.scene_pair_pose, self.scene_encoder = None, None
        if config.scene_encoder:  # M1 has none (and no unused parameters)
            self.scene_pair_pose = pair_pose(SCENE_EDGE_TYPES)
            self.scene_encoder = GraphStack(config.layer, c, SCENE_EDGE_TYPES, config.num_scene_layers, edge_dim)
        steps = 2 * config.num_future_steps
        if config.decoder == "goal":
            self.decoder_pair_pose = pair_pose(DECODER_EDGE_TYPES)
            self.decoder = GraphStack(config.layer, c, DECODER_EDGE_TYPES, config.num_decoder_layers, edge_dim)
            self.goal_head = MLP([c, c, 3], norm=None)
            self.completion = MLP([c + 2, c, c, steps], norm=None)
        else:
            self.mlp_decoder = MLP([c, c, c, config.num_modes * (steps + 1)], norm=None)
        self.criterion = GoRelaLoss()

    @classmethod
    def variant(cls, name: str, **kwargs) -> "GoRela":
        r"""The paper's models by name: ``"gorela"``, ``"heat"``,
        ``"gatv2"`` (graph-layer swap) and ``"m1"``-``"m4"`` (ablations)."""
        if name not in VARIANTS:
            raise ValueError(f"unknown variant {name!r}; choose one of {sorted(VARIANTS)}")
        return cls(GoRelaConfig(**{**VARIANTS[name], **kwargs}))

    # Encoders ##############################################################

    def _frames(self, pose: Tensor) -> Tensor:
        """Prediction frames: the poses themselves, or axis-aligned at the
        same centroids for the global-frame ablation M4."""
        if self.config.relative:
            return pose
        return torch.cat([pose[:, :2], torch.zeros_like(pose[:, 2:])], -1)

    def encode_map(self, lane_graph: HeteroData) -> Tensor:
        r"""Lane-graph encoder output ``[N, hidden]`` for a lane graph (or the
        lane nodes of a scene/batch). Because the encoding is invariant, the
        result can be computed offline once per map, saved, and passed as
        ``map_embedding`` to :meth:`forward` for every scene on that map,
        whatever its frame (``relative=True`` only)."""
        lane = lane_graph["lane"]
        ei = {e: lane_graph[e].edge_index for e in LANE_EDGE_TYPES if e in lane_graph.edge_types}
        width = self.lane_input.in_features - (0 if self.config.relative else GLOBAL_POSE_DIM)
        if lane.x.dim() != 2 or lane.x.size(-1) != width:
            raise ValueError(
                f"data['lane'].x has shape {list(lane.x.shape)} but this "
                f"GoRela expects [N, {width}] (LANE_FEATURE_DIM lane features "
                f"of build_lane_graph)"
            )
        x = lane.x.to(self.lane_input.weight.dtype)
        if not self.config.relative:
            x = torch.cat([x, _global_pose_features(lane.pose.to(x.dtype))], -1)
        edge_attr = self.lane_pair_pose({"lane": lane.pose}, ei) if self.lane_pair_pose is not None else None
        out = self.lane_encoder({"lane": self.lane_input(x)}, ei, edge_attr)
        return out["lane"]

    _MAP_MODULES = (
        "lane_input",
        "lane_pair_pose",
        "lane_encoder",
        "scene_pair_pose",
        "scene_encoder",
        "decoder_pair_pose",
        "decoder",
    )

    def map_weights_digest(self) -> str:
        r"""A digest of the weights a :class:`MapCache` depends on (lane
        input and encoder, and the PairPose and HMP layers of the scene
        encoder and decoder), taken of their values rounded to bfloat16, so
        that casting the model and its cache to another dtype keeps it while
        training or loading other weights changes it. Recomputed only when a
        parameter was written to since (the sum of their version counters,
        which every in-place write such as an optimizer step or
        :meth:`load_state_dict` raises) or reallocated (``.to()``)."""
        modules = tuple(getattr(self, n, None) for n in self._MAP_MODULES)
        ids = tuple(map(id, modules))
        if getattr(self, "_map_params", (None, None))[0] != ids:
            self._map_params = (ids, [p for m in modules if m is not None for p in m.parameters()])
        params = self._map_params[1]
        key = (params[0].data_ptr() if params else 0, sum(p._version for p in params))
        if getattr(self, "_map_digest", (None, None))[0] != key:
            digest = hashlib.blake2b(digest_size=16)
            for p in params:
                rounded = p.detach().to("cpu", torch.bfloat16)
                digest.update(rounded.view(torch.int16).numpy().tobytes())
            self._map_digest = (key, digest.hexdigest())
        return self._map_digest[1]

    @torch.no_grad()
    def cache_map(self, lane_graph: HeteroData) -> MapCache:
        r"""Everything the forward computes from the map alone, for
        inference on every scene whose lane graph is ``lane_graph`` (in any
        frame): the lane-graph encoder's output (:meth:`encode_map`) and, for
        each HMP layer of the scene encoder and of the goal decoder, the
        edge terms of the lane-lane relations (their PairPose embeddings
        projected by the layer's edge weights). Pass the result as
        ``map_embedding`` to :meth:`forward`; the forecasts equal those
        without it up to float rounding. Computed without autograd: for
        training, pass ``cache.embedding`` instead (a frozen lane encoder).
        """
        lane = lane_graph["lane"]
        ei = {e: lane_graph[e].edge_index for e in LANE_EDGE_TYPES if e in lane_graph.edge_types}
        edge_terms = {}
        if self.config.layer == "hmp" and self.config.relative:
            pose = {"lane": lane.pose}
            stacks = {
                "scene": (self.scene_encoder, self.scene_pair_pose),
                "decoder": (getattr(self, "decoder", None), getattr(self, "decoder_pair_pose", None)),
            }
            for name, (stack, pair_pose) in stacks.items():
                if stack is not None:
                    edge_terms[name] = stack.edge_terms(pair_pose(pose, ei))
        return MapCache(self.encode_map(lane_graph), ei, edge_terms, self.map_weights_digest())

    def check_history_settings(self, data: HeteroData) -> None:
        r"""Checks the history inputs ``data['agent'].x`` against this
        model's ``num_freqs`` and ``freq_mode``.

        Raises:
            ValueError: the scene records history PairPose settings
                (``data.history_num_freqs``, ``data.history_freq_mode``)
                other than the model's (the message names both), or ``x`` is
                not ``[A, T_h, history_feature_dim(num_freqs)]`` (all a scene
                that records no settings is checked for).
        """
        recorded = history_pair_pose_settings(data)
        own = (self.config.num_freqs, self.config.freq_mode)
        history = data["agent"].x
        width = history_feature_dim(own[0])
        shape_error = None
        if history.dim() != 3 or history.size(-1) != width:
            shape_error = (
                f"data['agent'].x has shape {list(history.shape)} but "
                f"this GoRela (num_freqs={own[0]}) expects "
                f"[A, T_h, {width}]"
            )
        if recorded is not None and recorded != own:
            detail = f" ({shape_error})" if shape_error else ""
            raise ValueError(
                f"the scene's history features were built with "
                f"num_freqs={recorded[0]}, freq_mode={recorded[1]!r} but "
                f"this GoRela has num_freqs={own[0]}, freq_mode={own[1]!r}"
                f"{detail}: build the scenes with the model's settings"
            )
        if shape_error:
            raise ValueError(f"{shape_error}: build the scenes with the model's num_freqs")

    def _current_velocity(self, data: HeteroData) -> Tensor:
        # scenes built before data['agent'].velocity existed: read it back
        # from the history inputs (the current step's velocity columns)
        agent = data["agent"]
        if "velocity" in agent:
            return agent.velocity
        width = history_feature_dim(self.config.num_freqs)
        if agent.x.dim() != 3 or agent.x.size(-1) != width:
            raise ValueError(
                f"data['agent'] has no 'velocity' and its x "
                f"{list(agent.x.shape)} is not [A, T_h, {width}] "
                f"(num_freqs={self.config.num_freqs}): build the scenes "
                f"again with build_scene_graph"
            )
        columns = history_feature_columns(self.config.num_freqs)
        return agent.x[:, -1, columns["velocity"]]

    def encode_agents(self, data: HeteroData) -> Tensor:
        r"""History encoder output ``[A, hidden]``."""
        agent = data["agent"]
        if self.config.relative:
            self.check_history_settings(data)
            history = agent.x
        else:
            pose = agent.history_pose
            step = torch.diff(pose[..., :2], dim=1, prepend=pose[:, :1, :2])
            observed = agent.history_observed.to(pose.dtype).unsqueeze(-1)
            size = agent.size.unsqueeze(1).expand(-1, pose.size(1), -1)
            history = torch.cat([_global_pose_features(pose), step, size, observed], -1) * observed
        return self.history_encoder(history, agent.type)

    def encode_scene(self, data: HeteroData, map_embedding: Union[None, Tensor, MapCache] = None) -> Dict[str, Tensor]:
        r"""Everything up to the scene encoder: ``{"agent": [A, hidden],
        "lane": [N, hidden]}``, computed once per scene and shared by every
        agent."""
        cache = map_embedding if isinstance(map_embedding, MapCache) else None
        if cache is not None:
            cache.check(data)
            if cache.weights is not None and cache.weights != self.map_weights_digest():
                raise ValueError(
                    "the map cache was computed with other weights than the "
                    "model's (it was trained or loaded since): compute it "
                    "again with cache_map"
                )
            map_embedding = cache.embedding
        if map_embedding is None:
            lane_x = self.encode_map(data)
        else:
            if map_embedding.shape != (data["lane"].num_nodes, self.config.hidden_channels):
                raise ValueError(
                    f"map_embedding must have shape "
                    f"[{data['lane'].num_nodes}, "
                    f"{self.config.hidden_channels}], got "
                    f"{list(map_embedding.shape)}"
                )
            lane_x = map_embedding
        x_dict = {"agent": self.encode_agents(data), "lane": lane_x}
        if self.scene_encoder is None:
            return x_dict
        ei = {e: data[e].edge_index for e in SCENE_EDGE_TYPES if e in data.edge_types}
        edge_attr, terms = None, _stack_terms(cache, "scene")
        if self.scene_pair_pose is not None:
            edge_attr = self.scene_pair_pose(
                {"agent": data["agent"].pose, "lane": data["lane"].pose}, _without(ei, terms)
            )
        return self.scene_encoder(x_dict, ei, edge_attr, edge_term_dicts=terms)

    # Goal decoder ##########################################################

    def build_decoder_graph(self, data: HeteroData, agent_index: Tensor) -> DecoderGraph:
        lane = data["lane"]
        ptr = lane.ptr if "ptr" in lane else torch.tensor([0, lane.num_nodes], device=lane.pose.device)
        scene = data["agent"].batch[agent_index] if "batch" in data["agent"] else torch.zeros_like(agent_index)
        ei = {e: data[e].edge_index for e in LANE_EDGE_TYPES if e in data.edge_types}
        keep = None
        cfg = self.config
        if cfg.decoder_radius is not None or cfg.decoder_reach is not None:
            reach = None
            if cfg.decoder_reach is not None:
                t = cfg.decoder_reach
                speed = current_speed(self._current_velocity(data)[agent_index])
                reach = speed * t + 0.5 * cfg.decoder_reach_accel * t * t + cfg.decoder_reach_margin
            keep = decoder_copy_mask(
                lane.pose[:, :2],
                ptr,
                data["agent"].pose[agent_index, :2],
                scene,
                ei,
                cfg.decoder_radius,
                reach,
                cfg.decoder_reach_margin,
            )
        return build_decoder_graph(ptr, scene, ei, keep)

    def decode_goals(
        self, data: HeteroData, x_dict: Dict[str, Tensor], agent_index: Tensor, map_cache: Optional[MapCache] = None
    ) -> Dict[str, Tensor]:
        r"""Runs the goal decoder (with the lane-lane edge terms of
        ``map_cache`` where given). Returns per candidate (copy node)
        ``logits [M]``, ``offset [M, 2]`` (node frame), ``position [M, 2]``
        (scene frame), ``owner [M]``, ``lane [M]``, and the decoder's agent
        embeddings ``agent [P, hidden]``."""
        graph = self.build_decoder_graph(data, agent_index)
        lane_pose, agent_pose = data["lane"].pose, data["agent"].pose
        pred_pose = agent_pose[agent_index]
        edge_attr, attr_index = None, None
        terms = _stack_terms(map_cache, "decoder")
        # the scene's edges of the copied map-map relations
        lane_ei = {e: data[e].edge_index for e in graph.edge_id_dict}
        if self.decoder_pair_pose is not None:
            # Map-map geometry is the same in every copy: encode the scene's
            # edges once and let the layers gather it (edge_attr_index).
            edge_attr = self.decoder_pair_pose({"lane": lane_pose}, _without(lane_ei, terms))
            cross = {e: graph.edge_index_dict[e] for e in DECODER_EDGE_TYPES[len(LANE_EDGE_TYPES) :]}
            edge_attr.update(self.decoder_pair_pose({"agent": pred_pose, "lane": lane_pose[graph.lane]}, cross))
            attr_index = graph.edge_id_dict
        # Every copy node starts as its lane node's scene embedding: the first
        # layer works on the scene's rows and gathers (x_index_dict). Full
        # copies hold all edges of their lane nodes, so its lane-lane
        # messages and their max are the scene's, once per lane node.
        x = {"agent": x_dict["agent"][agent_index], "lane": x_dict["lane"]}
        rows = lane_ei if graph.full_copies else None
        out = self.decoder(
            x,
            graph.edge_index_dict,
            edge_attr,
            attr_index,
            x_index_dict={"lane": graph.lane},
            edge_term_dicts=terms,
            row_edge_index_dict=rows,
        )
        # Goal probabilities, offsets and the sampler at the geometry's
        # precision, also when the layers run in bfloat16 (cast weights or
        # autocast).
        head = self.goal_head(out["lane"]).to(lane_pose.dtype)
        offset = head[:, 1:]
        node_frame = self._frames(lane_pose[graph.lane])
        return {
            "logits": head[:, 0],
            "offset": offset,
            "position": to_global(offset, node_frame),
            "owner": graph.owner,
            "lane": graph.lane,
            "agent": out["agent"],
        }

    def complete(self, agent: Tensor, goal_local: Tensor) -> Tensor:
        r"""Trajectory completion: ``[P, hidden]`` agent embeddings and
        ``[P, K, 2]`` goals in the agent's frame -> ``[P, K, T_f, 2]``
        waypoints in the agent's frame, all goals in parallel."""
        num_modes, steps = goal_local.size(1), self.config.num_future_steps
        inputs = torch.cat(
            [agent.unsqueeze(1).expand(-1, num_modes, -1), (goal_local / GOAL_SCALE).to(agent.dtype)], dim=-1
        )
        # waypoints at the goals' precision whatever the layers' dtype
        out = self.completion(inputs).to(goal_local.dtype).view(agent.size(0), num_modes, steps, 2)
        if not self.config.goal_interpolation:
            return out
        # Residual from the straight line to the goal: a 100-m waypoint is
        # not something an MLP should have to learn to reach in small steps.
        frac = torch.arange(1, steps + 1, dtype=out.dtype, device=out.device) / steps
        return out + frac.view(1, 1, -1, 1) * goal_local.unsqueeze(2)

    def sample_goals(self, goals: Dict[str, Tensor], num_agents: int) -> Tuple[Tensor, Tensor]:
        r"""Greedy (or top-k) goal sampling: ``[P, K, 2]`` scene-frame goals
        and their ``[P, K]`` probabilities."""
        prob = goal_softmax(goals["logits"], goals["owner"])
        cfg = self.config
        if cfg.sampler == "greedy":
            _, goal, goal_prob = greedy_goal_sample(
                prob,
                goals["position"],
                goals["owner"],
                cfg.num_modes,
                cfg.remove_radius,
                cfg.downweight_radius,
                cfg.downweight_factor,
                num_agents=num_agents,
            )
        else:
            _, goal, goal_prob = topk_goal_sample(
                prob, goals["position"], goals["owner"], cfg.num_modes, num_agents=num_agents
            )
        return goal, goal_prob

    # Forward and loss ######################################################

    def predicted_agents(self, data: HeteroData) -> Tensor:
        return data["agent"].predict.nonzero().view(-1)

    def _check_horizon(self, data: HeteroData) -> None:
        # scenes with targets fix the horizon: never forecast another one
        y = data["agent"].get("y")
        if y is not None and y.dim() == 3 and y.size(1) != self.config.num_future_steps:
            raise ValueError(
                f"the scene's targets data['agent'].y have {y.size(1)} "
                f"future steps but this GoRela forecasts num_future_steps="
                f"{self.config.num_future_steps}: build the model with "
                f"num_future_steps={y.size(1)}"
            )

    def forward(self, data: HeteroData, map_embedding: Union[None, Tensor, MapCache] = None) -> Forecast:
        r"""Forecasts ``K`` trajectories (scene frame) with probabilities for
        every agent with ``data['agent'].predict``. ``map_embedding``: the
        scene's lane-graph encoding from :meth:`encode_map` (the lane
        encoder is skipped) or a :class:`MapCache` from :meth:`cache_map`
        (the lane-lane edge terms are skipped too). Raises a
        :class:`ValueError` when the scene's targets ``y`` have another
        number of steps than ``num_future_steps``."""
        self._check_horizon(data)
        agent_index = self.predicted_agents(data)
        x_dict = self.encode_scene(data, map_embedding)
        frame = self._frames(data["agent"].pose[agent_index])
        if self.config.decoder == "mlp":
            traj_local, logits = self._mlp_decode(x_dict["agent"][agent_index])
            traj_local = traj_local.to(frame.dtype)
            prob = torch.softmax(logits.to(frame.dtype), dim=-1)
        else:
            goals = self.decode_goals(
                data, x_dict, agent_index, map_embedding if isinstance(map_embedding, MapCache) else None
            )
            goal, prob = self.sample_goals(goals, agent_index.numel())
            goal_local = to_local(goal, frame.unsqueeze(1))
            traj_local = self.complete(goals["agent"], goal_local)
        traj = to_global(traj_local, frame[:, None, None])
        batch = data["agent"].batch[agent_index] if "batch" in data["agent"] else None
        return Forecast(traj, prob, agent_index, batch)

    def _mlp_decode(self, agent: Tensor) -> Tuple[Tensor, Tensor]:
        # explicit widths: -1 is ambiguous for zero agents
        out = self.mlp_decoder(agent).view(agent.size(0), self.config.num_modes, 2 * self.config.num_future_steps + 1)
        traj = out[..., 1:].reshape(agent.size(0), self.config.num_modes, self.config.num_future_steps, 2)
        return traj, out[..., 0]

    def loss(self, data: HeteroData, map_embedding: Optional[Tensor] = None) -> Dict[str, Tensor]:
        r"""The training objective on a scene batch with targets: focal goal
        classification, Huber goal offset (node frame) and Huber waypoints
        (agent frame) with teacher forcing; weights 1.0 each (ablation M2:
        winner-takes-all Huber on the closest mode + cross-entropy on its
        score). Returns the parts and ``"total"``. ``map_embedding``: as in
        :meth:`forward`, but a tensor only (a frozen lane encoder)."""
        if isinstance(map_embedding, MapCache):
            raise TypeError(
                "loss() takes a map_embedding tensor, not a "
                "MapCache (its edge terms carry no gradient to "
                "the layers' weights): pass cache.embedding"
            )
        agent = data["agent"]
        for key in ("y", "y_valid", "supervise", "goal_node"):
            if key not in agent:
                raise ValueError(f"data['agent'] has no '{key}': loss() needs the scene's ground-truth future")
        self._check_horizon(data)
        agent_index = self.predicted_agents(data)
        x_dict = self.encode_scene(data, map_embedding)
        frame = self._frames(agent.pose[agent_index])
        target = to_local(agent.y[agent_index], frame[:, None])
        valid = agent.y_valid[agent_index]
        supervise = agent.supervise[agent_index]
        if self.config.decoder == "mlp":
            return self._mlp_loss(x_dict["agent"][agent_index], target, valid, supervise)
        goals = self.decode_goals(data, x_dict, agent_index)
        goal_node = global_goal_node(data)[agent_index]
        goal_target = goal_candidate_index(goal_node, goals["lane"], goals["owner"])
        node_frame = self._frames(data["lane"].pose[goal_node.clamp_min(0)])
        target_offset = to_local(agent.y[agent_index, -1], node_frame)
        # Teacher forcing with the ground-truth goal; where it is missing,
        # the most likely predicted goal is a weak teacher.
        has_goal = valid[:, -1]
        prob = goal_softmax(goals["logits"], goals["owner"]).detach()
        _, best, _ = topk_goal_sample(
            prob, goals["position"].detach(), goals["owner"], 1, num_agents=agent_index.numel()
        )
        teacher = torch.where(has_goal[:, None], target[:, -1], to_local(best[:, 0], frame))
        traj = self.complete(goals["agent"], teacher.unsqueeze(1))[:, 0]
        return self.criterion(
            goals["logits"], goals["offset"], goals["owner"], goal_target, target_offset, traj, target, supervise, valid
        )

    def _mlp_loss(self, agent, target, valid, supervise):
        traj, logits = self._mlp_decode(agent)
        mask = valid.unsqueeze(1).to(traj.dtype)
        ade = ((traj - target.unsqueeze(1)).norm(dim=-1) * mask).sum(-1)
        best = ade.argmin(dim=1)
        chosen = traj[torch.arange(traj.size(0), device=traj.device), best]
        traj_loss = self.criterion.traj_weight * trajectory_loss(chosen, target, supervise, valid)
        cls = F.cross_entropy(logits, best, reduction="none")
        weight = supervise.to(cls.dtype)
        cls = (cls * weight).sum() / weight.sum().clamp_min(1.0)
        zero = traj_loss * 0
        return {"goal_cls": cls, "goal_reg": zero, "traj": traj_loss, "total": cls + traj_loss}

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in asdict(self.config).items())
