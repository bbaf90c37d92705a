"""The CommonRoad reader as it was written on ``commonroad-io``: the reference that the package's own XML reader
(:func:`pyg_gorela.datasets.commonroad.read_commonroad`) is compared against in tests/datasets/test_commonroad.py.
Kept here, not in the package, so that reading CommonRoad needs no commonroad-io. Importable from any test:
pytest puts this folder on sys.path when it loads tests/conftest.py."""

import math
import os.path as osp
from typing import Any, Dict, Optional, Tuple
from xml.etree import ElementTree

import numpy as np
from commonroad.common.reader.file_reader_xml import XMLFileReader

from pyg_gorela.data.map import Crosswalk, Lane, MapElements
from pyg_gorela.data.tracks import OBJECT_TYPES, default_box_size
from pyg_gorela.datasets.commonroad import (
    LINE_MARKING_PATTERNS,
    OBSTACLE_TYPES,
    CommonRoadReadError,
    CommonRoadScenario,
    NoLaneletsError,
    ResampleError,
    TrackRecording,
    _parse_xml,
)


def _float(value: Any) -> float:
    """An exact value, or the middle of a CommonRoad interval."""
    if value is None:
        return float("nan")
    if hasattr(value, "start") and hasattr(value, "end"):
        return 0.5 * (float(value.start) + float(value.end))
    return float(value)


def _position(value: Any) -> np.ndarray:
    if value is None:
        return np.full(2, np.nan)
    if hasattr(value, "center"):  # a shape (uncertain position)
        return np.asarray(value.center, dtype=np.float64)[:2]
    return np.asarray(value, dtype=np.float64)[:2]


def _speed_limits(network) -> Dict[int, float]:
    """Lanelet id -> the lowest maximum speed (m/s) of the traffic signs it references."""
    signs = {s.traffic_sign_id: s for s in network.traffic_signs}
    out: Dict[int, float] = {}
    for lanelet in network.lanelets:
        for sid in lanelet.traffic_signs or ():
            for el in getattr(signs.get(sid), "traffic_sign_elements", ()):
                if el.traffic_sign_element_id.name == "MAX_SPEED" and el.additional_values:
                    try:
                        v = float(el.additional_values[0])
                    except ValueError:
                        continue
                    if math.isfinite(v) and v >= 0:
                        out[lanelet.lanelet_id] = min(v, out.get(lanelet.lanelet_id, math.inf))
    return out


def _mark(marking: Any, yellow: bool) -> str:
    pattern = LINE_MARKING_PATTERNS.get(getattr(marking, "value", "unknown"), "UNKNOWN")
    if pattern in ("NONE", "UNKNOWN"):
        return pattern
    return f"{pattern}_{'YELLOW' if yellow else 'WHITE'}"


