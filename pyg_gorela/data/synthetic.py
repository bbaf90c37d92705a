"""Small synthetic maps and tracks: a four-way crossing with a crosswalk and a few agents, and tiling of a
map into a larger one. Used by the tests, the benchmark and the docs examples."""

from __future__ import annotations

import math

import numpy as np

from pyg_gorela.data.map import Crosswalk, Lane, MapElements
from pyg_gorela.data.tracks import OBJECT_TYPES, AgentTracks


def straight(p0, p1, n: int = 2) -> np.ndarray:
    """``n`` evenly spaced points from ``p0`` to ``p1``."""
    return np.linspace(np.asarray(p0, float), np.asarray(p1, float), n)


def crossing_map() -> MapElements:
    """A 4-way crossing: an east-west road of two opposite lanes (with boundaries and marks), a north-south
    lane crossing it at (0, 0), a right-turn successor, and a crosswalk across the east-west road."""
    ew = Lane(
        1,
        straight((-60, -1.75), (0, -1.75), 5),
        successors=[2, 5],
        left_neighbor=3,
        left_boundary=straight((-60, 0), (0, 0)),
        right_boundary=straight((-60, -3.5), (0, -3.5)),
        left_mark="DOUBLE_SOLID_YELLOW",
        right_mark="SOLID_WHITE",
        speed_limit=13.4,
    )
    ew2 = Lane(2, straight((0, -1.75), (60, -1.75), 4), predecessors=[1], width=3.0, left_mark="DASHED_WHITE")
    we = Lane(
        3,
        straight((60, 1.75), (-60, 1.75), 7),
        left_neighbor=1,
        lane_type="BUS",
        left_boundary=straight((60, 0), (-60, 0)),
        right_boundary=straight((60, 3.5), (-60, 3.5)),
    )
    ns = Lane(4, straight((0, 40), (0, -40), 3), is_intersection=True, lane_type="BIKE", right_mark="DASH_SOLID_WHITE")
    arc = np.array([[0 + 10 * math.sin(a), -1.75 - 10 + 10 * math.cos(a)] for a in np.linspace(0, math.pi / 2, 30)])
    turn = Lane(5, arc, predecessors=[1], is_intersection=True)  # right turn, radius 10
    cw = Crosswalk(7, np.array([[20.0, -4.0], [23.0, -4.0], [23.0, 4.0], [20.0, 4.0]]))
    return MapElements([ew, ew2, we, ns, turn], [cw])


def crossing_tracks(num_history: int = 20, num_future: int = 30, seed: int = 0) -> AgentTracks:
    """Four agents on the cross map: two moving east on lane 1 (one predicted, one with a gap and a late
    start), one moving south on lane 4, and one pedestrian; all observed at t = 0."""
    rng = np.random.default_rng(seed)
    T, F = num_history, num_future
    dt = 0.1
    t = (np.arange(T) - (T - 1)) * dt  # ... -0.1, 0
    tf = (np.arange(1, F + 1)) * dt
    starts = [
        (-40.0, -1.75, 0.0, 8.0),
        (-55.0, -1.75, 0.0, 5.0),
        (0.0, 30.0, -math.pi / 2, 6.0),
        (21.0, 3.0, -math.pi / 2, 1.2),
    ]
    pos, yaw, vel, fpos = [], [], [], []
    for x, y, h, v in starts:
        d = np.array([math.cos(h), math.sin(h)])
        wobble = rng.normal(scale=0.02, size=(T, 2))
        pos.append(np.array([x, y]) + t[:, None] * v * d + wobble)
        yaw.append(np.full(T, h) + rng.normal(scale=0.01, size=T))
        vel.append(np.tile(v * d, (T, 1)))
        fpos.append(np.array([x, y]) + tf[:, None] * v * d)
    observed = np.ones((4, T), dtype=bool)
    observed[1, :5] = False  # late start
    observed[1, 9:11] = False  # gap
    pos = np.stack(pos)
    pos[1, :5] = np.nan  # unobserved values must not matter
    fvalid = np.ones((4, F), dtype=bool)
    fvalid[3, -3:] = False  # pedestrian's track ends early: no goal
    return AgentTracks(
        track_ids=["a", "b", "c", "ped"],
        object_type=np.array([0, 0, 3, OBJECT_TYPES.index("pedestrian")]),
        history_position=pos,
        history_yaw=np.stack(yaw),
        history_velocity=np.stack(vel),
        history_observed=observed,
        size=np.array([[4.5, 2.0], [4.0, 1.8], [1.8, 0.7], [0.7, 0.7]]),
        predict=np.array([True, True, False, False]),
        future_position=np.stack(fpos),
        future_valid=fvalid,
        focal=np.array([True, False, False, False]),
    )


def tiled_map(m: MapElements, k: int, pitch: float = 1000.0) -> MapElements:
    """``k`` copies of ``m`` side by side (copy ``i`` shifted by ``i * pitch`` along x), lane and crosswalk
    ids offset so that they stay unique and the topology stays inside each copy."""
    lanes, crosswalks = [], []
    off = max(lane.id for lane in m.lanes) + 1
    coff = max([c.id for c in m.crosswalks], default=0) + 1
    for i in range(k):
        t = m.transform(0.0, (i * pitch, 0.0))
        for lane in t.lanes:
            lane.id += i * off
            lane.successors = [s + i * off for s in lane.successors]
            lane.predecessors = [p + i * off for p in lane.predecessors]
            lane.left_neighbor = None if lane.left_neighbor is None else lane.left_neighbor + i * off
            lane.right_neighbor = None if lane.right_neighbor is None else lane.right_neighbor + i * off
            lanes.append(lane)
        for c in t.crosswalks:
            c.id += i * coff
            crosswalks.append(c)
    return MapElements(lanes, crosswalks)
