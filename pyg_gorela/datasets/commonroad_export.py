"""HighwaySim (or any map and recording of the library) written as a CommonRoad XML scenario.

The writer is ``commonroad-io``'s own (the ``commonroad`` extra), so the files are read by CommonRoad's tools
and planners and by :class:`~pyg_gorela.datasets.CommonRoad`; reading an exported HighwaySim run with
:obj:`~pyg_gorela.datasets.HIGHWAY_SIM_PROTOCOL` gives back HighwaySim's scenes (``docs/data.md``).
"""

from __future__ import annotations

import os
import os.path as osp
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from pyg_gorela.data.map import MapElements, resample_polyline_count
from pyg_gorela.data.tracks import OBJECT_TYPES
from pyg_gorela.datasets.commonroad import TrackRecording

#: Mark pattern of :obj:`~pyg_gorela.data.MARK_TYPES` (colour removed) -> CommonRoad ``LineMarking`` value.
MARK_PATTERN_TO_LINE_MARKING: Dict[str, str] = {
    "SOLID": "solid",
    "DASHED": "dashed",
    "DOUBLE_SOLID": "solid_solid",
    "DOUBLE_DASH": "dashed_dashed",
    "SOLID_DASH": "solid_dashed",
    "DASH_SOLID": "dashed_solid",
    "NONE": "no_marking",
    "UNKNOWN": "unknown",
}

#: :obj:`~pyg_gorela.data.OBJECT_TYPES` name -> CommonRoad ``ObstacleType`` value.
OBJECT_TYPE_TO_OBSTACLE: Dict[str, str] = {
    "vehicle": "car",
    "pedestrian": "pedestrian",
    "motorcyclist": "motorcycle",
    "cyclist": "bicycle",
    "bus": "bus",
    "static": "unknown",
    "background": "unknown",
    "construction": "constructionZone",
    "riderless_bicycle": "bicycle",
    "unknown": "unknown",
}

#: Decimals written for every float: positions survive the round trip to 1e-9 m (commonroad-io's default, 4,
#: truncates to 0.1 mm).
DECIMALS = 10


def _pattern(mark: str) -> str:
    for colour in ("_WHITE", "_YELLOW", "_BLUE"):
        if mark.endswith(colour):
            return mark[: -len(colour)]
    return mark


def _boundaries(lane) -> Tuple[np.ndarray, np.ndarray]:
    """Left and right vertices paired with the centre vertices (CommonRoad pairs them): the lane's own
    boundaries where they have the centreline's point count, else resampled, else offset by half the width."""
    c = lane.centerline
    out = []
    for side, sign in (("left_boundary", 1.0), ("right_boundary", -1.0)):
        b = getattr(lane, side)
        if b is None:
            d = np.gradient(c, axis=0)
            n = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1, keepdims=True)
            b = c + sign * 0.5 * lane.resolved_width() * n
        elif len(b) != len(c):
            b = resample_polyline_count(b, len(c))
        out.append(np.ascontiguousarray(b, dtype=np.float64))
    return out[0], out[1]


