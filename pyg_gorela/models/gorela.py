"""GoRela (Sec. IV): the reference model assembled from its stages."""

import hashlib
import os
from dataclasses import asdict, dataclass, fields, replace
from typing import Dict, List, Literal, Optional, Tuple, Union

import torch
from torch import Tensor
from torch.nn import Module
from torch_geometric.data import HeteroData

from pyg_gorela import __version__
from pyg_gorela.geometry import to_global, to_local
from pyg_gorela.losses import GoRelaLoss
from pyg_gorela.models.graph_layers import GRAPH_LAYERS
from pyg_gorela.models.checkpoint import CheckpointError, checkpoint_source, load_model_state
from pyg_gorela.models.decoder_graph import DecoderGraph
from pyg_gorela.models.decoder_region import DecoderRegion
from pyg_gorela.models.forecast import Forecast
from pyg_gorela.models.goal_based_decoder import GoalBasedDecoder
from pyg_gorela.models.goal_decoder import DECODER_EDGE_TYPES, GoalDecoder
from pyg_gorela.models.goal_sampler import GreedyGoalSampler, TopKGoalSampler
from pyg_gorela.models.history_encoder import AgentHistoryEncoder
from pyg_gorela.models.input_frame import (
    GLOBAL_HISTORY_DIM,
    GLOBAL_POSE_DIM,
    GLOBAL_SCALE,
    GlobalFrameInputs,
    RelativeInputs,
    check_history_settings,
)
from pyg_gorela.models.lane_encoder import LANE_EDGE_TYPES, LaneGraphEncoder
from pyg_gorela.models.map_cache import STALE_MESSAGE, MapCache, WeightsState
from pyg_gorela.models.mlp_decoder import MLPDecoder
from pyg_gorela.models.scene_encoder import AGENT_EDGE_TYPES, SCENE_EDGE_TYPES, NoSceneEncoder, SceneEncoder
from pyg_gorela.models.trajectory_completion import GOAL_SCALE, TrajectoryCompletion
from pyg_gorela.serialization import plain_value
from pyg_gorela.nn.pair_pose import DISPLACEMENTS
from pyg_gorela.nn.validation import check_features, checking_values

__all__ = [
    "GoRela",
    "GoRelaConfig",
    "VARIANTS",
    "INFERENCE_OPTIONS",
    "LANE_EDGE_TYPES",
    "AGENT_EDGE_TYPES",
    "SCENE_EDGE_TYPES",
    "DECODER_EDGE_TYPES",
    "GLOBAL_SCALE",
    "GLOBAL_POSE_DIM",
    "GLOBAL_HISTORY_DIM",
    "GOAL_SCALE",
]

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
        pair_pose_displacement (str): The edges' PairPose displacement terms:
            ``"polar"`` (the paper's bearing and distance) or
            ``"polar+cartesian"``, which adds Fourier terms of the
            displacement's longitudinal and lateral components in the
            receiver's frame (not in the paper; still invariant, see
            :func:`~pyg_gorela.nn.pair_pose_features`). The history inputs
            are the paper's either way. (default: ``"polar"``)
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
            :func:`~pyg_gorela.models.decoder_region.decoder_copy_mask`
            (:class:`~pyg_gorela.models.decoder_region.DecoderRegion`).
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
    pair_pose_displacement: str = "polar"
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
            ("layer", tuple(GRAPH_LAYERS)),
            ("decoder", ("goal", "mlp")),
            ("sampler", ("greedy", "topk")),
            ("freq_mode", ("inverse", "paper")),
            ("pair_pose_displacement", DISPLACEMENTS),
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


#: The options of :class:`GoRelaConfig` that carry no parameters: assigning
#: :attr:`GoRela.config` on a built model may change these (the goal sampler
#: and which lane nodes each agent decodes), nothing else.
INFERENCE_OPTIONS = (
    "sampler",
    "remove_radius",
    "downweight_radius",
    "downweight_factor",
    "decoder_radius",
    "decoder_reach",
    "decoder_reach_accel",
    "decoder_reach_margin",
)


def _region(config: "GoRelaConfig") -> DecoderRegion:
    return DecoderRegion(
        config.decoder_radius,
        config.decoder_reach,
        config.decoder_reach_accel,
        config.decoder_reach_margin,
    )


