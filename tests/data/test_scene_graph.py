import math

import numpy as np
import pytest
import torch
from torch_geometric.loader import DataLoader

from pyg_gorela.data import (
    agent_history_features,
    build_lane_graph,
    build_scene_graph,
    global_goal_node,
    history_feature_columns,
    history_feature_dim,
)
from pyg_gorela.nn.pair_pose import pair_pose_features

D = 4 + 2 * 16  # PairPose width


def scene(cmap, tracks, **kw):
    return build_scene_graph(build_lane_graph(cmap), tracks, scenario_id="toy", **kw)


def test_named_history_parts(cmap, tracks):
    data = scene(cmap, tracks, num_freqs=4, freq_mode="paper")
    a = data["agent"]
    assert (data.history_num_freqs, data.history_freq_mode) == (4, "paper")
    columns = history_feature_columns(4)
    assert [(c.start, c.stop) for c in columns.values()] == [(0, 12), (12, 24), (24, 26), (26, 28), (28, 29)]
    assert list(columns) == ["pair_pose", "pair_pose_step", "velocity", "size", "observed"]
    assert a.x.shape[-1] == history_feature_dim(4) == 29
    # the current velocity in the agent's own frame, the same numbers as in agent.x
    assert a.velocity.shape == (4, 2) and a.velocity.dtype == torch.float32
    assert torch.equal(a.velocity, a.x[:, -1, columns["velocity"]])
    yaw = torch.from_numpy(tracks.history_yaw[:, -1])
    v = torch.from_numpy(tracks.history_velocity[:, -1])
    own = torch.stack([yaw.cos() * v[:, 0] + yaw.sin() * v[:, 1], -yaw.sin() * v[:, 0] + yaw.cos() * v[:, 1]], -1)
    torch.testing.assert_close(a.velocity.double(), own, atol=1e-5, rtol=0)
    assert torch.equal(a.size, a.x[:, -1, columns["size"]])


def test_schema(cmap, tracks):
    data = scene(cmap, tracks)
    a = data["agent"]
    A, T, F = 4, tracks.num_history, tracks.future_position.shape[1]
    assert a.x.shape == (A, T, history_feature_dim()) and a.x.dtype == torch.float32
    assert history_feature_dim() == 2 * D + 5
    for key, shape, dtype in [
        ("pose", (A, 3), torch.float32),
        ("history_pose", (A, T, 3), torch.float32),
        ("history_observed", (A, T), torch.bool),
        ("type", (A,), torch.int64),
        ("size", (A, 2), torch.float32),
        ("predict", (A,), torch.bool),
        ("y", (A, F, 2), torch.float32),
        ("y_valid", (A, F), torch.bool),
        ("goal_node", (A,), torch.int64),
        ("goal_offset", (A, 2), torch.float32),
        ("supervise", (A,), torch.bool),
    ]:
        assert tuple(a[key].shape) == shape and a[key].dtype == dtype, key
    assert data["lane"].pose.dtype == torch.float32
    assert data.origin.shape == (1, 2) and data.origin.dtype == torch.float64
    assert data.scenario_id == "toy" and data.track_ids == ["a", "b", "c", "ped"]
    for et in [("agent", "to_agent", "agent"), ("agent", "to_lane", "lane"), ("lane", "to_agent", "agent")]:
        assert data[et].edge_index.dtype == torch.int64
    assert all(
        torch.isfinite(v).all()
        for store in data.stores
        for v in store.values()
        if torch.is_tensor(v) and v.is_floating_point()
    )


