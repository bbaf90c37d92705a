import pytest
import torch
from torch_geometric.data import Batch
from torch_geometric.testing import withDevice

from pyg_gorela.models import GoRela, GoRelaConfig
from pyg_gorela.models.decoder_graph import build_decoder_graph
from pyg_gorela.models.gorela import LANE_EDGE_TYPES, VARIANTS
from pyg_gorela.nn import PairPose, pair_pose_dim
from pyg_gorela.testing import assert_se2_invariant, se2_invariance_error


@pytest.fixture(scope="module")
def av2_scene(av2_scenario_dir):
    from pyg_gorela.datasets.argoverse2 import build_av2_scene

    return build_av2_scene(av2_scenario_dir)


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_variant_forwards_and_trains(name, scene, small):
    torch.manual_seed(0)
    model = GoRela.variant(name, **small)
    out = model(scene)
    num_pred = int(scene["agent"].predict.sum())
    assert out.trajectories.shape == (num_pred, 6, 30, 2)
    assert torch.allclose(out.probabilities.sum(-1), torch.ones(num_pred), atol=1e-5)
    assert torch.equal(out.agent_index, scene["agent"].predict.nonzero().view(-1))
    losses = model.loss(scene)
    assert set(losses) == {"goal_cls", "goal_reg", "traj", "total"}
    assert torch.isfinite(losses["total"])
    losses["total"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.history_encoder.parameters())


@withDevice
def test_every_variant_on_device(device, scene, small):
    # What a GPU user runs; on a CPU-only machine this is the CPU. Every
    # tensor a forward or loss creates must follow the inputs' device.
    scene = scene.to(device)
    for name in sorted(VARIANTS):
        torch.manual_seed(0)
        model = GoRela.variant(name, **small).to(device)
        out = model(scene)
        for value in (out.trajectories, out.probabilities, out.agent_index):
            assert value.device.type == torch.device(device).type
        model.loss(scene)["total"].backward()
    model = GoRela(decoder_reach=6.0, **small).to(device).eval()
    cache = model.cache_map(scene)
    with torch.no_grad():
        assert torch.allclose(model(scene, cache=cache).trajectories, model(scene).trajectories, atol=1e-3)


@pytest.mark.parametrize("kwargs", [{}, {"decoder_reach": 6.0}])
def test_a_scene_without_agents_to_predict(scene, small, kwargs):
    # e.g. a batch whose scenes score no agent: empty forecasts, a zero loss
    # that still reaches the graph (so that DDP's backward runs everywhere)
    idle = scene.clone()
    idle["agent"].predict = torch.zeros_like(idle["agent"].predict)
    for name in sorted(VARIANTS):
        torch.manual_seed(0)
        model = GoRela.variant(name, **small, **kwargs)
        out = model(idle)
        assert out.trajectories.shape == (0, 6, 30, 2)
        assert out.probabilities.shape == (0, 6)
        losses = model.loss(idle)
        assert losses["total"].item() == 0.0 and losses["total"].requires_grad
        losses["total"].backward()