def _sampler(config: "GoRelaConfig") -> Module:
    if config.sampler == "greedy":
        return GreedyGoalSampler(config.remove_radius, config.downweight_radius, config.downweight_factor)
    return TopKGoalSampler()


class GoRela(Module):
    r"""GoRela from `"GoRela: Go Relative for Viewpoint-Invariant Motion
    Forecasting" <https://arxiv.org/abs/2211.02545>`_ (Sec. IV), and, through
    :class:`GoRelaConfig`, the paper's graph-layer swap (HEAT, GATv2) and
    ablations M1-M4 on the same code path.

    The paper's stages, one module each:

    * :attr:`lane_encoder`: :class:`~pyg_gorela.models.lane_encoder.LaneGraphEncoder`, an HMP stack over
      the map relations (cacheable, :meth:`cache_map`);
    * :attr:`history_encoder`: :class:`~pyg_gorela.models.history_encoder.AgentHistoryEncoder`, a residual
      1D CNN and a GRU over the viewpoint-invariant history inputs;
    * :attr:`scene_encoder`: :class:`~pyg_gorela.models.scene_encoder.SceneEncoder`, a graph stack over
      agents and lanes, once per scene (ablation M1:
      :class:`~pyg_gorela.models.scene_encoder.NoSceneEncoder`);
    * :attr:`decoder`: :class:`~pyg_gorela.models.goal_based_decoder.GoalBasedDecoder`: the
      :class:`~pyg_gorela.models.goal_decoder.GoalDecoder` (a graph stack over one map copy per predicted
      agent scoring each lane node as a goal), the greedy
      :class:`~pyg_gorela.models.goal_sampler.GreedyGoalSampler` (ablation M3:
      :class:`~pyg_gorela.models.goal_sampler.TopKGoalSampler`) and the
      :class:`~pyg_gorela.models.trajectory_completion.TrajectoryCompletion` (ablation M2:
      :class:`~pyg_gorela.models.mlp_decoder.MLPDecoder` instead).

    All edge geometry is PairPose (:class:`~pyg_gorela.models.input_frame.RelativeInputs`), so predictions
    do not depend on the frame the scene is given in (ablation M4:
    :class:`~pyg_gorela.models.input_frame.GlobalFrameInputs`). Each ablation and the graph-layer swap is a
    stage chosen at construction; :meth:`forward` and :meth:`loss` run the same stages.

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
        self._weights_version = 0  # raised by weights_changed() and by casts: part of map_weights_state()
        c = config.hidden_channels
        # Each ablation is a stage chosen here, in the order the stages create their parameters.
        if config.relative:
            self.inputs = RelativeInputs(config.num_freqs, config.freq_mode, config.pair_pose_displacement)
        else:
            self.inputs = GlobalFrameInputs()
        self.lane_encoder = LaneGraphEncoder(self.inputs, c, config.num_lane_layers)
        self.history_encoder = AgentHistoryEncoder(self.inputs.history_channels, c, config.num_history_blocks)
        if config.scene_encoder:
            self.scene_encoder = SceneEncoder(self.inputs, config.layer, c, config.num_scene_layers)
        else:
            self.scene_encoder = NoSceneEncoder()
        if config.decoder == "goal":
            goal_decoder = GoalDecoder(self.inputs, config.layer, c, config.num_decoder_layers, _region(config))
            completion = TrajectoryCompletion(c, config.num_future_steps, config.goal_interpolation)
            self.decoder = GoalBasedDecoder(goal_decoder, _sampler(config), completion, config.num_modes)
        else:
            self.decoder = MLPDecoder(c, config.num_future_steps, config.num_modes)
        self.criterion = GoRelaLoss()

    @property
    def config(self) -> GoRelaConfig:
        r"""The configuration the model was built with. Assigning a new one
        to a built model applies the options that carry no parameters
        (:obj:`INFERENCE_OPTIONS`: the goal sampler and the decoder region);
        a change of any other option raises a :class:`ValueError`."""
        return self.__dict__["_config"]

    @config.setter
    def config(self, config: GoRelaConfig) -> None:
        built = self.__dict__.get("_config")
        if built is not None:
            changed = [f.name for f in fields(config) if getattr(config, f.name) != getattr(built, f.name)]
            fixed = [name for name in changed if name not in INFERENCE_OPTIONS]
            if fixed:
                raise ValueError(
                    f"GoRela.config: {fixed} are fixed when the model is built "
                    f"(build a new GoRela); only {list(INFERENCE_OPTIONS)} can change"
                )
            # the stages hold these options: rebuild them, or the assignment would change nothing
            if config.decoder == "goal":
                self.decoder.sampler = _sampler(config)
                self.decoder.goal_decoder.region = _region(config)
        self.__dict__["_config"] = config

    @classmethod
    def variant(cls, name: str, **kwargs) -> "GoRela":
        r"""The paper's models by name: ``"gorela"``, ``"heat"``,
        ``"gatv2"`` (graph-layer swap) and ``"m1"``-``"m4"`` (ablations)."""
        if name not in VARIANTS:
            raise ValueError(f"unknown variant {name!r}; choose one of {sorted(VARIANTS)}")
        return cls(GoRelaConfig(**{**VARIANTS[name], **kwargs}))

    @classmethod
    def from_pretrained(cls, name: str = "highway", map_location="cpu") -> "GoRela":
        r"""The pretrained weights ``name`` shipped with the package (see :mod:`pyg_gorela.pretrained`:
        ``"highway"``, the main job's model on HighwaySim), in eval mode, through :meth:`from_checkpoint`.

        Raises:
            ValueError: no weights of that name.
        """
        from pyg_gorela.pretrained import pretrained_path

        return cls.from_checkpoint(pretrained_path(name), map_location=map_location)

    @classmethod
    def from_checkpoint(cls, checkpoint: Union[str, "os.PathLike[str]", Dict], map_location="cpu") -> "GoRela":
        r"""The trained model of a checkpoint, in eval mode: any variant (``"gorela"``, ``"heat"``,
        ``"gatv2"``, ``"m1"``-``"m4"``) trained by ``gorela train`` (its ``.ckpt``), or written by
        :meth:`save_checkpoint`. Needs only the core install (no Lightning).

        The file is opened with ``weights_only=True`` (it cannot run code), the model is rebuilt from the
        checkpoint's ``hyper_parameters`` (variant name, ``num_future_steps``, :class:`GoRelaConfig` fields)
        and gets its ``state_dict`` entries under ``model.``.

        Args:
            checkpoint (str, path or dict): the file, or the dictionary
                :func:`~pyg_gorela.models.checkpoint.read_checkpoint` returned for it.
            map_location (str or torch.device): the device of the returned model. (default: ``"cpu"``)

        Raises:
            UnsafeCheckpointError: the file holds objects other than tensors and plain settings; nothing of
                it ran.
            CheckpointError: the file is missing, not a checkpoint, of another model
                (``"constant_velocity"`` has no weights), or its tensors do not fit its hyper-parameters.
        """
        ckpt, name = checkpoint_source(checkpoint)
        hp = ckpt["hyper_parameters"]
        variant = hp["model"]
        if variant not in VARIANTS:
            raise CheckpointError(f"{name} holds a {variant!r} model, not a GoRela variant (one of {sorted(VARIANTS)})")
        try:
            model = cls.variant(
                variant, num_future_steps=int(hp.get("num_future_steps", 60)), **dict(hp.get("model_kwargs") or {})
            )
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{name}: its hyper_parameters do not build a GoRela: {e}") from None
        load_model_state(model, ckpt, name)
        return model.to(map_location).eval()

    def save_checkpoint(self, path: Union[str, "os.PathLike[str]"]) -> None:
        r"""Saves the model as :meth:`from_checkpoint` (and ``gorela evaluate``) read it: its tensors under
        ``model.`` and its configuration as plain ``hyper_parameters`` (variant name,
        ``num_future_steps``, the other :class:`GoRelaConfig` fields), the entries a ``gorela train``
        checkpoint holds for the model. Nothing in the file can run code when it is opened."""
        fields_ = asdict(self.config)
        num_future_steps = fields_.pop("num_future_steps")
        # the name the evaluation tables show; the fields alone rebuild the model
        variant = next((n for n, o in VARIANTS.items() if o and all(fields_[k] == v for k, v in o.items())), "gorela")
        torch.save(
            {
                "hyper_parameters": {
                    "model": variant,
                    "num_future_steps": int(num_future_steps),
                    "model_kwargs": plain_value(fields_, "config"),
                },
                "state_dict": {"model." + k: v for k, v in self.state_dict().items()},
                "pyg_gorela_version": __version__,
            },
            path,
        )

    # Stages ################################################################

    def encode_map(self, lane_graph: HeteroData) -> Tensor:
        r"""Lane-graph encoder output ``[N, hidden]`` for a lane graph (or the
        lane nodes of a scene/batch). Because the encoding is invariant, the
        result can be computed offline once per map, saved, and passed as
        ``map_embedding`` to :meth:`forward` for every scene on that map,
        whatever its frame (``relative=True`` only)."""
        return self.lane_encoder(lane_graph)

    def encode_agents(self, data: HeteroData) -> Tensor:
        r"""History encoder output ``[A, hidden]``."""
        return self.history_encoder(self.inputs.history_features(data), data["agent"].type)

    def encode_scene(
        self, data: HeteroData, cache: Optional[MapCache] = None, map_embedding: Optional[Tensor] = None
    ) -> Dict[str, Tensor]:
        r"""Everything up to the scene encoder: ``{"agent": [A, hidden],
        "lane": [N, hidden]}``, computed once per scene and shared by every
        agent; ``cache`` and ``map_embedding`` as in :meth:`forward`."""
        cache, map_embedding = _map_inputs(cache, map_embedding)
        return self._encode_scene(data, cache, map_embedding)

    def _encode_scene(
        self, data: HeteroData, cache: Optional[MapCache], map_embedding: Optional[Tensor]
    ) -> Dict[str, Tensor]:
        if cache is not None:
            if cache.weights_state is None and cache.weights_fingerprint is not None:
                # a loaded cache: its weights' digest is checked once, then the model's state stands for it
                if cache.weights_fingerprint != self.map_weights_fingerprint():
                    raise ValueError(STALE_MESSAGE)
                cache.weights_state = self.map_weights_state()
            cache.check(data, self.map_weights_state() if cache.weights_state is not None else None)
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
        return self.scene_encoder(data, x_dict, _edge_terms(cache, "scene"))

    def build_decoder_graph(self, data: HeteroData, agent_index: Tensor) -> DecoderGraph:
        r"""The goal decoder's graph of the predicted agents ``agent_index``
        (:meth:`GoalDecoder.build_graph <pyg_gorela.models.goal_decoder.GoalDecoder.build_graph>`).
        Raises a :class:`ValueError` for a model without a goal decoder
        (ablation M2)."""
        return self._goal_decoder("build_decoder_graph").build_graph(data, agent_index)

    def decode_goals(
        self, data: HeteroData, x_dict: Dict[str, Tensor], agent_index: Tensor, map_cache: Optional[MapCache] = None
    ) -> Dict[str, Tensor]:
        r"""Runs the goal decoder (with the lane-lane edge terms of
        ``map_cache`` where given). Returns per candidate (copy node)
        ``logits [M]``, ``offset [M, 2]`` (node frame), ``position [M, 2]``
        (scene frame), ``owner [M]``, ``lane [M]``, and the decoder's agent
        embeddings ``agent [P, hidden]``. Raises a :class:`ValueError` for a
        model without a goal decoder (ablation M2)."""
        return self._goal_decoder("decode_goals")(data, x_dict, agent_index, _edge_terms(map_cache, "decoder"))

    def _goal_decoder(self, method: str) -> GoalDecoder:
        goal_decoder = getattr(self.decoder, "goal_decoder", None)
        if goal_decoder is None:
            m2 = " (ablation M2: decoder='mlp' forecasts without goals)" if isinstance(self.decoder, MLPDecoder) else ""
            raise ValueError(
                f"GoRela.{method}() needs a goal decoder (decoder.goal_decoder) but this model's decoder is "
                f"{type(self.decoder).__name__}{m2}"
            )
        return goal_decoder

    def check_history_settings(self, data: HeteroData) -> None:
        r"""Checks the history inputs ``data['agent'].x`` against this
        model's ``num_freqs`` and ``freq_mode``
        (:func:`~pyg_gorela.models.input_frame.check_history_settings`).

        Raises:
            ValueError: the scene records history PairPose settings
                (``data.history_num_freqs``, ``data.history_freq_mode``)
                other than the model's (the message names both) or none, or
                ``x`` is not ``[A, T_h, history_feature_dim(num_freqs)]``.
        """
        check_history_settings(data, self.config.num_freqs, self.config.freq_mode)

    # Map cache #############################################################

    def _map_modules(self) -> List[Module]:
        # Walking the module tree costs more than reading the tensors: it is redone when a stage is replaced,
        # after weights_changed() and after a move or cast.
        stages = tuple(self._modules.values())
        cached = self.__dict__.get("_map_modules_cache")
        if cached is None or cached[0] != stages:
            roots = (self.lane_encoder, self.scene_encoder, *self.decoder.map_modules())
            modules = list({id(m): m for root in roots for m in root.modules()}.values())
            self.__dict__["_map_modules_cache"] = cached = (stages, modules)
        return cached[1]

    def weights_changed(self) -> None:
        r"""Tells the model that its weights were written to by means that
        bypass autograd's version counter (through ``p.data``, or a
        ``fused=True`` optimizer step in torch 2.13) or that a module inside
        one of its stages was replaced, so that every :class:`MapCache`
        computed before is stale (see :class:`MapCache` for the staleness
        rule)."""
        self._weights_version += 1
        self.__dict__.pop("_map_modules_cache", None)

    def _apply(self, fn, recurse=True):
        # A cast may end on the old data pointers (float -> bfloat16 -> float): count every change of data.
        before = self.map_weights_state()
        out = super()._apply(fn, recurse)
        if self.map_weights_state() != before:
            self.weights_changed()
        return out

    def map_weights_state(self) -> WeightsState:
        r"""The state of the weights and buffers a :class:`MapCache`
        depends on (the lane encoder's, and the PairPose and graph layers of
        the scene encoder and the goal decoder): per tensor its data pointer
        and autograd version counter (``Tensor._version``), with the count of
        :meth:`weights_changed` calls and of moves and casts (which give the
        tensors new data, of another dtype or device). Any in-place write,
        :meth:`load_state_dict`, optimizer step, move or cast changes it; it
        reads no values (about 1 µs a tensor). Only comparable within one
        process."""
        tensors = tuple(
            (t.data_ptr(), t._version)
            for module in self._map_modules()
            for group in (module._parameters, module._buffers)
            for t in group.values()
            if t is not None
        )
        return self._weights_version, tensors

    def map_weights_fingerprint(self) -> str:
        r"""A digest of the values of the weights and buffers a
        :class:`MapCache` depends on, rounded to bfloat16 (so that a model
        cast to another dtype keeps it), for checking a cache saved by
        another process (:meth:`MapCache.save`). Hashes every map weight
        (a few milliseconds): computed again only when
        :meth:`map_weights_state` has changed."""
        state = self.map_weights_state()
        memo = self.__dict__.get("_fingerprint_memo")
        if memo is None or memo[0] != state:
            digest = hashlib.blake2b(digest_size=16)
            for module in self._map_modules():
                for group in (module._parameters, module._buffers):
                    for t in group.values():
                        if t is not None:
                            value = t.detach().to("cpu", torch.bfloat16) if t.is_floating_point() else t.cpu()
                            digest.update(value.contiguous().view(torch.uint8).numpy().tobytes())
            memo = self.__dict__["_fingerprint_memo"] = (state, digest.hexdigest())
        return memo[1]

    @torch.no_grad()
    def cache_map(self, lane_graph: HeteroData) -> MapCache:
        r"""Everything the forward computes from the map alone, for
        inference on every scene whose lane graph is ``lane_graph`` (in any
        frame): the lane-graph encoder's output (:meth:`encode_map`) and, for
        each HMP layer of the scene encoder and of the goal decoder, the
        edge terms of the lane-lane relations (their PairPose embeddings
        projected by the layer's edge weights). Pass the result as
        ``cache`` to :meth:`forward`; the forecasts equal those
        without it up to float rounding. Computed without autograd: for
        training, pass ``map_embedding=cache.embedding`` instead (a frozen
        lane encoder). The cache is valid while the model's map weights
        keep their state (:meth:`map_weights_state`; see :class:`MapCache`);
        it also records their digest (:meth:`map_weights_fingerprint`) for
        :meth:`MapCache.save`."""
        pose = lane_graph["lane"].pose
        ei = {e: lane_graph[e].edge_index for e in LANE_EDGE_TYPES if e in lane_graph.edge_types}
        edge_terms = {}
        for name, stage in (("scene", self.scene_encoder), ("decoder", self.decoder)):
            terms = stage.map_edge_terms(pose, ei)
            if terms is not None:
                edge_terms[name] = terms
        return MapCache(
            self.encode_map(lane_graph), ei, edge_terms, self.map_weights_state(), self.map_weights_fingerprint()
        )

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

    def _encode(
        self, data: HeteroData, cache: Optional[MapCache], map_embedding: Optional[Tensor]
    ) -> Tuple[Tensor, Dict[str, Tensor], Tensor]:
        """The stages forward and loss share: predicted agents, the scene
        encoder's embeddings and the prediction frames."""
        self._check_horizon(data)
        agent = data["agent"]
        if checking_values():  # its scene ids would be guarded by torch.compile
            check_features(agent.x, "data['agent'].x", agent.get("batch"), getattr(data, "scenario_id", None))
        agent_index = self.predicted_agents(data)
        x_dict = self._encode_scene(data, cache, map_embedding)
        frame = self.inputs.frames(data["agent"].pose[agent_index])
        return agent_index, x_dict, frame

    def forward(
        self, data: HeteroData, cache: Optional[MapCache] = None, map_embedding: Optional[Tensor] = None
    ) -> Forecast:
        r"""Forecasts ``K`` trajectories (scene frame) with probabilities for
        every agent with ``data['agent'].predict``.

        Args:
            data (HeteroData): A scene or a batch of scenes.
            cache (MapCache, optional): The scene's map cache from
                :meth:`cache_map`: the lane encoder and the lane-lane edge
                terms are skipped. Raises a :class:`ValueError` when it was
                computed for another lane graph or with other map weights.
            map_embedding (Tensor, optional): The scene's lane-graph
                encoding from :meth:`encode_map` (the lane encoder is
                skipped).

        Raises a :class:`ValueError` when the scene's targets ``y`` have
        another number of steps than ``num_future_steps``."""
        cache, map_embedding = _map_inputs(cache, map_embedding)
        agent_index, x_dict, frame = self._encode(data, cache, map_embedding)
        traj_local, prob = self.decoder.forecast(data, x_dict, agent_index, frame, _edge_terms(cache, "decoder"))
        traj = to_global(traj_local, frame[:, None, None])
        batch = data["agent"].batch[agent_index] if "batch" in data["agent"] else None
        return Forecast(traj, prob, agent_index, batch)

    def loss(self, data: HeteroData, map_embedding: Optional[Tensor] = None) -> Dict[str, Tensor]:
        r"""The training objective on a scene batch with targets: focal goal
        classification, Huber goal offset (node frame) and Huber waypoints
        (agent frame) with teacher forcing; weights 1.0 each (ablation M2:
        winner-takes-all Huber on the closest mode + cross-entropy on its
        score). Returns the parts and ``"total"``. Runs the stages of
        :meth:`forward`. ``map_embedding``: as in :meth:`forward`, a tensor
        only (a frozen lane encoder)."""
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
        agent_index, x_dict, frame = self._encode(data, None, map_embedding)
        target = to_local(agent.y[agent_index], frame[:, None])
        valid = agent.y_valid[agent_index]
        supervise = agent.supervise[agent_index]
        return self.decoder.loss(data, x_dict, agent_index, frame, target, valid, supervise, self.criterion)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in asdict(self.config).items())


def _map_inputs(cache, map_embedding) -> Tuple[Optional[MapCache], Optional[Tensor]]:
    """The one map input of forward and encode_scene, type-checked."""
    if map_embedding is not None and not isinstance(map_embedding, Tensor):
        raise TypeError(
            f"map_embedding= takes a lane embedding tensor from encode_map, got {type(map_embedding).__name__}: "
            f"pass a MapCache from cache_map as cache="
        )
    if cache is not None:
        if not isinstance(cache, MapCache):
            raise TypeError(
                f"cache= takes a MapCache from cache_map, got {type(cache).__name__}: "
                f"pass a lane embedding tensor as map_embedding="
            )
        if map_embedding is not None:
            raise ValueError("pass either cache= or map_embedding=, not both (the cache holds the embedding)")
    return cache, map_embedding


def _edge_terms(cache: Optional[MapCache], stage: str):
    """The cached per-layer edge terms of one stage, or None."""
    return None if cache is None else cache.edge_terms.get(stage)
