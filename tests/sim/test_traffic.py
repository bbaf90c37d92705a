import numpy as np
import pytest

from pyg_gorela.sim import TrafficConfig, TrafficSimulator, generate_highway_map
from pyg_gorela.sim.checks import boxes_overlap, find_overlaps, tracks_by_vehicle

SEEDS = [0, 1, 4, 5, 7, 11]
STEPS = 400


#: The motion itself: the default traffic (congestion, lateral wander) without observation noise, so that
#: the recorded poses are the vehicles' true poses.
NOISE_FREE = TrafficConfig(position_noise=(0.0, 0.0), heading_noise=(0.0, 0.0))


@pytest.fixture(scope="module")
def run():
    maps = [generate_highway_map(s) for s in SEEDS]
    sim = TrafficSimulator(maps, [100 + s for s in SEEDS], NOISE_FREE)
    rec = sim.run(STEPS, record_from=100)
    return maps, sim, rec, rec.table()


def _rows_by_key(tab):
    return {(int(m), int(u), int(t)): i for i, (m, u, t) in enumerate(zip(tab["map"], tab["uid"], tab["step"]))}


def test_observation_noise_is_on_the_recording_only(run):
    maps, _, _, clean = run
    cfg = TrafficConfig(position_noise=(0.02, 0.02), heading_noise=(0.01, 0.01))
    sim = TrafficSimulator(maps, [100 + s for s in SEEDS], cfg)
    noisy = sim.run(STEPS, record_from=100).table()
    # the same motion (noise never enters the simulation), observed with the configured noise
    assert np.array_equal(noisy["s"], clean["s"]) and np.array_equal(noisy["v"], clean["v"])
    dx = np.concatenate([noisy["x"] - clean["x"], noisy["y"] - clean["y"]])
    assert 0.019 < dx.std() < 0.021 and abs(dx.mean()) < 0.001
    dyaw = np.angle(np.exp(1j * (noisy["yaw"] - clean["yaw"])))
    assert 0.0095 < dyaw.std() < 0.0105
    again = TrafficSimulator(maps, [100 + s for s in SEEDS], cfg).run(STEPS, record_from=100).table()
    assert np.array_equal(again["x"], noisy["x"])  # counter-based: the same noise every time


def test_congestion_slows_traffic_and_free_flow_keeps_lane_centres():
    maps = [generate_highway_map(s) for s in SEEDS]
    keys = [100 + s for s in SEEDS]
    jam = TrafficSimulator(maps, keys, TrafficConfig(congestion_share=1.0)).run(300, record_from=200).table()
    free_sim = TrafficSimulator(maps, keys, TrafficConfig.free_flow())
    free = free_sim.run(300, record_from=200).table()
    assert not free_sim.congested.any() and free_sim.exit_jam.sum() == 0
    assert np.median(jam["v"]) < 0.75 * np.median(free["v"])
    # free flow: every vehicle not changing lanes drives on its lane centre
    net = free_sim.net
    steady = free["changing"] == 0
    assert np.abs(free["d"][steady] - net.ls_center[free["ls"][steady].astype(np.int64)]).max() < 1e-9
    w, _ = free_sim.wander()
    assert np.abs(w).max() == 0.0


def test_lateral_wander_stays_inside_the_lane(run):
    _, sim, _, _ = run
    w, w_dot = sim.wander()
    room = 0.5 * (sim.net.road_width[sim.road] - sim.width) - 0.05 + 1e-9
    assert (np.abs(w) <= room).all() and np.abs(w).max() > 0.2
    assert np.isfinite(w_dot).all() and (w_dot[sim.v == 0] == 0).all()  # a standing car does not weave


def test_box_overlap_detector():
    c = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    other = np.array([[4.0, 0.0], [5.0, 0.0], [3.0, 2.5]])
    size = np.array([[4.5, 2.0]] * 3)
    yaw = np.zeros(3)
    # touching boxes 4 m apart overlap, 5 m apart do not; rotated by 90 deg the third one reaches in
    hit = boxes_overlap(c, yaw, size, other, np.array([0.0, 0.0, np.pi / 2]), size)
    assert hit.tolist() == [True, False, True]
    tab = dict(
        map=np.zeros(2, np.int64),
        step=np.zeros(2, np.int64),
        x=np.array([0.0, 3.0]),
        y=np.zeros(2),
        yaw=np.zeros(2),
        length=np.full(2, 4.5),
        width=np.full(2, 2.0),
    )
    assert len(find_overlaps(tab)) == 1


def test_no_overlaps(run):
    _, _, _, tab = run
    assert len(tab["x"]) > 10000
    assert len(find_overlaps(tab)) == 0