def commonroad_map(network, yellow_left_edge: bool = True) -> Tuple[MapElements, int]:
    r"""Turn a ``commonroad-io`` ``LaneletNetwork`` into :class:`~pyg_gorela.data.MapElements`.

    Each lanelet becomes a :class:`~pyg_gorela.data.Lane` of the same id: centre vertices (the mean of the
    left and right vertices where the file has none), left / right vertices as boundaries, width the mean
    distance between paired left and right vertices, successors and predecessors, left / right neighbours
    only where the adjacent lanelet runs the same direction, speed limit from ``MAX_SPEED`` traffic signs.
    Lanelet types: ``bicycleLane`` -> ``"BIKE"``, ``busLane`` / ``busStop`` -> ``"BUS"``, ``crosswalk``
    lanelets become :class:`~pyg_gorela.data.Crosswalk` polygons (left vertices + reversed right ones),
    ``sidewalk`` lanelets are left out, every other type is ``"VEHICLE"``; ``intersection`` lanelets and the
    outgoing lanelets of an intersection's incomings are ``is_intersection``. Line markings map to patterns
    by :obj:`LINE_MARKING_PATTERNS`; CommonRoad has no colour, so with ``yellow_left_edge`` (the US
    convention: yellow separates opposing traffic and marks the left edge of a one-way roadway) a lanelet's
    left line is yellow where it has no same-direction left neighbour, and every other line is white.
    References to lanelets that are not lanes (missing, crosswalks, sidewalks) are dropped (the documented
    repair :meth:`~pyg_gorela.data.MapElements.drop_dangling_references`).

    Returns:
        ``(map, num_dropped_references)``.
    """
    limits = _speed_limits(network)
    in_intersection = set()
    for inter in network.intersections:
        for inc in inter.incomings:
            for name in ("outgoing_right", "outgoing_straight", "outgoing_left"):
                in_intersection.update(getattr(inc, name, None) or ())
    lanes, crosswalks = [], []
    for ll in network.lanelets:
        types = {t.value for t in (ll.lanelet_type or ())}
        left = np.asarray(ll.left_vertices, dtype=np.float64)[:, :2]
        right = np.asarray(ll.right_vertices, dtype=np.float64)[:, :2]
        if "crosswalk" in types:
            crosswalks.append(Crosswalk(id=ll.lanelet_id, polygon=np.concatenate([left, right[::-1]])))
            continue
        if "sidewalk" in types:
            continue
        center = ll.center_vertices
        center = (
            (left + right) / 2.0 if center is None or len(center) == 0 else np.asarray(center, dtype=np.float64)[:, :2]
        )
        width = float(np.linalg.norm(left - right, axis=1).mean()) if len(left) == len(right) else None
        ln = ll.adj_left if ll.adj_left is not None and ll.adj_left_same_direction else None
        rn = ll.adj_right if ll.adj_right is not None and ll.adj_right_same_direction else None
        lanes.append(
            Lane(
                id=ll.lanelet_id,
                centerline=center,
                left_boundary=left,
                right_boundary=right,
                successors=list(ll.successor or []),
                predecessors=list(ll.predecessor or []),
                left_neighbor=ln,
                right_neighbor=rn,
                lane_type="BIKE" if "bicycleLane" in types else "BUS" if types & {"busLane", "busStop"} else "VEHICLE",
                left_mark=_mark(ll.line_marking_left_vertices, yellow_left_edge and ln is None),
                right_mark=_mark(ll.line_marking_right_vertices, False),
                is_intersection="intersection" in types or ll.lanelet_id in in_intersection,
                speed_limit=limits.get(ll.lanelet_id),
                width=width if width and math.isfinite(width) else None,
            )
        )
    if not lanes:
        raise NoLaneletsError("the scenario has no drivable lanelet (only crosswalks or sidewalks)")
    return MapElements(lanes=lanes, crosswalks=crosswalks).drop_dangling_references()


def _box(shape: Any) -> Optional[Tuple[float, float]]:
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width)
    if hasattr(shape, "radius"):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius)
    if hasattr(shape, "vertices"):
        v = np.asarray(shape.vertices, dtype=np.float64)
        ext = v.max(0) - v.min(0)
        return float(ext[0]), float(ext[1])
    return None


