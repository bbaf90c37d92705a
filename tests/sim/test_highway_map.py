import math

import numpy as np
import pytest

from pyg_gorela.sim import HighwayMapConfig, ReferenceLine, generate_highway_map

SEEDS = range(12)


@pytest.fixture(scope="module")
def maps():
    return [generate_highway_map(s) for s in SEEDS]


def test_reference_line_arc_closed_form():
    r = 500.0
    ref = ReferenceLine.from_segments((0.0, 0.0, 0.0), [(100.0, 0.0), (r * math.pi / 2, 1.0 / r)])
    assert ref.length == pytest.approx(100.0 + r * math.pi / 2)
    x, y, th = ref.end_pose()
    assert (x, y, th) == pytest.approx((100.0 + r, r, math.pi / 2), abs=1e-6)
    # offsets are perpendicular: distance to the reference point equals |d|
    s = np.linspace(0, ref.length, 37)
    off = ref.frenet_to_xy(s, -3.7)
    base = ref.frenet_to_xy(s, 0.0)
    assert np.allclose(np.linalg.norm(off - base, axis=1), 3.7)
    # right of a left turn is the outside: farther from the arc's centre (100, 500)
    mid = ref.frenet_to_xy(np.array([100.0 + r * math.pi / 4]), -3.7)[0]
    assert np.linalg.norm(mid - [100.0, r]) == pytest.approx(r + 3.7, abs=1e-3)


def test_maps_cover_the_issue(maps):
    lanes = {m.num_lanes for m in maps}
    assert lanes <= {2, 3, 4, 5} and len(lanes) >= 3
    kinds = {j["type"] for m in maps for j in m.junctions}
    assert kinds == {"on", "off", "fork"}
    kappa = np.concatenate([r.ref.curvature for m in maps for r in m.roads if r.kind == "main"])
    assert (kappa > 1e-4).any() and (kappa < -1e-4).any()  # curves in both directions
    assert (np.abs(kappa) < 1e-12).any()  # and straights
    for m in maps:
        for road in m.roads:
            assert 3.5 <= road.width <= 3.8
            assert road.speed_limit > 10


def test_map_elements_valid_and_marked(maps):
    for m in maps:
        me = m.to_map_elements()
        me.validate()
        ids = {l.id for l in me.lanes}
        for lane in me.lanes:
            assert lane.left_mark == ("DASHED_WHITE" if lane.left_neighbor is not None else "SOLID_YELLOW")
            assert lane.right_mark == ("DASHED_WHITE" if lane.right_neighbor is not None else "SOLID_WHITE")
            if lane.right_neighbor is not None:
                other = me.lanes[lane.right_neighbor]
                assert other.left_neighbor == lane.id
                # neighbours are one lane width apart
                gap = np.linalg.norm(lane.centerline[0] - other.centerline[0])
                assert gap == pytest.approx(lane.width, rel=1e-6)
            for s in lane.successors:
                assert s in ids
                # successors continue where the lane ends
                assert np.linalg.norm(me.lanes[s].centerline[0] - lane.centerline[-1]) < 1e-6
        # merges (two predecessors) come from on-ramps, splits from off-ramps and forks
        preds = np.array([len(l.predecessors) for l in me.lanes])
        assert preds.max() <= 1  # each slot has one successor and one predecessor: merges are lane changes


def test_roads_do_not_overlap(maps):
    """Centerlines of lanes of different, unconnected roads stay more than a lane width apart away from
    their junctions."""
    for m in maps:
        pts, owner = [], []
        for road in m.roads:
            s = np.arange(0.0, road.length, 5.0)
            for k in range(road.num_slots):
                pts.append(road.ref.frenet_to_xy(s, road.slot_center(k)))
                owner.append(np.full(len(s), road.id))
        pts, owner = np.concatenate(pts), np.concatenate(owner)
        junction = np.array([r.ref.xy[0] for r in m.roads] + [r.ref.xy[-1] for r in m.roads])
        far = np.min(np.linalg.norm(pts[:, None] - junction[None], axis=-1), axis=1) > 160.0
        p, o = pts[far], owner[far]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        other = o[:, None] != o[None]
        if other.any():
            assert d[other].min() > 0.95 * m.roads[0].width


def test_deterministic_and_placed_anywhere():
    a, b, c = generate_highway_map(7), generate_highway_map(7), generate_highway_map(8)
    xa = np.concatenate([r.ref.xy for r in a.roads])
    assert np.array_equal(xa, np.concatenate([r.ref.xy for r in b.roads]))
    xc = np.concatenate([r.ref.xy for r in c.roads])
    assert xa.shape != xc.shape or not np.allclose(xa, xc)
    starts = np.array([generate_highway_map(s).roads[0].ref.xy[0] for s in range(10)])
    assert np.abs(starts).max() > 500.0  # random offsets, not all at the origin
    yaws = np.array([generate_highway_map(s).roads[0].ref.heading[0] for s in range(10)])
    assert np.ptp(np.mod(yaws, 2 * np.pi)) > 1.0  # random rotations


def test_speed_limit_known_share():
    """A share of the maps exports no speed limit (as many recorded maps); the share changes nothing else."""
    known = [generate_highway_map(s).speed_limit_known for s in range(40)]
    assert 8 <= sum(known) <= 32  # the default 0.5: both kinds, in about equal numbers
    for share, expected in ((0.0, None), (1.0, True)):
        cfg = HighwayMapConfig(speed_limit_known_share=share)
        for seed in range(4):
            m, ref = generate_highway_map(seed, cfg), generate_highway_map(seed)
            assert np.array_equal(
                np.concatenate([r.ref.xy for r in m.roads]), np.concatenate([r.ref.xy for r in ref.roads])
            )
            limits = {lane.speed_limit for lane in m.to_map_elements().lanes}
            if expected is None:
                assert limits == {None}
            else:
                assert None not in limits and min(limits) > 10


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(num_lanes=(0, 2)), "num_lanes"),
        (dict(num_lanes=(3, 2)), "num_lanes"),
        (dict(num_junctions=(-1, 2)), "num_junctions"),
        (dict(lane_width=(-3.5, 3.8)), "lane_width"),
        (dict(main_length=(100.0, 200.0)), "main_length"),
        (dict(min_radius=0.0), "min_radius"),
        (dict(junction_weights=(0.0, 0.0, 0.0)), "junction_weights"),
        (dict(speed_limit_known_share=1.5), "speed_limit_known_share"),
        (dict(speed_limit_known_share=float("nan")), "speed_limit_known_share"),
    ],
)
def test_bad_config(kwargs, name):
    with pytest.raises(ValueError, match=name):
        generate_highway_map(0, HighwayMapConfig(**kwargs))