def test_physical_bounds(run):
    _, sim, _, tab = run
    assert tab["v"].min() >= 0.0 and tab["v"].max() <= 45.0
    assert tab["a"].min() >= -sim.cfg.max_decel - 1e-9 and tab["a"].max() <= 3.5
    for rows in tracks_by_vehicle(tab):
        if len(rows) < 3:
            continue
        xy = np.stack([tab["x"][rows], tab["y"][rows]], 1)
        speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / sim.cfg.dt
        assert np.abs(speed - tab["v"][rows][1:]).max() < 1.5  # positions move at the reported speed
        acc = np.diff(speed) / sim.cfg.dt
        assert np.abs(acc).max() < 12.0
        # heading follows the direction of travel
        moving = speed > 2.0
        heading = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
        err = np.angle(np.exp(1j * (heading - tab["yaw"][rows][:-1])))
        assert np.abs(err[moving]).max(initial=0.0) < 0.1  # (a car queued in a jam may never move)


def test_lane_changes_take_seconds(run):
    _, sim, _, tab = run
    net = sim.net
    durations = []
    for rows in tracks_by_vehicle(tab):
        ch = tab["changing"][rows].astype(int)
        edges = np.diff(np.concatenate([[0], ch, [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        for a, b in zip(starts, ends):
            if a == 0 or b >= len(rows):
                continue  # cut by the recording window or by the vehicle leaving
            durations.append((b - a) * sim.cfg.dt)
            d = tab["d"][rows][a - 1 : b + 1]
            same_road = np.diff(tab["road"][rows][a - 1 : b + 1]) == 0  # d is relative to the road's reference
            lat = np.abs(np.diff(d))[same_road] / sim.cfg.dt
            assert lat.max() < 2.5  # a smooth lateral motion, never a jump
        # the lateral offset is always a lane centre or between two
    assert len(durations) > 50
    assert min(durations) >= 2.9
    steady = ~tab["changing"].astype(bool)
    assert np.allclose(tab["d"][steady], net.ls_center[tab["ls"][steady]])


def test_vehicles_stay_on_the_road(run):
    maps, _, _, tab = run
    for m, hmap in enumerate(maps):
        me = hmap.to_map_elements(point_spacing=1.0)
        lanes = np.concatenate([l.centerline for l in me.lanes])
        sel = np.flatnonzero(tab["map"] == m)[::7]
        xy = np.stack([tab["x"][sel], tab["y"][sel]], 1)
        d = np.min(np.linalg.norm(xy[:, None] - lanes[None], axis=-1), axis=1)
        assert d.max() <= 0.5 * hmap.roads[0].width + 0.3


def test_traffic_is_interactive(run):
    _, _, rec, tab = run
    kinds, counts = np.unique(rec.events[:, 3], return_counts=True)
    ev = dict(zip(kinds.tolist(), counts.tolist()))
    assert ev.get(10, 0) > 20  # discretionary lane changes
    assert ev.get(11, 0) > 5  # mandatory ones (routes)
    assert ev.get(12, 0) > 0  # merges from acceleration lanes
    assert ev.get(22, 0) + ev.get(23, 0) > 0  # exits / fork branches taken
    assert {0, 2, 4} <= set(np.unique(tab["type"]).tolist())  # cars, motorcycles, trucks


def test_batch_independent():
    """A map's traffic is the same simulated alone or together with other maps (counter-based RNG)."""
    maps = [generate_highway_map(s) for s in (3, 9)]
    together = TrafficSimulator(maps, [1, 2]).run(150).table()
    alone = TrafficSimulator(maps[1:], [2]).run(150).table()
    sel = together["map"] == 1
    for k in ("uid", "step", "x", "y", "yaw", "v"):
        assert np.array_equal(together[k][sel], alone[k]), k


def test_record_steps_is_a_subset_of_the_full_recording():
    """Recording only some steps records exactly those rows of a full recording (the same traffic)."""
    maps = [generate_highway_map(3)]
    full = TrafficSimulator(maps, [1]).run(60).table()
    steps = [0, 7, 33, 60]
    some = TrafficSimulator(maps, [1]).run(60, record_steps=steps).table()
    sel = np.isin(full["step"], steps)
    assert sorted(set(some["step"].tolist())) == steps
    for k in ("uid", "step", "x", "y", "yaw", "v", "vx"):
        assert np.array_equal(full[k][sel], some[k]), k
    with pytest.raises(ValueError, match="record_steps"):
        TrafficSimulator(maps, [1]).run(10, record_steps=[11])


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(dt=0.0), "dt"),
        (dict(flow=(-0.1, 0.2)), "flow"),
        (dict(exit_probability=(0.2, 1.5)), "exit_probability"),
        (dict(type_mix=(0.5, 0.5, 0.5)), "type_mix"),
    ],
)
def test_bad_config(kwargs, name):
    with pytest.raises(ValueError, match=name):
        TrafficSimulator([generate_highway_map(0)], [0], TrafficConfig(**kwargs))