def commonroad_recording(scenario) -> TrackRecording:
    r"""The dynamic obstacles of a ``commonroad-io`` ``Scenario`` as a :class:`TrackRecording`, in obstacle
    id order: position, orientation and speed (CommonRoad's ``velocity``, along the heading) of the initial
    state and of every state of the trajectory prediction, at the scenario's ``dt``. Types map by
    :obj:`OBSTACLE_TYPES`; sizes are the shape's length and width (a circle's diameter, a polygon's
    extent; else the type's default). A missing orientation is taken from the direction of motion, a
    missing speed from the motion along the heading."""
    obstacles = sorted(scenario.dynamic_obstacles, key=lambda o: o.obstacle_id)
    states_of = []
    for o in obstacles:
        states = [o.initial_state]
        traj = getattr(o.prediction, "trajectory", None)
        if traj is not None:
            states += [s for s in traj.state_list if s.time_step > o.initial_state.time_step]
        states_of.append(states)
    t_max = max((int(_float(s.time_step)) for st in states_of for s in st), default=0)
    a, t = len(obstacles), t_max + 1
    pos, yaw, speed = np.zeros((a, t, 2)), np.zeros((a, t)), np.zeros((a, t))
    seen = np.zeros((a, t), dtype=bool)
    lookup = {name: i for i, name in enumerate(OBJECT_TYPES)}
    otype = np.array([lookup[OBSTACLE_TYPES.get(o.obstacle_type.value, "unknown")] for o in obstacles], dtype=np.int64)
    size = default_box_size(otype) if a else np.zeros((0, 2))
    for i, (o, states) in enumerate(zip(obstacles, states_of)):
        box = _box(o.obstacle_shape)
        if box is not None and all(math.isfinite(b) and b > 0 for b in box):
            size[i] = box
        for s in states:
            k = int(_float(s.time_step))
            if k < 0:
                continue
            p = _position(getattr(s, "position", None))
            if not np.isfinite(p).all():
                continue
            pos[i, k], seen[i, k] = p, True
            yaw[i, k] = _float(getattr(s, "orientation", None))
            speed[i, k] = _float(getattr(s, "velocity", None))
        # fill missing orientations / speeds from the motion between consecutive observed steps
        ks = np.flatnonzero(seen[i])
        if len(ks) and (np.isnan(yaw[i, ks]).any() or np.isnan(speed[i, ks]).any()):
            d = np.gradient(pos[i, ks], ks * scenario.dt, axis=0) if len(ks) > 1 else np.zeros((1, 2))
            heading = np.arctan2(d[:, 1], d[:, 0])
            yaw[i, ks] = np.where(np.isnan(yaw[i, ks]), heading, yaw[i, ks])
            along = (d * np.stack([np.cos(yaw[i, ks]), np.sin(yaw[i, ks])], -1)).sum(-1)
            speed[i, ks] = np.where(np.isnan(speed[i, ks]), along, speed[i, ks])
    return TrackRecording(
        track_ids=[str(o.obstacle_id) for o in obstacles],
        object_type=otype,
        size=size,
        position=pos,
        yaw=yaw,
        speed=speed,
        observed=seen,
        dt=float(scenario.dt),
    )


def read_with_commonroad_io(path: str, yellow_left_edge: bool = True) -> CommonRoadScenario:
    r"""Read a CommonRoad XML scenario (2018b or 2020a) into the map and a :class:`TrackRecording`.

    Raises:
        NotCommonRoadError: the XML is not a CommonRoad scenario of a supported version.
        TruncatedXMLError: the file is not well-formed XML.
        NoLaneletsError: the scenario has no drivable lanelet.
        CommonRoadReadError: ``commonroad-io`` rejects the file (its message is kept).
    """
    root, dropped_obstacles = _parse_xml(path)
    try:
        scenario, _ = XMLFileReader(ElementTree.tostring(root)).open()
    except Exception as e:  # noqa: BLE001 - commonroad-io asserts on invalid files
        raise CommonRoadReadError(f"commonroad-io could not read '{path}': {type(e).__name__}: {e}") from e
    dt = float(scenario.dt) if scenario.dt is not None else float("nan")
    if not (math.isfinite(dt) and dt > 0):
        raise ResampleError(f"'{path}': time step size (timeStepSize) must be a finite number > 0, got {dt}")
    m, dropped_refs = commonroad_map(scenario.lanelet_network, yellow_left_edge=yellow_left_edge)
    sid = str(scenario.scenario_id) or osp.splitext(osp.basename(path))[0]
    return CommonRoadScenario(
        scenario_id=sid,
        map=m,
        recording=commonroad_recording(scenario),
        repairs=dict(dropped_obstacles=dropped_obstacles, dropped_references=dropped_refs),
    )
