"""GoRela is assembled from its paper stages: each ablation is a stage swapped in, forward and loss run the
same stages, the decoder graph is built once a call, and checkpoints with the former parameter names load."""

import dataclasses
import re

import pytest
import torch

import pyg_gorela.models.goal_decoder as goal_decoder_module
import pyg_gorela.models.input_frame as input_frame_module
from pyg_gorela.models import GATv2Stack, GoRela, HMPStack
from pyg_gorela.models.gorela import INFERENCE_OPTIONS
from pyg_gorela.models.goal_based_decoder import GoalBasedDecoder
from pyg_gorela.models.goal_sampler import GreedyGoalSampler, TopKGoalSampler
from pyg_gorela.models.input_frame import GlobalFrameInputs, RelativeInputs
from pyg_gorela.models.mlp_decoder import MLPDecoder
from pyg_gorela.models.scene_encoder import NoSceneEncoder, SceneEncoder


def test_each_ablation_is_a_stage_swapped_in(small):
    stages = {name: GoRela.variant(name, **small) for name in ("gorela", "gatv2", "m1", "m2", "m3", "m4")}
    gorela = stages["gorela"]
    assert isinstance(gorela.inputs, RelativeInputs)
    assert isinstance(gorela.scene_encoder, SceneEncoder)
    assert isinstance(gorela.decoder, GoalBasedDecoder)
    assert isinstance(gorela.decoder.sampler, GreedyGoalSampler)
    assert isinstance(gorela.scene_encoder.stack, HMPStack)
    assert isinstance(stages["gatv2"].scene_encoder.stack, GATv2Stack)
    assert isinstance(stages["gatv2"].decoder.goal_decoder.stack, GATv2Stack)
    assert isinstance(stages["gatv2"].lane_encoder.stack, HMPStack)
    assert isinstance(stages["m1"].scene_encoder, NoSceneEncoder)
    assert list(stages["m1"].scene_encoder.parameters()) == []
    assert isinstance(stages["m2"].decoder, MLPDecoder)
    assert isinstance(stages["m3"].decoder.sampler, TopKGoalSampler)
    m4 = stages["m4"]
    assert isinstance(m4.inputs, GlobalFrameInputs)
    assert m4.lane_encoder.pair_pose is None and m4.scene_encoder.pair_pose is None
    assert m4.decoder.goal_decoder.pair_pose is None


@pytest.mark.parametrize("options", [{"sampler": "topk"}, {"decoder_reach": 3.0}, {"remove_radius": 30.0}])
def test_a_config_assigned_to_a_built_model_reaches_its_stages(scene, small, options):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    built = GoRela(**small, **options).eval()
    built.load_state_dict(model.state_dict())
    with torch.no_grad():
        before = model(scene).trajectories
        model.config = dataclasses.replace(model.config, **options)
        after, expected = model(scene).trajectories, built(scene).trajectories
    # the same forecasts as a model built with the options, and not those of the old ones
    assert torch.equal(after, expected) and not torch.equal(after, before)
    assert set(options) <= set(INFERENCE_OPTIONS)


def test_a_config_that_changes_parameters_is_refused_on_a_built_model(small):
    model = GoRela(**small)
    with pytest.raises(
        ValueError, match=re.escape("GoRela.config: ['hidden_channels'] are fixed when the model is built")
    ):
        model.config = dataclasses.replace(model.config, hidden_channels=2 * small["hidden_channels"])
    assert model.config.hidden_channels == small["hidden_channels"]


@pytest.mark.parametrize("overrides", [{}, {"decoder_reach": 3.0}, {"decoder_radius": 12.0}])
def test_decoder_graph_is_built_once_a_forward_and_a_loss(scene, small, overrides, monkeypatch):
    model = GoRela(**small, **overrides)
    calls = []
    build = goal_decoder_module.build_decoder_graph

    def counted(*args, **kwargs):
        calls.append(1)
        return build(*args, **kwargs)

    monkeypatch.setattr(goal_decoder_module, "build_decoder_graph", counted)
    with torch.no_grad():
        model.eval()(scene)
    assert len(calls) == 1
    model.train().loss(scene)
    assert len(calls) == 2


