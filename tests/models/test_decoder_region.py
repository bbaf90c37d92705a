import copy
import re

import pytest
import torch

from pyg_gorela.models import GoRela, GoRelaConfig, decoder_copy_mask
from pyg_gorela.models.decoder_region import current_speed
from pyg_gorela.testing import se2_invariance_error


def two_lanes():
    """Two parallel lanes along +x, nodes every 5 m (0..100 m), lane 1 at
    y = 4 left of lane 0; successors 1 and 2 hops, left/right links."""
    x = torch.arange(21, dtype=torch.float64) * 5.0
    xy = torch.cat([torch.stack([x, torch.zeros_like(x)], 1), torch.stack([x, torch.full_like(x, 4.0)], 1)])
    n = torch.arange(21)
    succ = {k: torch.cat([torch.stack([n[:-k], n[k:]]), torch.stack([n[:-k], n[k:]]) + 21], 1) for k in (1, 2)}
    edges = {("lane", f"successor_{k}", "lane"): v for k, v in succ.items()}
    edges[("lane", "left", "lane")] = torch.stack([n, n + 21])
    edges[("lane", "right", "lane")] = torch.stack([n + 21, n])
    return xy, edges


def test_reach_keeps_what_can_be_travelled_to():
    xy, edges = two_lanes()
    ptr = torch.tensor([0, 42])
    agent = torch.tensor([[20.0, 0.0]], dtype=torch.float64)
    keep = decoder_copy_mask(
        xy, ptr, agent, torch.tensor([0]), edges, reach=torch.tensor([30.0], dtype=torch.float64), margin=10.0
    )
    kept = set(keep.nonzero().view(-1).tolist())
    # own lane: the start nodes within the 10 m margin (x = 10..30), then up
    # to 30 m of travel ahead (x = 50); nothing further behind
    own = {k for k in range(21) if 10 <= 5 * k <= 50}
    # left lane (4 m aside): x = 45 is 4 + 25 m of travel away; x = 10 is a
    # lane change (4 m) from the start node x = 10 (10 m); x = 5 is not
    left = {21 + k for k in range(21) if 10 <= 5 * k <= 45}
    assert kept == own | left
    # the radius alone is a disk; both together intersect
    disk = decoder_copy_mask(xy, ptr, agent, torch.tensor([0]), edges, radius=12.0)
    assert set(disk.nonzero().view(-1).tolist()) == {i for i in range(42) if (xy[i] - agent[0]).norm() <= 12.0}
    both = decoder_copy_mask(xy, ptr, agent, torch.tensor([0]), edges, radius=12.0, reach=torch.tensor([30.0]).double())
    assert torch.equal(both, disk & keep)


def test_reach_is_per_scene_in_a_batch_and_never_empty():
    xy, edges = two_lanes()
    # two copies of the map as two scenes; agent 0 in scene 1, agent 1 far
    # off the map in scene 0 (only its nearest node survives)
    xy2 = torch.cat([xy, xy])
    edges2 = {e: torch.cat([v, v + 42], 1) for e, v in edges.items()}
    ptr = torch.tensor([0, 42, 84])
    agents = torch.tensor([[20.0, 0.0], [500.0, 500.0]], dtype=torch.float64)
    keep = decoder_copy_mask(xy2, ptr, agents, torch.tensor([1, 0]), edges2, reach=torch.tensor([30.0, 30.0]).double())
    single = decoder_copy_mask(
        xy, torch.tensor([0, 42]), agents[:1], torch.tensor([0]), edges, reach=torch.tensor([30.0]).double()
    )
    assert torch.equal(keep[:42], single)
    assert keep[42:].sum() == 1 and keep[42 + 41]  # nearest: (100, 4)


def test_gorela_with_reach_is_invariant_and_smaller(scene, small):
    torch.manual_seed(0)
    full = GoRela(**small).eval()
    model = GoRela(**small, decoder_reach=3.0).eval()
    model.load_state_dict(full.state_dict())
    agents = model.predicted_agents(scene)
    n_full = full.build_decoder_graph(scene, agents).num_copies
    n_reach = model.build_decoder_graph(scene, agents).num_copies
    assert 0 < n_reach < n_full
    out = model(scene)
    assert torch.isfinite(out.trajectories).all()
    assert se2_invariance_error(model, scene, transforms=[(2.0, (3000.0, -700.0))]) < 1e-3
    speed = current_speed(scene["agent"].velocity)
    assert speed.shape == (scene["agent"].num_nodes,) and (speed > 0).any()


