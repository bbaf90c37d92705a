import io

import pytest
import torch
from torch_geometric.data import Batch

from pyg_gorela.models import GoRela, MapCache


def assert_same_forecast(a, b, atol=1e-4):
    torch.testing.assert_close(a.trajectories, b.trajectories, atol=atol, rtol=0)
    torch.testing.assert_close(a.probabilities, b.probabilities, atol=1e-5, rtol=0)


@pytest.mark.parametrize("kwargs", [{}, {"decoder_reach": 6.0}])
def test_map_cache_gives_the_forecast_without_it(lane_graph, scene, kwargs, small):
    torch.manual_seed(0)
    model = GoRela(**small, **kwargs).eval()
    with torch.no_grad():
        # Computed from the map-frame lane graph (float64 poses), used on a
        # scene in its own frame.
        cache = model.cache_map(lane_graph)
        expected = model(scene)
        out = model(scene, cache=cache)
    assert_same_forecast(out, expected)
    assert sorted(cache.edge_terms) == ["decoder", "scene"]
    assert repr(cache) == (
        f"MapCache(lane_nodes={lane_graph['lane'].num_nodes}"
        f", relations=13, layers={{'scene': 2, 'decoder': "
        f"2}}, dtype=torch.float32)"
    )
    layers = cache.edge_terms["scene"]
    assert len(layers) == small["num_scene_layers"]
    for edge_type, term in layers[0].items():
        assert term.shape == (lane_graph[edge_type].num_edges, 32)
    torch.testing.assert_close(cache.embedding, model.encode_map(lane_graph))


def test_map_cache_terms_are_the_forward_terms(scene, small):
    # Bit for bit in float64 with the cache computed on the scene itself:
    # the cache changes where the terms are computed, not what they are.
    torch.manual_seed(0)
    model = GoRela(**small).double().eval()
    with torch.no_grad():
        cache = model.cache_map(scene)
        assert_same_forecast(model(scene, cache=cache), model(scene), atol=1e-9)