def test_history_features(cmap, tracks):
    data = scene(cmap, tracks)
    x = data["agent"].x.double()
    obs = tracks.history_observed
    assert torch.equal(x[..., -1], torch.from_numpy(obs).double())
    assert (x[torch.from_numpy(~obs)] == 0).all()  # unobserved steps are zero
    # current step: PairPose of a pose with itself
    e0 = x[:, -1, :D]
    assert torch.allclose(e0[:, :4], torch.tensor([0.0, 1.0, 0.0, 1.0], dtype=torch.float64))
    assert torch.allclose(e0[:, 4 : 4 + 16], torch.zeros(1, dtype=torch.float64))
    # e_{t->0} equals pair_pose_features of (pose_t, pose_0)
    pos, yaw = torch.from_numpy(tracks.history_position), torch.from_numpy(tracks.history_yaw)
    i, t = 2, 3
    want = pair_pose_features(
        torch.cat([pos[i, t], yaw[i, t : t + 1]])[None], torch.cat([pos[i, -1], yaw[i, -1:]])[None]
    )
    assert torch.allclose(x[i, t, :D], want[0], atol=1e-6)
    # finite difference; zero where the previous step is unobserved (agent b starts at step 5, gap 9-10)
    assert torch.allclose(x[0, 1:, D : 2 * D], x[0, 1:, :D] - x[0, :-1, :D], atol=1e-6)
    assert (x[1, 5, D : 2 * D] == 0).all() and (x[1, 11, D : 2 * D] == 0).all() and (x[:, 0, D : 2 * D] == 0).all()
    assert x[1, 6, D : 2 * D].abs().sum() > 0
    # velocity in the agent's own frame: straight forward motion gives (speed, ~0)
    v = x[..., 2 * D : 2 * D + 2]
    assert torch.allclose(v[2, :, 0], torch.tensor(6.0, dtype=torch.float64), atol=0.01)
    assert v[2, :, 1].abs().max() < 0.2  # yaw noise 0.01 rad
    h = yaw[2]
    vel = torch.from_numpy(tracks.history_velocity[2])
    want = torch.stack(
        [torch.cos(h) * vel[:, 0] + torch.sin(h) * vel[:, 1], -torch.sin(h) * vel[:, 0] + torch.cos(h) * vel[:, 1]], -1
    )
    assert torch.allclose(v[2], want, atol=1e-5)
    assert torch.allclose(x[0, :, 2 * D + 2 : 2 * D + 4], torch.tensor([4.5, 2.0], dtype=torch.float64))


def test_agent_history_features_validates():
    with pytest.raises(ValueError, match="current"):
        z = torch.zeros(1, 3, 2, dtype=torch.float64)
        agent_history_features(z, z[..., 0], z, torch.tensor([[True, True, False]]), torch.ones(1, 2))


def test_edges_and_targets(cmap, tracks):
    data = scene(cmap, tracks)
    a = data["agent"]
    pose, lane_pose = a.pose.double(), data["lane"].pose.double()
    # agent-agent: every pair closer than 100 m, both directions, no self loops
    d = torch.cdist(pose[:, :2], pose[:, :2])
    want = {(i, j) for i, j in torch.nonzero(d < 100).tolist() if i != j}
    assert set(map(tuple, data["agent", "to_agent", "agent"].edge_index.t().tolist())) == want
    far = scene(cmap, tracks, agent_radius=20.0)
    assert far["agent", "to_agent", "agent"].num_edges < len(want)
    # agent <-> nearest lane node at t = 0
    near = torch.cdist(pose[:, :2], lane_pose[:, :2]).argmin(1)
    assert torch.equal(data["agent", "to_lane", "lane"].edge_index, torch.stack([torch.arange(4), near]))
    assert torch.equal(data["lane", "to_agent", "agent"].edge_index, torch.stack([near, torch.arange(4)]))
    # targets in the scene frame
    origin = data.origin[0]
    y_want = torch.from_numpy(tracks.future_position) - origin
    valid = torch.from_numpy(tracks.future_valid)
    assert torch.allclose(a.y.double()[valid], y_want[valid], atol=1e-4)
    assert (a.y[~valid] == 0).all() and torch.equal(a.y_valid, valid)
    assert a.goal_node[3] == -1 and (a.goal_offset[3] == 0).all()  # pedestrian's last step missing
    for i in range(3):
        g = y_want[i, -1]
        node = int(a.goal_node[i])
        assert node == torch.cdist(g[None], lane_pose[:, :2]).argmin().item()
        c, s = math.cos(lane_pose[node, 2]), math.sin(lane_pose[node, 2])
        off = a.goal_offset[i].double()
        rebuilt = lane_pose[node, :2] + torch.stack([c * off[0] - s * off[1], s * off[0] + c * off[1]])
        assert torch.allclose(rebuilt, g, atol=1e-4)
    assert a.supervise.tolist() == [True, True, False, False]  # only predicted agents are supervised