def test_bad_region_configuration():
    with pytest.raises(ValueError, match="decoder_reach must be > 0"):
        GoRelaConfig(decoder_reach=0.0)
    with pytest.raises(ValueError, match="decoder_radius must be > 0"):
        GoRelaConfig(decoder_radius=-1.0)
    with pytest.raises(ValueError, match="decoder_reach_accel must be >= 0"):
        GoRelaConfig(decoder_reach_accel=-1.0)
    with pytest.raises(
        ValueError, match=r"'velocity' must be \[A, 2\] \(data\['agent'\]\.velocity\), got \[3, 5, 40\]"
    ):
        current_speed(torch.zeros(3, 5, 40))


def test_decoder_graph_matches_a_loop_reference():
    from pyg_gorela.models.decoder_graph import build_decoder_graph

    gen = torch.Generator().manual_seed(0)
    lane_ptr = torch.tensor([0, 7, 12, 20])
    agent_scene = torch.tensor([2, 0, 0, 1, 2])
    relations = {}
    for r in ("a", "b", "c"):
        parts = []
        for s in range(3):
            lo, hi = int(lane_ptr[s]), int(lane_ptr[s + 1])
            parts.append(torch.randint(lo, hi, (2, int(torch.randint(0, 9, (1,), generator=gen))), generator=gen))
        relations[("lane", r, "lane")] = torch.cat(parts, 1)
    copies = [(p, n) for p, s in enumerate(agent_scene.tolist()) for n in range(int(lane_ptr[s]), int(lane_ptr[s + 1]))]
    for keep in (None, torch.rand(len(copies), generator=gen) > 0.3):
        graph = build_decoder_graph(lane_ptr, agent_scene, relations, keep)
        kept = [c for i, c in enumerate(copies) if keep is None or keep[i]]
        new_id = {c: i for i, c in enumerate(kept)}
        assert graph.lane.tolist() == [n for _, n in kept]
        assert graph.owner.tolist() == [p for p, _ in kept]
        for r, ei in relations.items():
            want = []  # (agent, destination lane node or 0, scene edge, copy edge)
            for p, s in enumerate(agent_scene.tolist()):
                for e in range(ei.size(1)):
                    u, v = ei[:, e].tolist()
                    if lane_ptr[s] <= u < lane_ptr[s + 1] and (p, u) in new_id and (p, v) in new_id:
                        # full copies: by agent, scene edge; kept ones: by
                        # agent, destination lane node, scene edge
                        want.append((p, 0 if keep is None else v, e, [new_id[(p, u)], new_id[(p, v)]]))
            want.sort(key=lambda w: w[:3])
            assert graph.edge_index_dict[r].t().tolist() == [w[3] for w in want], r
            assert graph.edge_id_dict[r].tolist() == [w[2] for w in want], r


def _with_agent(scene, **values):
    out = copy.copy(scene)
    for key, value in values.items():
        out["agent"][key] = value
    return out


def test_reach_region_reads_agent_velocity_not_history_columns(scene, small):
    model = GoRela(**small, decoder_reach=3.0).eval()
    agents = model.predicted_agents(scene)
    copies = model.build_decoder_graph(scene, agents).lane
    # every column of agent.x garbled: the region does not change
    garbled = _with_agent(scene, x=torch.full_like(scene["agent"].x, 1e3))
    assert torch.equal(model.build_decoder_graph(garbled, agents).lane, copies)
    # agent.velocity zeroed: the region shrinks to what a standing agent reaches
    standing = _with_agent(scene, velocity=torch.zeros_like(scene["agent"].velocity))
    assert model.build_decoder_graph(standing, agents).num_copies < copies.numel()


def test_reach_region_of_a_scene_without_velocity_is_refused(scene, small):
    model = GoRela(**small, decoder_reach=3.0).eval()
    agents = model.predicted_agents(scene)
    without = copy.copy(scene)
    del without["agent"].velocity
    message = "data['agent'] has no 'velocity' (decoder_reach needs it): build the scenes with build_scene_graph"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        model.build_decoder_graph(without, agents)
    # full copies and a radius do not read it
    for kwargs in ({}, {"decoder_radius": 12.0}):
        GoRela(**small, **kwargs).eval().build_decoder_graph(without, agents)