def test_map_cache_save_load_and_to(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    with torch.no_grad():
        cache = model.cache_map(lane_graph)
        buffer = io.BytesIO()
        cache.save(buffer)
        buffer.seek(0)
        loaded = MapCache.load(buffer)  # weights_only
        assert_same_forecast(model(scene, cache=loaded), model(scene, cache=cache), atol=0)
        double = cache.to(dtype=torch.float64)
        assert double.embedding.dtype == torch.float64
        assert double.edge_terms["decoder"][1][("lane", "left", "lane")].dtype == torch.float64
        assert double.edge_index_dict[("lane", "left", "lane")].dtype == torch.long


def test_map_cache_load_names_a_file_that_is_not_a_cache(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(
        ValueError,
        match=r"garbage.pt is not a MapCache file "
        r"\(torch.load failed",
    ):
        MapCache.load(garbage)
    other = tmp_path / "weights.pt"
    torch.save({"embedding": torch.zeros(2, 3)}, other)
    with pytest.raises(
        ValueError,
        match=r"weights.pt is not a MapCache file "
        r"written by MapCache.save: it lacks \['edge_index_dict', "
        r"'edge_terms'\]",
    ):
        MapCache.load(other)
    with pytest.raises(FileNotFoundError):
        MapCache.load(tmp_path / "missing.pt")


STALE = "the map cache was computed with other weights"


def test_map_cache_is_tied_to_the_weights(lane_graph, scene, small, tmp_path):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    path = tmp_path / "cache.pt"
    cache.save(path)
    # other weights (another model): refused
    other = GoRela(**small).eval()
    with pytest.raises(ValueError, match=STALE):
        other(scene, cache=cache)
    # weights the cache does not depend on may change
    with torch.no_grad():
        for p in model.decoder.completion.parameters():
            p.add_(1.0)
        model(scene, cache=cache)
    # a saved cache keeps the digest of its weights' values: another model refuses it, the same weights
    # (here a fresh copy, as in another process) take it and bind their state to it
    loaded = MapCache.load(path)
    assert loaded.weights_state is None and loaded.weights_fingerprint == cache.weights_fingerprint
    with pytest.raises(ValueError, match=STALE):
        other(scene, cache=MapCache.load(path))
    twin = GoRela(**small).eval()
    twin.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert torch.equal(twin(scene, cache=loaded).trajectories, model(scene, cache=cache).trajectories)
    assert loaded.weights_state == twin.map_weights_state()
    with torch.no_grad():
        for p in twin.lane_encoder.parameters():
            p.add_(1.0)
    with pytest.raises(ValueError, match=STALE):
        twin(scene, cache=loaded)
    # a cache built by hand records nothing and is not checked, saved and loaded neither
    by_hand = MapCache(cache.embedding, cache.edge_index_dict, cache.edge_terms)
    by_hand.save(tmp_path / "by_hand.pt")
    with torch.no_grad():
        other(scene, cache=by_hand)
        other(scene, cache=MapCache.load(tmp_path / "by_hand.pt"))
    with pytest.raises(ValueError, match="computed with the same weights"):
        MapCache.cat([cache, other.cache_map(lane_graph)])


def _write_in_place(model):
    with torch.no_grad():
        model.lane_encoder.input.bias.add_(1.0)


def _load_other_weights(model):
    model.load_state_dict(GoRela(model.config).state_dict())


def _optimizer_step(model, scene):
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-3)
    model.loss(scene)["total"].backward()
    optimizer.step()


@pytest.mark.parametrize(
    "change",
    [
        pytest.param(lambda model, scene: _write_in_place(model), id="in-place write"),
        pytest.param(lambda model, scene: _load_other_weights(model), id="load_state_dict"),
        pytest.param(lambda model, scene: model.load_state_dict(model.state_dict()), id="load_same_state_dict"),
        pytest.param(_optimizer_step, id="optimizer step"),
        pytest.param(lambda model, scene: model.to(torch.float64), id="to float64"),
        pytest.param(lambda model, scene: model.to(torch.bfloat16).to(torch.float32), id="bfloat16 and back"),
        pytest.param(lambda model, scene: model.weights_changed(), id="weights_changed"),
    ],
)
def test_map_cache_goes_stale_when_the_map_weights_change(change, lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    change(model, scene)
    with pytest.raises(ValueError, match=STALE):
        model(scene, cache=cache)
    with torch.no_grad():  # a cache computed again is valid
        model(scene, cache=model.cache_map(lane_graph))


def test_map_cache_stays_valid_while_nothing_changed(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    state = model.map_weights_state()
    with torch.no_grad():
        model(scene)
        model(scene, cache=cache)
    model.loss(scene)["total"].backward()  # gradients are not weights
    model.to("cpu").to(torch.float32).train().eval()  # moves and casts to what it is already
    model.zero_grad()
    assert model.map_weights_state() == state
    with torch.no_grad():
        model(scene, cache=cache)


def test_a_fused_optimizer_step_is_announced_with_weights_changed(lane_graph, scene, small):
    # torch 2.13's fused optimizers write the weights without raising their version counter (the documented gap)
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    before = model.lane_encoder.input.weight.detach().clone()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, fused=True)
    model.loss(scene)["total"].backward()
    optimizer.step()
    assert not torch.equal(model.lane_encoder.input.weight, before)
    model.weights_changed()
    with pytest.raises(ValueError, match=STALE):
        model(scene, cache=cache)


def test_map_cache_of_a_batch(scene, other_scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    batch = Batch.from_data_list([scene, other_scene])
    with torch.no_grad():
        cache = MapCache.cat([model.cache_map(scene), model.cache_map(other_scene)])
        assert_same_forecast(model(batch, cache=cache), model(batch))


@pytest.mark.parametrize("name", ["gatv2", "m4"])
def test_map_cache_of_models_without_hmp_edge_terms(name, scene, small):
    # The baselines' layers and M4 (no edge attributes) cache the lane
    # embedding only.
    torch.manual_seed(0)
    model = GoRela.variant(name, **small).eval()
    with torch.no_grad():
        cache = model.cache_map(scene)
        assert cache.edge_terms == {}
        assert_same_forecast(model(scene, cache=cache), model(scene))


def test_map_cache_rejects_another_lane_graph(lane_graph, scene, small):
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    cache = model.cache_map(lane_graph)
    rel = ("lane", "successor_1", "lane")
    moved = scene.clone()
    moved[rel].edge_index = moved[rel].edge_index.flip(1)
    with pytest.raises(
        ValueError,
        match=r"computed for another lane graph: "
        r"the edges of relation \('lane', 'successor_1', "
        r"'lane'\) differ",
    ):
        model(moved, cache=cache)
    missing = scene.clone()
    del missing[rel]
    with pytest.raises(ValueError, match="computed for the lane relations"):
        model(missing, cache=cache)
    fewer = MapCache(cache.embedding[:-1], cache.edge_index_dict, cache.edge_terms)
    with pytest.raises(
        ValueError,
        match=f"the map cache holds "
        f"{scene['lane'].num_nodes - 1} lane nodes but the "
        f"scene has {scene['lane'].num_nodes}",
    ):
        model(scene, cache=fewer)
    elsewhere = MapCache(cache.embedding.to("meta"), cache.edge_index_dict, cache.edge_terms)
    with pytest.raises(ValueError, match="the map cache is on meta but the scene on cpu: use cache.to\\('cpu'\\)"):
        model(scene, cache=elsewhere)
    with pytest.raises(TypeError, match="pass cache.embedding"):
        model.loss(scene, map_embedding=cache)
    with pytest.raises(ValueError, match="at least one cache"):
        MapCache.cat([])
    m1 = GoRela.variant("m1", **small).cache_map(lane_graph)
    with pytest.raises(ValueError, match="their relations or layers differ"):
        MapCache.cat([cache, m1])


def test_stack_edge_terms_and_shared_inputs(scene):
    from pyg_gorela.models import SharedInputs, graph_stack
    from pyg_gorela.models.gorela import LANE_EDGE_TYPES

    torch.manual_seed(0)
    hmp = graph_stack("hmp", 8, LANE_EDGE_TYPES, 2, edge_dim=4)
    attr = {e: torch.randn(scene[e].num_edges, 4) for e in LANE_EDGE_TYPES}
    terms = hmp.edge_terms(attr)
    assert len(terms) == 2 and terms[1][LANE_EDGE_TYPES[0]].shape == (scene[LANE_EDGE_TYPES[0]].num_edges, 8)
    x = {"lane": torch.randn(scene["lane"].num_nodes, 8)}
    ei = {e: scene[e].edge_index for e in LANE_EDGE_TYPES}
    cached = hmp(x, ei, shared=SharedInputs(edge_terms=terms))["lane"]
    torch.testing.assert_close(cached, hmp(x, ei, attr)["lane"], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="the edge terms have 1 entries for 2 layers"):
        hmp(x, ei, shared=SharedInputs(edge_terms=terms[:1]))
    # attention has no edge terms: no map cache of them, and given some it says why
    gat = graph_stack("gatv2", 8, LANE_EDGE_TYPES, 2, edge_dim=4)
    assert not hasattr(gat, "edge_terms")
    with pytest.raises(ValueError, match="edge terms are HMP's message terms"):
        gat(x, ei, attr, SharedInputs(edge_terms=terms))
    # copies and shared geometry: the same numbers as the expanded graph, for HMP and attention alike
    rows = torch.tensor([2, 0, 2, 1])
    first = LANE_EDGE_TYPES[0]
    copy_ei = {first: torch.tensor([[0, 1, 3], [1, 2, 0]])}
    attr_rows = {first: torch.tensor([0, 3, 3])}
    shared = SharedInputs(x_index={"lane": rows}, edge_attr_index=attr_rows)
    for stack in (hmp, gat):
        plain_x, plain_attr = shared.expand(x, {first: attr[first]})
        assert plain_x["lane"].shape == (4, 8) and plain_attr[first].shape == (3, 4)
        torch.testing.assert_close(
            stack(x, copy_ei, {first: attr[first]}, shared)["lane"],
            stack(plain_x, copy_ei, plain_attr)["lane"],
            atol=1e-5,
            rtol=0,
        )


def test_a_one_map_cache_with_a_batch_names_map_cache_cat(lane_graph, scene, other_scene, small):
    # What the user did: the cache of the map passed with a batch of two scenes on it.
    torch.manual_seed(0)
    model = GoRela(**small).eval()
    batch = Batch.from_data_list([scene, other_scene])
    with torch.no_grad():
        cache = model.cache_map(lane_graph)
        with pytest.raises(ValueError, match=r"a batch needs the caches of its scenes' maps joined in batch order, "):
            model(batch, cache=cache)
        with pytest.raises(ValueError, match=r"MapCache.cat\(\[cache of scene 0, cache of scene 1, \.\.\.\]\)"):
            model(batch, cache=cache)
        assert_same_forecast(model(batch, cache=MapCache.cat([cache, cache])), model(batch))