def test_gradients_reach_every_parameter(scene, small):
    torch.manual_seed(0)
    model = GoRela(**small)
    model.loss(scene)["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing


def test_overfits_a_scene(scene, small):
    torch.manual_seed(0)
    model = GoRela(**small)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        optimizer.zero_grad()
        loss = model.loss(scene)["total"]
        loss.backward()
        optimizer.step()
        first = first if first is not None else loss.item()
    assert loss.item() < 0.3 * first


def test_invariant_on_synthetic_scene_and_m4_is_not(scene, small):
    torch.manual_seed(0)
    for name in ("gorela", "gatv2", "heat", "m1", "m2", "m3"):
        model = GoRela.variant(name, **small).eval()
        assert_se2_invariant(model, scene, atol=1e-3)
    m4 = GoRela.variant("m4", **small).eval()
    with pytest.raises(AssertionError, match="not SE\\(2\\) invariant"):
        assert_se2_invariant(m4, scene, atol=1e-3)


def test_cartesian_pair_pose_is_invariant_and_reaches_the_forecast(scene, small):
    torch.manual_seed(0)
    model = GoRela(pair_pose_displacement="polar+cartesian", **small).eval()
    assert model.scene_encoder.pair_pose.encoder.displacement == "polar+cartesian"
    assert_se2_invariant(model, scene, atol=1e-3)
    # the extra terms are inputs of the edge MLPs: other weights for them give other forecasts
    with torch.no_grad():
        before = model(scene).trajectories
        for m in model.modules():
            if isinstance(m, PairPose):
                m.mlp.lins[0].weight[:, pair_pose_dim(m.num_freqs) :] += 0.5
        assert (model(scene).trajectories - before).abs().max() > 1e-3
    # the history inputs are the paper's either way: the same scenes serve both
    assert model.inputs.history_channels == GoRela(**small).inputs.history_channels
    with pytest.raises(ValueError, match="pair_pose_displacement must be one of"):
        GoRelaConfig(pair_pose_displacement="cartesian")


def test_invariant_on_real_av2_scenario_in_float32(av2_scene):
    torch.manual_seed(0)
    model = GoRela(hidden_channels=64, num_lane_layers=2, num_scene_layers=2, num_decoder_layers=2).eval()
    error = assert_se2_invariant(model, av2_scene, atol=1e-3)
    assert error < 1e-3
    m4 = GoRela.variant("m4", hidden_channels=64, num_lane_layers=2, num_scene_layers=2, num_decoder_layers=2).eval()
    assert se2_invariance_error(m4, av2_scene) > 0.05


def test_map_cache_gives_identical_predictions(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    with torch.no_grad():
        # Encoded once from the map-frame lane graph (float64 poses) ...
        cache = model.encode_map(lane_graph)
        assert torch.allclose(cache, model.encode_map(scene), atol=1e-5)
        # ... saved, loaded and reused by the forward.
        buffer = __import__("io").BytesIO()
        torch.save(cache, buffer)
        buffer.seek(0)
        loaded = torch.load(buffer)
        a = model(scene)
        b = model(scene, map_embedding=loaded)
    assert torch.allclose(a.trajectories, b.trajectories, atol=1e-4)
    assert torch.allclose(a.probabilities, b.probabilities, atol=1e-5)
    with pytest.raises(ValueError, match="map_embedding must have shape"):
        model(scene, map_embedding=cache[:-1])


def test_batch_equals_scenes_one_by_one(scene, other_scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    batch = Batch.from_data_list([scene, other_scene])
    with torch.no_grad():
        joint = model(batch)
        alone = [model(scene), model(other_scene)]
    expected = torch.cat([f.trajectories for f in alone])
    assert torch.allclose(joint.trajectories, expected, atol=1e-4)
    assert joint.batch.tolist() == [0] * alone[0].num_agents + [1] * alone[1].num_agents
    # Losses also batch: the mean over agents of both scenes.
    assert torch.isfinite(model.loss(batch)["total"])


def test_decoder_graph_copies_the_map_per_agent(scene):
    lane_ptr = torch.tensor([0, 5, 9])  # scene 0: 5 lanes, scene 1: 4 lanes
    chain = torch.tensor([[0, 1, 2, 3, 5, 6, 7], [1, 2, 3, 4, 6, 7, 8]])
    graph = build_decoder_graph(lane_ptr, torch.tensor([0, 1, 0]), {LANE_EDGE_TYPES[0]: chain})
    assert graph.lane.tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, 0, 1, 2, 3, 4]
    assert graph.owner.tolist() == [0] * 5 + [1] * 4 + [2] * 5
    copied = graph.edge_index_dict[LANE_EDGE_TYPES[0]]
    # Every copied edge joins copies of the scene edge it comes from.
    src = chain[:, graph.edge_id_dict[LANE_EDGE_TYPES[0]]]
    assert torch.equal(graph.lane[copied], src)
    assert torch.equal(graph.owner[copied[0]], graph.owner[copied[1]])
    assert copied.size(1) == 4 + 3 + 4
    a2l = graph.edge_index_dict[("agent", "to_lane", "lane")]
    assert torch.equal(a2l[0], graph.owner) and a2l.size(1) == 14
    # Restricted copies keep only the masked nodes and the edges among them.
    keep = torch.ones(14, dtype=torch.bool)
    keep[[2, 11]] = False
    small = build_decoder_graph(lane_ptr, torch.tensor([0, 1, 0]), {LANE_EDGE_TYPES[0]: chain}, keep)
    assert small.num_copies == 12
    assert small.edge_index_dict[LANE_EDGE_TYPES[0]].size(1) == 11 - 4


def test_full_copies_share_the_first_layers_lane_messages(scene, other_scene, small):
    # The faithful decoder's first layer takes its lane-lane maxima once per
    # lane node (row_edge_index_dict); a radius keeping every node goes
    # through the copies' own edges. Same forecasts, losses and gradients.
    batch = Batch.from_data_list([scene, other_scene])
    torch.manual_seed(0)
    full = GoRela(**small).double()
    kept = GoRela(decoder_radius=1e9, **small).double()
    kept.load_state_dict(full.state_dict())
    with torch.no_grad():
        a, b = full(batch), kept(batch)
    torch.testing.assert_close(a.trajectories, b.trajectories, atol=1e-9, rtol=0)
    torch.testing.assert_close(a.probabilities, b.probabilities, atol=1e-12, rtol=0)
    la, lb = full.loss(batch)["total"], kept.loss(batch)["total"]
    torch.testing.assert_close(la, lb, atol=1e-12, rtol=0)
    la.backward()
    lb.backward()
    for (name, p), q in zip(full.named_parameters(), kept.parameters()):
        if p.grad is not None or q.grad is not None:
            torch.testing.assert_close(p.grad, q.grad, atol=1e-10, rtol=0, msg=name)


def test_restricted_decoder_runs(scene, small):
    torch.manual_seed(0)
    model = GoRela(**small, decoder_radius=30.0).eval()
    out = model(scene)
    assert torch.isfinite(out.trajectories).all()


def test_bad_configuration_and_inputs(scene, small):
    with pytest.raises(ValueError, match="unknown variant"):
        GoRela.variant("m5")
    with pytest.raises(ValueError, match="layer must be one of"):
        GoRelaConfig(layer="gcn")
    with pytest.raises(ValueError, match="num_modes must be >= 1"):
        GoRelaConfig(num_modes=0)
    unlabeled = scene.clone()
    del unlabeled["agent"].y
    with pytest.raises(ValueError, match="has no 'y'"):
        GoRela(**small).loss(unlabeled)