def test_origin(cmap, tracks):
    data = scene(cmap, tracks)
    cur = tracks.history_position[:, -1]
    np.testing.assert_allclose(data.origin[0].numpy(), cur[tracks.predict].mean(0))
    np.testing.assert_allclose(data["agent"].pose[:, :2].double().numpy(), cur - data.origin[0].numpy(), atol=1e-5)
    data = scene(cmap, tracks, origin=(10.0, -5.0))
    assert data.origin.tolist() == [[10.0, -5.0]]
    assert torch.allclose(
        data["lane"].pose.double()[:, :2] + data.origin, build_lane_graph(cmap)["lane"].pose[:, :2], atol=1e-5
    )
    with pytest.raises(ValueError, match="'origin'"):
        scene(cmap, tracks, origin=(float("nan"), 0.0))


def test_lane_graph_is_reused_unchanged(cmap, tracks):
    lg = build_lane_graph(cmap)
    pose = lg["lane"].pose.clone()
    s1 = build_scene_graph(lg, tracks)
    s2 = build_scene_graph(lg, tracks.select(np.array([2, 3])))
    assert lg["lane"].pose.dtype == torch.float64 and torch.equal(lg["lane"].pose, pose)
    assert "agent" not in lg.node_types
    assert not torch.equal(s1.origin, s2.origin)
    with pytest.raises(TypeError, match="float64"):
        build_scene_graph(s1, tracks)


def _transform_scene(cmap, tracks, yaw, t):
    return build_scene_graph(build_lane_graph(cmap.transform(yaw, t)), tracks.transform(yaw, t))


@pytest.mark.parametrize("yaw, t", [(1.3, (25.0, -40.0)), (-2.9, (8000.0, 3000.0))])
def test_se2_invariance(cmap, tracks, yaw, t):
    base = scene(cmap, tracks)
    moved = _transform_scene(cmap, tracks, yaw, t)
    # float64 pipeline before the cast
    args = lambda tr: [
        torch.from_numpy(v)
        for v in (tr.history_position, tr.history_yaw, tr.history_velocity, tr.history_observed, tr.size)
    ]
    h0 = agent_history_features(*args(tracks))
    h1 = agent_history_features(*args(tracks.transform(yaw, t)))
    assert h0.dtype == torch.float64 and (h0 - h1).abs().max() < 1e-9
    assert (base["agent"].x - moved["agent"].x).abs().max() < 1e-4
    assert (base["lane"].x - moved["lane"].x).abs().max() < 1e-4
    for et in base.edge_types:
        assert torch.equal(base[et].edge_index, moved[et].edge_index), et
    for key in ("goal_node", "supervise"):
        assert torch.equal(base["agent"][key], moved["agent"][key])
    assert torch.allclose(base["agent"].goal_offset, moved["agent"].goal_offset, atol=1e-4)
    # poses transform with the scene: scene frame = map frame - origin, and the origin moved too
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    p0, p1 = base["agent"].pose.double(), moved["agent"].pose.double()
    assert torch.allclose(p0[:, :2] @ R.T, p1[:, :2], atol=1e-4)
    dyaw = torch.remainder(p1[:, 2] - p0[:, 2] - yaw + math.pi, 2 * math.pi) - math.pi
    assert dyaw.abs().max() < 1e-5
    want_origin = base.origin @ R.T + torch.tensor(t, dtype=torch.float64)
    assert torch.allclose(moved.origin, want_origin, atol=1e-9)


