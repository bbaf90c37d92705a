import math
from collections import defaultdict

import numpy as np
import pytest
import torch

from pyg_gorela.data import (
    LANE_FEATURE_DIM,
    LANE_FEATURE_NAMES,
    LANE_RELATIONS,
    Crosswalk,
    Lane,
    MapElements,
    build_lane_graph,
)
from pyg_gorela.data.synthetic import straight

COL = {n: i for i, n in enumerate(LANE_FEATURE_NAMES)}


def edges(data, rel):
    return set(map(tuple, data["lane", rel, "lane"].edge_index.t().tolist()))


def nodes_of(data, entity):
    return torch.nonzero(data["lane"].entity == entity).flatten().tolist()


def test_schema(cmap):
    data = build_lane_graph(cmap)
    lane = data["lane"]
    n = lane.num_nodes
    assert lane.pose.shape == (n, 3) and lane.pose.dtype == torch.float64
    assert lane.x.shape == (n, LANE_FEATURE_DIM) and lane.x.dtype == torch.float32
    assert lane.entity.dtype == torch.int64 and lane.is_crosswalk.dtype == torch.bool
    assert lane.length.dtype == torch.float32 and torch.isfinite(lane.x).all()
    assert [et[1] for et in data.edge_types] == list(LANE_RELATIONS)
    for et in data.edge_types:
        ei = data[et].edge_index
        assert ei.dtype == torch.int64 and ei.shape[0] == 2 and (ei >= 0).all() and (ei < n).all()
        assert (ei[0] != ei[1]).all(), f"{et} has self loops"
        key = ei[1] * n + ei[0]  # ordered by target, then source, no duplicates
        assert (key[1:] > key[:-1]).all(), f"{et} is not ordered by target node"


@pytest.mark.parametrize("spacing", [3.0, 10.0])
def test_resampling(cmap, spacing):
    data = build_lane_graph(cmap, spacing=spacing)
    for e, lane in enumerate(cmap.lanes):
        idx = nodes_of(data, e)
        assert len(idx) == max(1, round(lane.length / spacing))
        seg = data["lane"].length[idx].double()
        assert seg.sum().item() == pytest.approx(lane.length, rel=1e-5)
        assert torch.allclose(seg, seg[0])  # equal arc length within a lane
        pose = data["lane"].pose[idx]
        if len(idx) > 1 and e != 4:  # straight lanes: consecutive centroids one segment apart
            d = (pose[1:, :2] - pose[:-1, :2]).norm(dim=1)
            assert torch.allclose(d, seg[0], atol=1e-6)
    # lane 1 runs east at y = -1.75: centroids at the segment midpoints, yaw 0
    idx = nodes_of(data, 0)
    n = len(idx)
    x_expect = -60 + (np.arange(n) + 0.5) * 60 / n
    np.testing.assert_allclose(data["lane"].pose[idx, 0].numpy(), x_expect, atol=1e-9)
    np.testing.assert_allclose(data["lane"].pose[idx, 1:].numpy(), [[-1.75, 0.0]] * n, atol=1e-9)


def _k_hop(succ1, n, k):
    adj = defaultdict(set)
    for u, v in succ1:
        adj[u].add(v)
    out = set()
    for s in range(n):
        frontier = {s}
        for _ in range(k):
            frontier = set().union(*[adj[u] for u in frontier]) if frontier else set()
        out |= {(s, t) for t in frontier if t != s}
    return out


def test_successor_dilations(cmap):
    data = build_lane_graph(cmap)
    l1, l2, l5 = nodes_of(data, 0), nodes_of(data, 1), nodes_of(data, 4)
    s1 = edges(data, "successor_1")
    assert (l1[-1], l2[0]) in s1 and (l1[-1], l5[0]) in s1
    assert all((a, b) in s1 for a, b in zip(l1[:-1], l1[1:]))
    n = data["lane"].num_nodes
    for k in range(1, 6):
        assert edges(data, f"successor_{k}") == _k_hop(s1, n, k), k
        assert edges(data, f"predecessor_{k}") == {(b, a) for a, b in edges(data, f"successor_{k}")}
    assert (l1[-3], l5[2]) in edges(data, "successor_5")
    # no successor between lanes that are not linked
    l3 = set(nodes_of(data, 2))
    assert not any(a in l3 and b not in l3 for a, b in s1)