def to_commonroad(
    map_elements: MapElements,
    recording: Optional[TrackRecording] = None,
    dt: float = 0.1,
    map_name: str = "HighwaySim",
    map_id: int = 1,
    lanelet_type: str = "highway",
    source: str = "pyg-gorela HighwaySim",
    tags: Sequence[str] = ("highway", "multi_lane", "simulated"),
):
    r"""Build a ``commonroad-io`` ``Scenario`` from a map and (optionally) a recording.

    Lanes become lanelets of the same id (ids must be >= 0): centre, left and right vertices (see
    :func:`_boundaries`), successors, predecessors, same-direction neighbours, line markings by pattern
    (:obj:`MARK_PATTERN_TO_LINE_MARKING`; CommonRoad has no colour), lanelet type ``lanelet_type`` for
    ``"VEHICLE"`` lanes (``bicycleLane`` / ``busLane`` for the others; ``intersection`` added where
    ``is_intersection``), speed limits as ``MAX_SPEED`` traffic signs (m/s). Crosswalks become ``crosswalk``
    lanelets whose left and right vertices are the two halves of the polygon. Every track becomes a
    dynamic obstacle (type by :obj:`OBJECT_TYPE_TO_OBSTACLE`, a rectangle of its size) whose states are its
    observed steps: position, orientation and the velocity along the heading. ``tags`` are CommonRoad
    ``Tag`` values. Obstacle and sign ids follow
    the lanelet ids (CommonRoad ids are unique over all elements), in track order.

    Raises:
        ValueError: a lane id is negative, or a track's observed steps have a gap (CommonRoad trajectories
            have one state per time step).
    """
    from commonroad.common.common_lanelet import LaneletType, LineMarking
    from commonroad.common.common_scenario import FileInformation, ScenarioID

    try:  # commonroad-io >= 2026
        from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape as Rectangle
    except ImportError:  # earlier releases
        from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, Tag
    from commonroad.scenario.state import ExtendedPMState, InitialState
    from commonroad.scenario.traffic_sign import TrafficSign, TrafficSignElement, TrafficSignIDZamunda
    from commonroad.scenario.trajectory import Trajectory

    if recording is not None:
        dt = recording.dt
    ids = map_elements.lane_ids + [cw.id for cw in map_elements.crosswalks]
    if min(ids, default=0) < 0:
        raise ValueError(f"lane and crosswalk ids must be >= 0 to be CommonRoad ids, got {min(ids)}")
    next_id = 10 ** len(str(max(ids, default=0) + 1))  # obstacles and signs after every lanelet id
    scenario = Scenario(
        dt=float(dt),
        scenario_id=ScenarioID(country_id="ZAM", map_name=map_name, map_id=int(map_id)),
        file_information=FileInformation(source=source),
        tags={Tag(t) for t in tags},
    )
    lane_types = {"VEHICLE": LaneletType(lanelet_type), "BIKE": LaneletType.BICYCLE_LANE, "BUS": LaneletType.BUS_LANE}
    lanelets, by_limit = [], {}
    for lane in map_elements.lanes:
        left, right = _boundaries(lane)
        types = {lane_types[lane.lane_type]} | ({LaneletType.INTERSECTION} if lane.is_intersection else set())
        lanelets.append(
            Lanelet(
                left_vertices=left,
                center_vertices=lane.centerline.copy(),
                right_vertices=right,
                lanelet_id=lane.id,
                predecessor=list(lane.predecessors),
                successor=list(lane.successors),
                adjacent_left=lane.left_neighbor,
                adjacent_left_same_direction=True if lane.left_neighbor is not None else None,
                adjacent_right=lane.right_neighbor,
                adjacent_right_same_direction=True if lane.right_neighbor is not None else None,
                line_marking_left_vertices=LineMarking(MARK_PATTERN_TO_LINE_MARKING[_pattern(lane.left_mark)]),
                line_marking_right_vertices=LineMarking(MARK_PATTERN_TO_LINE_MARKING[_pattern(lane.right_mark)]),
                lanelet_type=types,
            )
        )
        if lane.speed_limit is not None:
            by_limit.setdefault(float(lane.speed_limit), []).append(lane)
    for cw in map_elements.crosswalks:
        p = cw.polygon if len(cw.polygon) % 2 == 0 else np.concatenate([cw.polygon, cw.polygon[:1]])
        half = len(p) // 2
        left, right = p[:half], p[half:][::-1]
        lanelets.append(
            Lanelet(
                left_vertices=left,
                center_vertices=(left + right) / 2,
                right_vertices=right,
                lanelet_id=cw.id,
                lanelet_type={LaneletType.CROSSWALK},
            )
        )
    scenario.add_objects(lanelets)
    for limit, lanes in sorted(by_limit.items()):
        sign = TrafficSign(
            next_id,
            [TrafficSignElement(TrafficSignIDZamunda.MAX_SPEED, [repr(limit)])],
            first_occurrence={lane.id for lane in lanes},
            position=lanes[0].centerline[0].copy(),
            virtual=True,
        )
        scenario.add_objects(sign, lanelet_ids={lane.id for lane in lanes})
        next_id += 1
    if recording is None:
        return scenario
    lookup = {v.value: v for v in ObstacleType}
    for i, tid in enumerate(recording.track_ids):
        steps = np.flatnonzero(recording.observed[i])
        if len(steps) == 0:
            continue
        if (np.diff(steps) != 1).any():
            raise ValueError(
                f"track {tid!r}: observed steps have a gap; a CommonRoad trajectory needs one state per time step"
            )
        states = [
            dict(
                position=recording.position[i, k].copy(),
                orientation=float(recording.yaw[i, k]),
                velocity=float(recording.speed[i, k]),
                time_step=int(k),
            )
            for k in steps
        ]
        shape = Rectangle(length=float(recording.size[i, 0]), width=float(recording.size[i, 1]))
        init = InitialState(acceleration=0.0, yaw_rate=0.0, slip_angle=0.0, **states[0])
        prediction = None
        if len(states) > 1:
            prediction = TrajectoryPrediction(
                Trajectory(int(steps[1]), [ExtendedPMState(**s) for s in states[1:]]), shape
            )
        otype = lookup[OBJECT_TYPE_TO_OBSTACLE[OBJECT_TYPES[int(recording.object_type[i])]]]
        scenario.add_objects(DynamicObstacle(next_id, otype, shape, init, prediction))
        next_id += 1
    return scenario