def test_recentring_keeps_float32_precision_8km(cmap, tracks):
    base = scene(cmap, tracks)
    far = _transform_scene(cmap, tracks, 0.0, (8000.0, -8000.0))
    assert torch.equal(base["agent"].x, far["agent"].x) or (base["agent"].x - far["agent"].x).abs().max() < 1e-6
    assert (base["agent"].history_pose - far["agent"].history_pose).abs().max() < 1e-5
    assert (base["lane"].pose - far["lane"].pose).abs().max() < 1e-5
    assert (base["agent"].y - far["agent"].y).abs().max() < 1e-5


def test_dropped_agents(cmap, tracks):
    tracks.history_observed[1, -1] = False  # b not observed at t = 0
    tracks.history_observed[3, :] = False  # ped never observed
    data = scene(cmap, tracks)
    assert data.num_dropped_agents == 2 and data.track_ids == ["a", "c"]
    assert data["agent"].num_nodes == 2
    tracks.history_observed[:, -1] = False
    with pytest.raises(ValueError, match="none of the 4 agents is observed at t = 0"):
        scene(cmap, tracks)


def test_no_agents_or_lanes(cmap, tracks):
    with pytest.raises(ValueError, match="no agents"):
        scene(cmap, tracks.select(np.zeros(4, dtype=bool)))
    with pytest.raises(TypeError, match="'tracks'"):
        build_scene_graph(build_lane_graph(cmap), {"a": 1})
    lg = build_lane_graph(cmap)
    empty = lg.clone()
    empty["lane"].pose = lg["lane"].pose[:0]
    with pytest.raises(ValueError, match="no lane nodes"):
        build_scene_graph(empty, tracks)


def test_agent_far_from_lanes(cmap, tracks):
    far = tracks.transform(0.0, (0.0, 0.0))
    far.history_position[0] += np.array([0.0, 300.0])  # agent a 300 m north of the road, history only
    data = scene(cmap, far)
    a = data["agent"]
    lane_pose = data["lane"].pose.double()
    near = torch.cdist(a.pose[:1, :2].double(), lane_pose[:, :2]).argmin()
    assert data["agent", "to_lane", "lane"].edge_index[1, 0] == near  # still linked to its nearest node
    assert a.lane_distance[0] > 200
    # a predicted agent whose future leaves the lane graph is not supervised
    far.future_position[1, -10:] += np.array([0.0, 40.0])
    assert scene(cmap, far)["agent"].supervise.tolist() == [True, False, False, False]


def test_no_future(cmap, tracks):
    tracks.future_position = None
    tracks.future_valid = None
    data = scene(cmap, tracks)
    assert "y" not in data["agent"] and "goal_node" not in data["agent"]


def test_batching_round_trip(cmap, tracks):
    s1 = scene(cmap, tracks)
    s2 = build_scene_graph(
        build_lane_graph(cmap.transform(0.5, (100.0, 7.0))),
        tracks.select(np.array([0, 2, 3])).transform(0.5, (100.0, 7.0)),
        scenario_id="b",
    )
    batch = next(iter(DataLoader([s1, s2], batch_size=2)))
    assert batch.num_graphs == 2 and batch.origin.shape == (2, 2)
    assert batch["agent"].num_nodes == 7 and batch["lane"].num_nodes == 2 * s1["lane"].num_nodes
    assert batch.scenario_id == ["toy", "b"]
    # edge indices are shifted per scene; goal_node is per scene and global_goal_node shifts it
    assert batch["agent", "to_lane", "lane"].edge_index[1, 4:].min() >= s1["lane"].num_nodes
    g = global_goal_node(batch)
    n1 = s1["lane"].num_nodes
    assert torch.equal(g[:4], s1["agent"].goal_node)
    assert torch.equal(g[4:], torch.where(s2["agent"].goal_node >= 0, s2["agent"].goal_node + n1, -1))
    for orig, back in zip([s1, s2], batch.to_data_list()):
        assert back.scenario_id == orig.scenario_id and back.track_ids == orig.track_ids
        for nt in ("agent", "lane"):
            for key, val in orig[nt].items():
                if torch.is_tensor(val):
                    assert torch.equal(back[nt][key], val), (nt, key)
        for et in orig.edge_types:
            assert torch.equal(back[et].edge_index, orig[et].edge_index)
        assert torch.equal(back.origin, orig.origin)