def test_left_right_neighbours(cmap):
    cmap.lanes[2].left_neighbor = None
    cmap.lanes[2].right_neighbor = None
    cmap.lanes[1].right_neighbor = 3
    data = build_lane_graph(cmap)
    pose = data["lane"].pose
    left = edges(data, "left")
    l1 = nodes_of(data, 0)
    assert {a for a, _ in left} == set(l1)
    for a, b in left:
        assert data["lane"].entity[b] == 2
        assert (pose[a, :2] - pose[b, :2]).norm().item() == pytest.approx(3.5, abs=1e-6)
    assert {a for a, _ in edges(data, "right")} == set(nodes_of(data, 1))


def test_conflict_edges(cmap):
    data = build_lane_graph(cmap)
    conflict = edges(data, "conflict")
    ent, pose = data["lane"].entity, data["lane"].pose
    other = set().union(*[edges(data, r) for r in LANE_RELATIONS if r != "conflict"])
    assert conflict == {(b, a) for a, b in conflict}  # symmetric
    for a, b in conflict:
        assert ent[a] != ent[b]
        assert (pose[a, :2] - pose[b, :2]).norm() < 2.5
        assert (a, b) not in other and (b, a) not in other
    # brute force: every close pair of distinct, unlinked entities is there
    d = torch.cdist(pose[:, :2], pose[:, :2])
    want = {
        (a, b)
        for a, b in torch.nonzero(d < 2.5).tolist()
        if ent[a] != ent[b] and (a, b) not in other and (b, a) not in other
    }
    assert conflict == want
    ns = set(nodes_of(data, 3))
    ew = set(nodes_of(data, 0)) | set(nodes_of(data, 1)) | set(nodes_of(data, 2))
    assert any(a in ns and b in ew for a, b in conflict)  # the crossing roads conflict
    cw = set(torch.nonzero(data["lane"].is_crosswalk).flatten().tolist())
    assert any(a in cw and b in ew for a, b in conflict)  # and the crosswalk with the road


def test_crosswalk_nodes(cmap):
    data = build_lane_graph(cmap)
    cw = data["lane"].is_crosswalk
    assert cw.sum() == 3  # 8 m x 3 m at 3 m pitch
    pose = data["lane"].pose[cw]
    assert ((pose[:, 0] > 20) & (pose[:, 0] < 23) & (pose[:, 1] > -4) & (pose[:, 1] < 4)).all()
    assert torch.allclose(torch.sin(pose[:, 2]).abs(), torch.ones(3, dtype=torch.float64))  # along the long edge
    assert (data["lane"].entity[cw] == len(cmap.lanes)).all() and (data["lane"].map_id[cw] == 7).all()
    assert (data["lane"].x[cw, COL["is_crosswalk"]] == 1).all()
    assert (data["lane"].x[~cw, COL["is_crosswalk"]] == 0).all()
    # a sliver smaller than the grid pitch still yields one node
    m = MapElements([Lane(1, straight((0, 0), (10, 0)))], [Crosswalk(0, [[0, 50], [1, 50], [0.5, 50.2]])])
    d = build_lane_graph(m)
    assert d["lane"].is_crosswalk.sum() == 1


