import networkx as nx
import numpy as np
import pytest

from pyg_gorela.data import Lane, MapElements

from pyg_gorela.data.synthetic import straight


def test_lane_coerces_and_measures():
    lane = Lane("5", [[0, 0, 9.0], [3, 4, 9.0]], successors=["7"])
    assert lane.id == 5 and lane.successors == [7]
    assert lane.centerline.dtype == np.float64 and lane.centerline.shape == (2, 2)
    assert lane.length == pytest.approx(5.0)


def test_resolved_width():
    c = straight((0, 0), (10, 0))
    assert Lane(1, c).resolved_width() == 3.5
    assert Lane(1, c, width=2.5).resolved_width() == 2.5
    lane = Lane(1, c, left_boundary=straight((0, 1.5), (10, 1.5), 7), right_boundary=straight((0, -1.5), (10, -1.5)))
    assert lane.resolved_width() == pytest.approx(3.0)


def test_networkx_round_trip(cmap):
    g = cmap.to_networkx()
    assert isinstance(g, nx.DiGraph)
    assert set(g.nodes) == {1, 2, 3, 4, 5}
    assert set(g.edges) == {(1, 2), (1, 5)}
    assert all(r == "successor" for _, _, r in g.edges(data="relation"))
    assert g.nodes[1]["left_neighbor"] == 3 and g.nodes[1]["speed_limit"] == pytest.approx(13.4)
    back = MapElements.from_networkx(g)
    assert [l.id for l in back.lanes] == [l.id for l in cmap.lanes]
    for a, b in zip(cmap.lanes, back.lanes):
        for name in (
            "successors",
            "predecessors",
            "left_neighbor",
            "right_neighbor",
            "lane_type",
            "left_mark",
            "right_mark",
            "is_intersection",
            "speed_limit",
            "width",
        ):
            assert getattr(a, name) == getattr(b, name), name
        np.testing.assert_array_equal(a.centerline, b.centerline)
        for name in ("left_boundary", "right_boundary"):
            assert (getattr(a, name) is None) == (getattr(b, name) is None)
    assert len(back.crosswalks) == 1
    np.testing.assert_array_equal(back.crosswalks[0].polygon, cmap.crosswalks[0].polygon)


def test_from_user_networkx_graph():
    g = nx.DiGraph()
    g.add_node(10, centerline=[[0, 0], [10, 0]])
    g.add_node(11, centerline=[[10, 0], [20, 0]], lane_type="BUS")
    g.add_edge(10, 11)
    m = MapElements.from_networkx(g)
    m.validate()
    assert m.lanes[0].successors == [11] and m.lanes[1].predecessors == [10]
    assert m.lanes[1].lane_type == "BUS"


def test_from_networkx_errors():
    g = nx.DiGraph()
    g.add_node("a", centerline=[[0, 0], [1, 0]])
    with pytest.raises(TypeError, match="integer lane ids"):
        MapElements.from_networkx(g)
    g = nx.DiGraph()
    g.add_node(1)
    with pytest.raises(ValueError, match="lane 1.*centerline"):
        MapElements.from_networkx(g)
    with pytest.raises(TypeError, match="graph"):
        MapElements.from_networkx(nx.Graph())


def test_validate_accepts_good_map(cmap):
    cmap.validate()


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda m: m.lanes[2].centerline.__setitem__((1, 0), np.nan), "lane 3: 'centerline' has NaN"),
        (lambda m: m.lanes[0].left_boundary.__setitem__((0, 1), np.inf), "lane 1: 'left_boundary' has NaN"),
        (
            lambda m: setattr(m.lanes[1], "centerline", np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])),
            "lane 2: centerline needs at least two distinct points",
        ),
        (lambda m: setattr(m.lanes[1], "centerline", np.array([[1.0, 2.0]])), "lane 2: centerline needs"),
        (lambda m: setattr(m.lanes[3], "id", 1), "duplicate lane id 1"),
        (lambda m: m.lanes[0].successors.append(99), "lane 1: 'successors' refers to lane id 99"),
        (lambda m: setattr(m.lanes[2], "left_neighbor", 42), "lane 3: 'left_neighbor' refers to lane id 42"),
        (lambda m: setattr(m.lanes[2], "left_mark", "PURPLE"), "lane 3: 'left_mark' must be one of"),
        (lambda m: setattr(m.lanes[2], "lane_type", "TRAM"), "lane 3: 'lane_type'"),
        (lambda m: setattr(m.lanes[2], "speed_limit", -3.0), "lane 3: 'speed_limit'"),
        (lambda m: m.lanes.clear(), "no lanes"),
        (lambda m: m.crosswalks[0].polygon.__setitem__((0, 0), np.nan), "crosswalk 7"),
    ],
)
def test_validate_names_the_problem(cmap, bad, match):
    bad(cmap)
    with pytest.raises(ValueError, match=match):
        cmap.validate()


def test_drop_dangling_references(cmap):
    cmap.lanes[0].successors.append(99)
    cmap.lanes[1].predecessors.append(98)
    cmap.lanes[3].right_neighbor = 97
    fixed, dropped = cmap.drop_dangling_references()
    assert dropped == 3
    fixed.validate()
    assert fixed.lanes[0].successors == [2, 5] and fixed.lanes[3].right_neighbor is None
    assert 99 in cmap.lanes[0].successors  # the original is untouched


def test_transform_is_rigid(cmap):
    moved = cmap.transform(1.1, (5000.0, -300.0))
    for a, b in zip(cmap.lanes, moved.lanes):
        assert b.length == pytest.approx(a.length, abs=1e-9)
    assert not np.allclose(moved.lanes[0].centerline, cmap.lanes[0].centerline)