def write_commonroad(
    scenario, path: str, author: str = "pyg-gorela", affiliation: str = "", source: str = "pyg-gorela HighwaySim"
) -> str:
    """Write a ``commonroad-io`` ``Scenario`` as CommonRoad XML (2020a) at ``path`` (overwritten), with
    :obj:`DECIMALS` decimals. Returns ``path``."""
    from commonroad.common.file_writer import CommonRoadFileWriter, FileFormat, OverwriteExistingFile
    from commonroad.planning.planning_problem import PlanningProblemSet
    from commonroad.scenario.scenario import Tag

    os.makedirs(osp.dirname(osp.abspath(path)), exist_ok=True)
    writer = CommonRoadFileWriter(
        scenario,
        PlanningProblemSet(),
        author=author,
        affiliation=affiliation,
        source=source,
        tags=set(scenario.tags or ()) or {Tag.SIMULATED},
        decimal_precision=DECIMALS,
        file_format=FileFormat.XML,
    )
    tmp = f"{path}.tmp{os.getpid()}"
    writer.write_to_file(tmp, OverwriteExistingFile.ALWAYS, check_validity=False)
    _restore_adjacency_to_lanelet_zero(scenario, tmp)
    os.replace(tmp, path)
    return path


def _restore_adjacency_to_lanelet_zero(scenario, path: str) -> None:
    """commonroad-io's XML writer tests ``if lanelet.adj_left:``, so a neighbour of id 0 is not written; add
    those ``adjacentLeft`` / ``adjacentRight`` elements where the schema puts them (after the bounds,
    predecessors and successors)."""
    from xml.etree import ElementTree

    missing = [
        (ll.lanelet_id, tag, same)
        for ll in scenario.lanelet_network.lanelets
        for tag, adj, same in (
            ("adjacentLeft", ll.adj_left, ll.adj_left_same_direction),
            ("adjacentRight", ll.adj_right, ll.adj_right_same_direction),
        )
        if adj == 0
    ]
    if not missing:
        return
    tree = ElementTree.parse(path)
    nodes = {int(el.get("id")): el for el in tree.getroot().findall("lanelet")}
    for lid, tag, same in missing:
        el = nodes[lid]
        before = ("leftBound", "rightBound", "predecessor", "successor", "adjacentLeft")
        pos = max((i for i, child in enumerate(el) if child.tag in before), default=-1) + 1
        el.insert(pos, ElementTree.Element(tag, ref="0", drivingDir="same" if same else "opposite"))
    tree.write(path, encoding="UTF-8", xml_declaration=True)


