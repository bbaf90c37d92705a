"""The lane graph's neighbour and boundary-distance searches against the quadratic algorithms they replace.

The reference functions below are the previous implementation, verbatim: every node pair of each pair of
neighbour lanes, every (node, boundary segment) pair of each lane. Graphs built with them and with the
current searches must be identical, edges and features, on real and generated maps."""

import glob
import os.path as osp

import numpy as np
import pytest
import torch

import pyg_gorela.data.lane_graph as lane_graph_module
from pyg_gorela.data import Lane, MapElements, build_lane_graph
from pyg_gorela.data.spatial import first_minimum_per_group, nearest_in_groups
from pyg_gorela.data.synthetic import crossing_map

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
SHARED = osp.join(REPO, "..", "shared", "data")


def reference_neighbour_edges(pos, first_node, n_seg, lane_pairs, n, spacing):
    if len(lane_pairs) == 0:
        return np.zeros((2, 0), dtype=np.int64)
    lp = lane_pairs
    na, nb = n_seg[lp[:, 0]], n_seg[lp[:, 1]]
    # all (node of a, node of b) combinations of each lane pair
    pair_of = np.repeat(np.arange(len(lp)), na * nb)
    w = np.arange(int((na * nb).sum())) - np.repeat(np.cumsum(na * nb) - na * nb, na * nb)
    s = first_node[lp[pair_of, 0]] + w // nb[pair_of]
    t = first_node[lp[pair_of, 1]] + w % nb[pair_of]
    d = np.linalg.norm(pos[s] - pos[t], axis=1)
    hit = first_minimum_per_group(s, d)
    return lane_graph_module._unique_edges(s[hit], t[hit], n)


def reference_point_polyline_distance(points, point_group, polylines):
    seg_a = [p[:-1] if len(p) > 1 else p for p in polylines]
    seg_b = [p[1:] if len(p) > 1 else p for p in polylines]
    m = np.array([len(a) for a in seg_a], dtype=np.int64)
    seg_start = np.cumsum(m) - m
    a = np.concatenate(seg_a)
    b = np.concatenate(seg_b)
    ax, ay = a[:, 0].copy(), a[:, 1].copy()
    abx, aby = b[:, 0] - ax, b[:, 1] - ay
    denom = abx * abx + aby * aby
    denom = np.where(denom > 0, denom, 1.0)
    reps = m[point_group]
    starts = np.cumsum(reps) - reps
    owner = np.repeat(np.arange(len(points)), reps)
    pos = np.arange(int(reps.sum())) + np.repeat(seg_start[point_group] - starts, reps)
    px, py = points[:, 0][owner], points[:, 1][owner]
    pax, pay = px - ax[pos], py - ay[pos]
    sx, sy = abx[pos], aby[pos]
    t = pax * sx
    t += pay * sy
    t /= denom[pos]
    np.clip(t, 0.0, 1.0, out=t)
    dx = px - (ax[pos] + t * sx)
    dy = py - (ay[pos] + t * sy)
    dx *= dx
    dy *= dy
    dx += dy
    d = np.sqrt(dx, out=dx)
    return np.minimum.reduceat(d, starts)


def reference_graph(m, monkeypatch, **kwargs):
    with monkeypatch.context() as patch:
        patch.setattr(lane_graph_module, "_neighbour_edges", reference_neighbour_edges)
        patch.setattr(lane_graph_module, "_point_polyline_distance", reference_point_polyline_distance)
        return build_lane_graph(m, **kwargs)


def assert_same_graph(m, monkeypatch, **kwargs):
    want = reference_graph(m, monkeypatch, **kwargs)
    # the default mix (all pairs for small lanes, the spatial search for large ones) and the spatial
    # search everywhere
    for limit in (lane_graph_module._ALL_PAIRS_LIMIT, 0):
        with monkeypatch.context() as patch:
            patch.setattr(lane_graph_module, "_ALL_PAIRS_LIMIT", limit)
            got = build_lane_graph(m, **kwargs)
        assert torch.equal(got["lane"].x, want["lane"].x), limit
        assert torch.equal(got["lane"].pose, want["lane"].pose)
        for et in want.edge_types:
            assert torch.equal(got[et].edge_index, want[et].edge_index), (et, limit)
    return got


def real_maps():
    maps = [("crossing", crossing_map())]
    av2 = sorted(glob.glob(osp.join(SHARED, "av2", "*", "scenario_*.parquet")))
    if av2:
        from pyg_gorela.datasets.argoverse2 import read_av2_scenario

        maps.append(("av2", read_av2_scenario(osp.dirname(av2[0]))[0]))
    xml = sorted(
        glob.glob(osp.join(SHARED, "commonroad", "*.xml")) + glob.glob(osp.join(SHARED, "commonroad", "*", "*.xml"))
    )
    from pyg_gorela.datasets.commonroad import read_commonroad

    maps += [(osp.basename(p), read_commonroad(p).map) for p in xml]
    from pyg_gorela.sim.highway_map import generate_highway_map

    maps += [(f"highway_sim_{seed}", generate_highway_map(seed).to_map_elements()) for seed in range(4)]
    return maps