def test_history_settings_of_a_batch_are_read_once(scene, other_scene, small, monkeypatch):
    from torch_geometric.data import Batch

    batch = Batch.from_data_list([scene, other_scene])
    model = GoRela(**small).eval()
    calls = []
    read = input_frame_module.history_pair_pose_settings

    def counted(data):
        calls.append(1)
        return read(data)

    monkeypatch.setattr(input_frame_module, "history_pair_pose_settings", counted)
    with torch.no_grad():
        model(batch)
        model(batch)
    assert len(calls) == 1
    with torch.no_grad():
        model(Batch.from_data_list([scene, other_scene]))  # another batch object: read again
    assert len(calls) == 2


def test_cache_and_map_embedding_keywords(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    with torch.no_grad():
        cached = model(scene, cache=cache)
        plain = model(scene)
        embedded = model(scene, map_embedding=cache.embedding)
    torch.testing.assert_close(cached.trajectories, plain.trajectories, atol=1e-4, rtol=0)
    torch.testing.assert_close(embedded.trajectories, plain.trajectories, atol=1e-4, rtol=0)
    with pytest.raises(TypeError, match="^cache= takes a MapCache from cache_map, got Tensor: pass a lane embedding"):
        model(scene, cache=cache.embedding)
    with pytest.raises(ValueError, match=re.escape("pass either cache= or map_embedding=, not both")):
        model(scene, cache=cache, map_embedding=cache.embedding)
    message = "^map_embedding= takes a lane embedding tensor from encode_map, got MapCache: pass a MapCache from"
    with pytest.raises(TypeError, match=message):
        model(scene, map_embedding=cache)
    with pytest.raises(TypeError, match=message):
        model.encode_scene(scene, map_embedding=cache)


STALE = "the map cache was computed with other weights"


def test_cache_made_before_an_optimizer_step_is_refused(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    with torch.no_grad():
        model(scene, cache=cache)  # valid until the weights change
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.loss(scene)["total"].backward()
    optimizer.step()
    with pytest.raises(ValueError, match=STALE):
        model(scene, cache=cache)
    with torch.no_grad():
        model(scene, cache=model.cache_map(lane_graph))


def test_cache_made_before_a_load_state_dict_is_refused(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    model.load_state_dict(GoRela(**small).state_dict())
    with pytest.raises(ValueError, match=STALE):
        model(scene, cache=cache)
    # a cache belongs to one model object: another one with the same weights computes its own, the same
    twin = GoRela(**small).eval()
    twin.load_state_dict(model.state_dict())
    with pytest.raises(ValueError, match=STALE):
        twin(scene, cache=model.cache_map(lane_graph))
    with torch.no_grad():
        torch.testing.assert_close(
            twin(scene, cache=twin.cache_map(lane_graph)).trajectories,
            model(scene, cache=model.cache_map(lane_graph)).trajectories,
            atol=0,
            rtol=0,
        )


def test_weights_written_through_data_count_once_announced(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    with torch.no_grad():
        model.lane_encoder.input.bias.data.add_(1.0)  # bypasses the version counter: not seen (the documented rule)
        model(scene, cache=cache)
    model.weights_changed()
    with pytest.raises(ValueError, match=STALE):
        model(scene, cache=cache)


def test_replaced_modules_and_the_map_cache(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    model.lane_encoder = GoRela(**small).lane_encoder  # a stage replaced: seen
    with pytest.raises(ValueError, match=STALE):
        model(scene, cache=cache)
    cache = model.cache_map(lane_graph)
    model.lane_encoder.input = torch.nn.Linear(model.lane_encoder.input.in_features, 32)  # inside a stage: announced
    model.weights_changed()
    with pytest.raises(ValueError, match=STALE):
        model(scene, cache=cache)


def test_goal_decoder_methods_of_m2_name_the_missing_decoder(scene, small):
    model = GoRela.variant("m2", **small).eval()
    agents = model.predicted_agents(scene)
    with torch.no_grad():
        x_dict = model.encode_scene(scene)
    for method, call in (
        ("build_decoder_graph", lambda: model.build_decoder_graph(scene, agents)),
        ("decode_goals", lambda: model.decode_goals(scene, x_dict, agents)),
    ):
        message = (
            f"GoRela.{method}() needs a goal decoder (decoder.goal_decoder) but this model's decoder is "
            f"MLPDecoder (ablation M2: decoder='mlp' forecasts without goals)"
        )
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            call()
    goal = GoRela(**small).eval()
    with torch.no_grad():
        goals = goal.decode_goals(scene, goal.encode_scene(scene), agents)
    assert goals["logits"].shape == (goal.build_decoder_graph(scene, agents).num_copies,)