def recording_from_simulation(rec, map_index: int = 0, dt: float = 0.1) -> TrackRecording:
    r"""The vehicles of map ``map_index`` of a simulator :class:`~pyg_gorela.sim.Recording` (recorded at every
    step) as a :class:`~pyg_gorela.datasets.commonroad.TrackRecording`: step 0 is the first recorded step,
    tracks in uid order, speed the velocity's component along the heading."""
    tab = rec.table()
    rows = np.flatnonzero(tab["map"] == map_index)
    if len(rows) == 0:
        raise ValueError(f"the recording has no vehicle on map {map_index}")
    step = tab["step"][rows].astype(np.int64)
    step = step - step.min()
    uids, a = np.unique(tab["uid"][rows], return_inverse=True)
    n, t = len(uids), int(step.max()) + 1
    pos, yaw, speed = np.zeros((n, t, 2)), np.zeros((n, t)), np.zeros((n, t))
    seen = np.zeros((n, t), bool)
    pos[a, step, 0], pos[a, step, 1] = tab["x"][rows], tab["y"][rows]
    yaw[a, step] = tab["yaw"][rows]
    speed[a, step] = tab["vx"][rows] * np.cos(tab["yaw"][rows]) + tab["vy"][rows] * np.sin(tab["yaw"][rows])
    seen[a, step] = True
    first = np.zeros(n, np.int64)
    first[a[::-1]] = rows[::-1]  # each vehicle's first row
    return TrackRecording(
        track_ids=[str(int(u)) for u in uids],
        object_type=tab["type"][first].astype(np.int64),
        size=np.stack([tab["length"][first], tab["width"][first]], -1),
        position=pos,
        yaw=yaw,
        speed=speed,
        observed=seen,
        dt=float(dt),
    )


def export_highway_sim(
    path: str,
    seed: int = 0,
    split: str = "test",
    map_index: int = 0,
    protocol: Optional[Any] = None,
    map_config: Optional[Any] = None,
    traffic_config: Optional[Any] = None,
) -> Dict[str, Any]:
    r"""Simulate map ``map_index`` of a :class:`~pyg_gorela.datasets.HighwaySim` split (same seeds as the
    dataset with ``seed``) and write the map and every vehicle's states at every simulation step, from the
    first history step of its first scene to the last future step of its last scene, as CommonRoad XML.

    Read with :obj:`~pyg_gorela.datasets.HIGHWAY_SIM_PROTOCOL` (its ``stride`` is the protocol's
    ``scene_interval``), the file gives the ``scenes_per_map`` scenes HighwaySim cuts from that map with
    ``scene_radius=None`` (every vehicle of the map: a recording of the whole map).

    Returns:
        ``{"path", "duration", "num_vehicles", "num_lanes"}``.
    """
    from pyg_gorela.datasets.highway_sim import map_seeds
    from pyg_gorela.sim.highway_map import HighwayMapConfig, generate_highway_map
    from pyg_gorela.sim.scenes import SceneProtocol
    from pyg_gorela.sim.traffic import TrafficConfig, TrafficSimulator

    protocol = protocol or SceneProtocol()
    traffic_config = traffic_config or TrafficConfig()
    traffic_config.validate()
    map_seed, key = (int(x) for x in map_seeds(seed, split, map_index + 1)[map_index])
    hmap = generate_highway_map(map_seed, map_config or HighwayMapConfig())
    st = protocol.steps(traffic_config.dt)
    current = st["warmup"] + st["interval"] * np.arange(protocol.scenes_per_map)
    first = int(current[0]) - (st["num_history"] - 1) * st["history_stride"]
    last = int(current[-1]) + st["num_future"] * st["future_stride"]
    sim = TrafficSimulator([hmap], [key], traffic_config)
    rec = sim.run(last, record_from=first)
    recording = recording_from_simulation(rec, 0, traffic_config.dt)
    m = hmap.to_map_elements()
    scenario = to_commonroad(m, recording, map_name=f"HighwaySim{split.capitalize()}", map_id=map_index + 1)
    write_commonroad(scenario, path)
    return dict(path=path, duration=recording.duration, num_vehicles=len(recording.track_ids), num_lanes=len(m.lanes))