def test_features(cmap):
    data = build_lane_graph(cmap)
    x = data["lane"].x
    l1, l2, l3, l4, l5 = (nodes_of(data, e) for e in range(5))
    assert torch.allclose(x[l1, COL["width"]], torch.tensor(3.5))
    assert torch.allclose(x[l1, COL["left_boundary_distance"]], torch.tensor(1.75))
    assert torch.allclose(x[l2, COL["width"]], torch.tensor(3.0))  # explicit width
    assert torch.allclose(x[l2, COL["right_boundary_distance"]], torch.tensor(1.5))
    assert torch.allclose(x[l4, COL["width"]], torch.tensor(3.5))  # default
    assert torch.allclose(x[l1, COL["speed_limit"]], torch.tensor(13.4))
    assert (x[l1, COL["speed_limit_known"]] == 1).all() and (x[l2, COL["speed_limit_known"]] == 0).all()
    on = lambda idx, names: {n for n in LANE_FEATURE_NAMES if n.startswith(names) and (x[idx, COL[n]] == 1).all()}
    assert on(l1, "left_mark") == {"left_mark_yellow", "left_mark_double_solid"}
    assert on(l1, "right_mark") == {"right_mark_white", "right_mark_solid"}
    assert on(l4, "right_mark") == {"right_mark_white", "right_mark_dash_solid"}
    assert x[l4][:, [COL[n] for n in LANE_FEATURE_NAMES if n.startswith("left_mark")]].abs().sum() == 0
    assert on(l3, "lane_type") == {"lane_type_bus"} and on(l4, "lane_type") == {"lane_type_bike"}
    assert (x[l4 + l5, COL["is_intersection"]] == 1).all() and (x[l1, COL["is_intersection"]] == 0).all()
    # curvature: straight lanes 0, the right turn of radius 10 about -1/10
    assert x[l1, COL["curvature"]].abs().max() < 1e-6
    assert torch.allclose(x[l5[1:-1], COL["curvature"]], torch.tensor(-0.1), atol=0.005)
    # the integrated curvature is the polyline's total turning (sum of its vertex angles)
    c = cmap.lanes[4].centerline
    h = np.arctan2(np.diff(c[:, 1]), np.diff(c[:, 0]))
    turning = (np.diff(h) + np.pi) % (2 * np.pi) - np.pi
    integral = (x[l5, COL["curvature"]].double() * data["lane"].length[l5].double()).sum()
    assert integral.item() == pytest.approx(turning.sum(), abs=1e-5)
    left_turn = MapElements(
        [Lane(1, np.array([[10 * math.cos(a), 10 * math.sin(a)] for a in np.linspace(0, math.pi, 60)]))]
    )
    assert torch.allclose(build_lane_graph(left_turn)["lane"].x[1:-1, COL["curvature"]], torch.tensor(0.1), atol=0.005)
    for r in LANE_RELATIONS:
        deg = torch.bincount(data["lane", r, "lane"].edge_index[1], minlength=x.shape[0]).float()
        assert torch.equal(x[:, COL[f"degree_{r}"]], deg), r


def test_se2_invariance(cmap):
    data = build_lane_graph(cmap)
    yaw, t = 2.3, (4000.0, -7000.0)
    moved = build_lane_graph(cmap.transform(yaw, t))
    assert torch.allclose(moved["lane"].x, data["lane"].x, atol=1e-5)
    for et in data.edge_types:
        assert torch.equal(moved[et].edge_index, data[et].edge_index), et
    p = data["lane"].pose
    c, s = math.cos(yaw), math.sin(yaw)
    want_xy = torch.stack([c * p[:, 0] - s * p[:, 1] + t[0], s * p[:, 0] + c * p[:, 1] + t[1]], 1)
    assert torch.allclose(moved["lane"].pose[:, :2], want_xy, atol=1e-8)
    dyaw = torch.remainder(moved["lane"].pose[:, 2] - p[:, 2] - yaw + math.pi, 2 * math.pi) - math.pi
    assert dyaw.abs().max() < 1e-9


def test_networkx_round_trip_gives_same_graph(cmap):
    from pyg_gorela.data import MapElements

    a = build_lane_graph(cmap)
    b = build_lane_graph(MapElements.from_networkx(cmap.to_networkx()))
    assert torch.equal(a["lane"].x, b["lane"].x) and torch.equal(a["lane"].pose, b["lane"].pose)
    for et in a.edge_types:
        assert torch.equal(a[et].edge_index, b[et].edge_index)


def test_repeated_points_are_dropped():
    lane = Lane(1, [[0, 0], [0, 0], [5, 0], [5, 0], [10, 0]])
    d = build_lane_graph(MapElements([lane]))
    assert torch.isfinite(d["lane"].x).all() and d["lane"].num_nodes == 3


def test_bad_arguments(cmap):
    with pytest.raises(ValueError, match="'spacing'"):
        build_lane_graph(cmap, spacing=0)
    with pytest.raises(ValueError, match="'conflict_radius'"):
        build_lane_graph(cmap, conflict_radius=float("nan"))
    with pytest.raises(TypeError, match="'map'"):
        build_lane_graph([1, 2])
    with pytest.raises(ValueError, match="no lanes"):
        build_lane_graph(MapElements([]))
    cmap.lanes[0].centerline[2] = np.nan
    with pytest.raises(ValueError, match="lane 1: 'centerline' has NaN"):
        build_lane_graph(cmap)