MAPS = real_maps()


@pytest.mark.parametrize("spacing", [3.0, 10.0])
@pytest.mark.parametrize("name,m", MAPS, ids=[name for name, _ in MAPS])
def test_identical_to_the_quadratic_search_on_real_and_generated_maps(name, m, spacing, monkeypatch):
    got = assert_same_graph(m, monkeypatch, spacing=spacing)
    has_neighbours = any(lane.left_neighbor is not None or lane.right_neighbor is not None for lane in m.lanes)
    assert got["lane", "left", "lane"].num_edges + got["lane", "right", "lane"].num_edges > 0 or not has_neighbours


def test_the_shared_maps_are_all_there():
    # the comparison above must not pass by silently skipping the real maps
    if not osp.isdir(SHARED):
        pytest.skip(f"no shared data under {SHARED}")
    names = [name for name, _ in MAPS]
    assert "av2" in names and sum(name.endswith(".xml") for name in names) >= 2


def random_map(seed):
    """Curved lanes of very different lengths, neighbours far away or overlapping only in part, repeated
    points and exactly equidistant candidates (ties), boundaries of few and of many vertices."""
    rng = np.random.default_rng(seed)
    lanes = []
    for i in range(12):
        length = float(rng.choice([4.0, 30.0, 400.0]))
        k = int(rng.integers(2, 40))
        s = np.sort(rng.uniform(0, length, k))
        s[0], s[-1] = 0.0, length
        x0, y0 = rng.uniform(-300, 300, 2).round()
        bend = rng.uniform(-0.01, 0.01)
        c = np.stack([x0 + s, y0 + bend * s**2], 1)
        if rng.random() < 0.3:  # axis-aligned copies on an integer grid make ties
            c = np.stack([x0 + np.round(s), np.full(k, y0)], 1)
        kw = {}
        if rng.random() < 0.7:
            nb = int(rng.choice([2, 3, 200]))
            sb = np.linspace(0, length, nb)
            kw["left_boundary"] = np.stack([x0 + sb, y0 + bend * sb**2 + 1.75], 1)
            kw["right_boundary"] = np.stack([x0 + sb, y0 + bend * sb**2 - rng.uniform(1, 3)], 1)
        lanes.append(Lane(i, c, **kw))
    for i, lane in enumerate(lanes):
        lane.left_neighbor = int(rng.integers(0, 12))
        lane.right_neighbor = int(rng.integers(0, 12)) if rng.random() < 0.5 else None
    return MapElements(lanes)


@pytest.mark.parametrize("seed", range(6))
def test_identical_on_random_maps_with_ties_and_distant_neighbours(seed, monkeypatch):
    assert_same_graph(random_map(seed), monkeypatch, spacing=3.0)


def test_two_parallel_lanes_also_offset_and_of_unequal_length(monkeypatch):
    # the case the grouped search exists for: long lanes side by side; one neighbour covering only part
    line = lambda x0, x1, y: np.stack([np.linspace(x0, x1, 201), np.full(201, y)], 1)
    lanes = [
        Lane(0, line(0, 3000, 0.0), left_neighbor=1, right_neighbor=2),
        Lane(1, line(0, 3000, 3.5), right_neighbor=0),
        Lane(2, line(1500, 2000, -3.5), left_neighbor=0, left_boundary=line(1500, 2000, -1.75)),
    ]
    assert_same_graph(MapElements(lanes), monkeypatch, spacing=3.0)


def test_ties_go_to_the_lower_node(monkeypatch):
    # each node of lane 0 (midpoints 1.5, 4.5, ...) is exactly between two nodes of lane 1 (0, 3, 6, ...)
    line = lambda x0, x1, y: np.stack([np.linspace(x0, x1, 2), np.full(2, y)], 1)
    lanes = [Lane(0, line(0, 30, 0.0), left_neighbor=1), Lane(1, line(-1.5, 31.5, 3.5), right_neighbor=0)]
    got = assert_same_graph(MapElements(lanes), monkeypatch, spacing=3.0)
    src, dst = got["lane", "left", "lane"].edge_index
    pose = got["lane"].pose
    assert torch.equal(pose[dst, 0], pose[src, 0] - 1.5)


def test_nearest_in_groups_matches_brute_force():
    rng = np.random.default_rng(3)
    p = np.round(rng.uniform(0, 200, (600, 2)))  # integer grid: many ties
    gp = rng.integers(0, 5, 600)
    # half-integer queries: equidistant from two or four grid points
    q = np.concatenate([np.round(rng.uniform(0, 200, (300, 2))) + 0.5, rng.uniform(5000, 9000, (10, 2))])
    gq = rng.integers(0, 6, 310)  # group 5 has no points
    idx, dist = nearest_in_groups(q, gq, p, gp, search_radius=2.0)
    for i in range(len(q)):
        cand = np.flatnonzero(gp == gq[i])
        if len(cand) == 0:
            assert idx[i] == -1 and dist[i] == np.inf
            continue
        d = np.linalg.norm(q[i] - p[cand], axis=1)
        assert idx[i] == cand[np.argmin(d)] and dist[i] == d.min()
