"""CommonRoad scenarios: a reader into the containers and a PyG dataset of forecasting windows.

`CommonRoad <https://commonroad.in.tum.de>`_ publishes recorded traffic (NGSIM US-101 and I-80, highD-derived
scenarios, urban NGSIM, ...) with lanelet maps as XML (formats 2018b and 2020a). Files are read with the
standard library's XML parser: reading needs no extra (writing does: :mod:`pyg_gorela.datasets.commonroad_export`).
How lanelets, markings, obstacles and states map onto :class:`~pyg_gorela.data.MapElements` and
:class:`~pyg_gorela.data.AgentTracks` is documented in ``docs/data.md`` ("CommonRoad").
"""

from __future__ import annotations

import logging
import math
import os.path as osp
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Set, Tuple
from xml.etree import ElementTree
from xml.parsers import expat

import numpy as np
from torch_geometric.data import HeteroData

from pyg_gorela.data.map import Crosswalk, Lane, MapElements
from pyg_gorela.data.tracks import OBJECT_TYPES, AgentTracks, default_box_size
from pyg_gorela.datasets.processing import ProcessedDataset, check_positive, scene_graph_settings
from pyg_gorela.datasets.protocol import HIGHWAY_SIM_PROTOCOL, ForecastProtocol

log = logging.getLogger(__name__)

#: CommonRoad XML versions the reader reads.
SUPPORTED_VERSIONS = ("2018b", "2020a")

#: CommonRoad ``LineMarking`` value -> pattern of :obj:`~pyg_gorela.data.MARK_TYPES` (colour added by
#: :func:`commonroad_map`). Curbs carry no painted line.
LINE_MARKING_PATTERNS: Dict[str, str] = {
    "dashed": "DASHED",
    "broad_dashed": "DASHED",
    "solid": "SOLID",
    "broad_solid": "SOLID",
    "solid_solid": "DOUBLE_SOLID",
    "dashed_dashed": "DOUBLE_DASH",
    "solid_dashed": "SOLID_DASH",
    "dashed_solid": "DASH_SOLID",
    "curb": "NONE",
    "lowered_curb": "NONE",
    "no_marking": "NONE",
    "unknown": "UNKNOWN",
}

#: CommonRoad ``ObstacleType`` value -> :obj:`~pyg_gorela.data.OBJECT_TYPES` name (others: ``"unknown"``).
OBSTACLE_TYPES: Dict[str, str] = {
    "car": "vehicle",
    "truck": "vehicle",
    "taxi": "vehicle",
    "priorityVehicle": "vehicle",
    "parkedVehicle": "vehicle",
    "bus": "bus",
    "motorcycle": "motorcyclist",
    "bicycle": "cyclist",
    "pedestrian": "pedestrian",
    "constructionZone": "construction",
    "roadBoundary": "static",
    "building": "static",
    "pillar": "static",
    "median_strip": "static",
    "train": "unknown",
    "unknown": "unknown",
}


# --- errors --------------------------------------------------------------------------------------
class CommonRoadReadError(ValueError):
    """A CommonRoad file cannot be read or cut into windows; subclasses name the problem."""


class NotCommonRoadError(CommonRoadReadError):
    """The XML's root is not a ``<commonRoad>`` element of a supported version."""


class TruncatedXMLError(CommonRoadReadError):
    """The file is not well-formed XML (typically cut off while downloading or copying)."""


class NoLaneletsError(CommonRoadReadError):
    """The scenario has no drivable lanelet: a scene needs a map."""


class ResampleError(CommonRoadReadError):
    """The scenario's time step cannot be resampled to the protocol's rates."""


class RecordingTooShortError(CommonRoadReadError):
    """The recording is shorter than one window of the protocol, or no window has a scored agent."""


# --- containers ----------------------------------------------------------------------------------
@dataclass
class TrackRecording:
    r"""Every obstacle of a recording at every time step of the scenario (``dt`` apart, step 0 first).

    Args:
        track_ids (list[str]): Obstacle ids ``[A]``.
        object_type (np.ndarray): ``[A]`` int64 index into :obj:`~pyg_gorela.data.OBJECT_TYPES`.
        size (np.ndarray): ``[A, 2]`` float64 (length, width) metres.
        position (np.ndarray): ``[A, T, 2]`` float64 map frame.
        yaw (np.ndarray): ``[A, T]`` float64 radians.
        speed (np.ndarray): ``[A, T]`` float64 m/s along the heading (CommonRoad's ``velocity``).
        observed (np.ndarray): ``[A, T]`` bool; values elsewhere are zero and ignored.
        dt (float): Seconds between time steps.
    """

    track_ids: List[str]
    object_type: np.ndarray
    size: np.ndarray
    position: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    observed: np.ndarray
    dt: float

    @property
    def num_steps(self) -> int:
        return int(self.position.shape[1])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last time step."""
        return (self.num_steps - 1) * self.dt

    @property
    def velocity(self) -> np.ndarray:
        """``[A, T, 2]`` map-frame velocity: the speed along the heading."""
        return self.speed[..., None] * np.stack([np.cos(self.yaw), np.sin(self.yaw)], -1)


@dataclass
class CommonRoadScenario:
    """A read CommonRoad file: its id, map, recording and the repairs made while reading (``repairs``:
    ``dropped_obstacles`` (ids without states), ``dropped_references`` (successor / predecessor /
    neighbour ids naming no lanelet))."""

    scenario_id: str
    map: MapElements
    recording: TrackRecording
    repairs: Dict[str, Any] = field(default_factory=dict)


# --- reading -------------------------------------------------------------------------------------
# The CommonRoad XML is read with the standard library's ElementTree. Its expat parser never fetches external
# entities or DTDs (no file or network access); a file that declares a DTD is refused before parsing, so no
# internal entity can expand either (CommonRoad files have none: the format is an XML schema).
# Only what the dataset uses is read: the time step size, lanelets, traffic signs of maximum speed,
# intersections and dynamic obstacles; planning problems, traffic lights and static obstacles are ignored.

#: The ``trafficSignID`` of the maximum speed sign in each country ``commonroad-io`` knows (the country is the
#: benchmark ID's prefix; any other country reads German IDs). ``"274"`` (the German ID) means maximum speed
#: everywhere: some scenarios store it whatever their country.
MAX_SPEED_SIGN_IDS: Dict[str, str] = {
    "DEU": "274",
    "USA": "R2-1",
    "CHN": "274",
    "ESP": "r301",
    "RUS": "3.24",
    "ARG": "R15",
    "BEL": "C43",
    "FRA": "B14",
    "GRC": "Ρ-32",
    "HRV": "B31",
    "ITA": "274",
    "PRI": "R2-1",
}


class _RootReached(Exception):
    pass


def _refuse_dtd(raw: bytes, path: str) -> None:
    """Raise :class:`NotCommonRoadError` where the prolog (before the root element) declares a DTD."""

    def doctype(*_):
        raise NotCommonRoadError(
            f"'{path}' declares a DTD (<!DOCTYPE ...>): CommonRoad files have none, and its entities could "
            "expand without bound"
        )

    def root(*_):
        raise _RootReached  # the prolog is over: stop here, ElementTree parses the rest

    parser = expat.ParserCreate()
    parser.StartDoctypeDeclHandler, parser.StartElementHandler = doctype, root
    try:
        parser.Parse(raw, True)
    except (_RootReached, expat.ExpatError):  # a malformed file: ElementTree names the problem next
        pass


def _parse_xml(path: str) -> Tuple[ElementTree.Element, List[str]]:
    """Parse and check the XML; drop obstacles without states (repair)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise CommonRoadReadError(f"could not read '{path}': {e}") from e
    _refuse_dtd(raw, path)
    try:
        root = ElementTree.fromstring(raw)
    except ElementTree.ParseError as e:
        raise TruncatedXMLError(f"'{path}' is not well-formed XML ({e}); the file is truncated or corrupt") from e
    if root.tag != "commonRoad":
        raise NotCommonRoadError(
            f"'{path}' is not a CommonRoad scenario: its root element is <{root.tag}>, not <commonRoad>"
        )
    version = root.get("commonRoadVersion")
    if version not in SUPPORTED_VERSIONS:
        raise NotCommonRoadError(
            f"'{path}': CommonRoad version {version!r} is not supported (supported: {', '.join(SUPPORTED_VERSIONS)})"
        )
    if root.find("lanelet") is None:
        raise NoLaneletsError(f"'{path}' has no lanelet: a scene needs a map")
    dropped = []
    for tag in ("dynamicObstacle", "obstacle"):  # 2020a, 2018b
        for el in root.findall(tag):
            if el.find("initialState") is None:
                dropped.append(str(el.get("id")))
                root.remove(el)
    return root, dropped


def _text(el: ElementTree.Element, tag: str, where: str) -> str:
    child = el.find(tag)
    if child is None or child.text is None or not child.text.strip():
        raise CommonRoadReadError(f"{where}: <{el.tag}> has no <{tag}> value")
    return child.text.strip()


def _number(text: str, where: str, kind: Callable = float) -> float:
    try:
        return kind(text)
    except ValueError:
        raise CommonRoadReadError(f"{where}: {text!r} is not a number") from None


def _ref(el: ElementTree.Element, where: str, name: str = "ref") -> int:
    value = el.get(name)
    if value is None:
        raise CommonRoadReadError(f"{where}: <{el.tag}> has no '{name}' attribute")
    return int(_number(value, where, int))


def _point(el: ElementTree.Element, where: str) -> np.ndarray:
    """``<x>``, ``<y>`` (a ``<z>`` is dropped: the map is planar)."""
    return np.array([_number(_text(el, "x", where), where), _number(_text(el, "y", where), where)])


def _polyline(el: ElementTree.Element, where: str) -> np.ndarray:
    """The ``<point>`` children as ``[N, 2]``."""
    points = [_point(p, where) for p in el.findall("point")]
    return np.array(points, dtype=np.float64).reshape(-1, 2)


def _interval(el: ElementTree.Element, where: str, kind: Callable = float) -> Tuple[float, float]:
    """An ``<exact>`` value as ``(v, v)``, or ``(<intervalStart>, <intervalEnd>)``."""
    if el.find("exact") is not None:
        v = _number(_text(el, "exact", where), where, kind)
        return v, v
    if el.find("intervalStart") is None or el.find("intervalEnd") is None:
        raise CommonRoadReadError(f"{where}: <{el.tag}> has neither <exact> nor <intervalStart> and <intervalEnd>")
    lo = _number(_text(el, "intervalStart", where), where, kind)
    hi = _number(_text(el, "intervalEnd", where), where, kind)
    if lo > hi:
        raise CommonRoadReadError(f"{where}: <{el.tag}> interval starts at {lo} after its end {hi}")
    return lo, hi


def _value(el: Optional[ElementTree.Element], where: str) -> float:
    """An exact value, or the middle of an interval; NaN where the element is missing."""
    if el is None:
        return float("nan")
    lo, hi = _interval(el, where)
    return lo if lo == hi else 0.5 * (lo + hi)


def _angle(el: Optional[ElementTree.Element], where: str) -> float:
    """An orientation: as :func:`_value`, but an interval is first shifted by whole turns into [-2 pi, 2 pi]
    (as ``commonroad-io``'s ``AngleInterval``), so that its middle is the same angle value."""
    if el is None:
        return float("nan")
    lo, hi = _interval(el, where)
    if lo == hi:
        return lo
    while lo > 2 * math.pi or hi > 2 * math.pi:
        lo, hi = lo - 2 * math.pi, hi - 2 * math.pi
    while lo < -2 * math.pi:
        lo, hi = lo + 2 * math.pi, hi + 2 * math.pi
    return 0.5 * (lo + hi)


# --- reading: map --------------------------------------------------------------------------------
@dataclass
class _Lanelet:
    """What the map takes from a ``<lanelet>``."""

    id: int
    left: np.ndarray
    right: np.ndarray
    left_marking: str
    right_marking: str
    predecessors: List[int]
    successors: List[int]
    left_neighbor: Optional[int]  # only a same-direction neighbour
    right_neighbor: Optional[int]
    types: Set[str]
    traffic_signs: List[int]
    speed_limit: Optional[float]  # 2018b's <speedLimit>


def _marking(bound: ElementTree.Element) -> str:
    child = bound.find("lineMarking")
    return child.text.strip() if child is not None and child.text else "unknown"


def _neighbor(el: ElementTree.Element, tag: str, where: str) -> Optional[int]:
    """The ``ref`` of ``<adjacentLeft>`` / ``<adjacentRight>`` where it runs the same direction."""
    adj = el.find(tag)
    if adj is None:
        return None
    ref = _ref(adj, where)
    return ref if adj.get("drivingDir") == "same" else None


def _lanelet(el: ElementTree.Element, version: str, source: str) -> _Lanelet:
    lid = _ref(el, f"{source}: a lanelet", "id")
    where = f"{source}: lanelet {lid}"
    bounds = []
    for tag in ("leftBound", "rightBound"):
        bound = el.find(tag)
        if bound is None:
            raise CommonRoadReadError(f"{where} has no <{tag}>")
        points = _polyline(bound, where)
        if len(points) < 2:
            raise CommonRoadReadError(f"{where}: <{tag}> has {len(points)} point(s); a bound needs 2 or more")
        bounds.append(points)
    left, right = bounds
    if len(left) != len(right):  # the centre line pairs them
        raise CommonRoadReadError(f"{where}: <leftBound> has {len(left)} points but <rightBound> {len(right)}")
    limit = el.find("speedLimit") if version == "2018b" else None  # 2020a states speed limits as signs
    return _Lanelet(
        id=lid,
        left=left,
        right=right,
        left_marking=_marking(el.find("leftBound")),
        right_marking=_marking(el.find("rightBound")),
        predecessors=[_ref(p, where) for p in el.findall("predecessor")],
        successors=[_ref(s, where) for s in el.findall("successor")],
        left_neighbor=_neighbor(el, "adjacentLeft", where),
        right_neighbor=_neighbor(el, "adjacentRight", where),
        types={t.text.strip() for t in el.findall("laneletType") if t.text},
        traffic_signs=[_ref(s, where) for s in el.findall("trafficSignRef")],
        speed_limit=_number(_text(el, "speedLimit", where), where) if limit is not None else None,
    )


def _country(root: ElementTree.Element) -> str:
    """The country of the benchmark ID (``USA_...``, ``C-USA_...`` for cooperative scenarios)."""
    benchmark = root.get("benchmarkID") or ""
    return benchmark[2:5] if benchmark.startswith("C-") else benchmark[:3]


def _max_speeds(root: ElementTree.Element, source: str) -> Dict[int, List[float]]:
    """Traffic sign id -> the maximum speeds (m/s) its ``MAX_SPEED`` elements give: the first additional value,
    where it is a finite number >= 0."""
    sign_id = MAX_SPEED_SIGN_IDS.get(_country(root), "274")
    out: Dict[int, List[float]] = {}
    for sign in root.findall("trafficSign"):
        sid = _ref(sign, f"{source}: a trafficSign", "id")
        speeds = out.setdefault(sid, [])
        for element in sign.findall("trafficSignElement"):
            kind = (element.findtext("trafficSignID") or "").strip()
            values = element.findall("additionalValue")
            if kind not in (sign_id, "274") or not values:
                continue
            try:
                v = float(values[0].text or "")
            except ValueError:
                continue
            if math.isfinite(v) and v >= 0:
                speeds.append(v)
    return out


def _intersection_lanelets(root: ElementTree.Element, source: str) -> Set[int]:
    """The outgoing lanelets of every intersection's incomings (2020a's ``successors*`` and the later
    ``outgoing*`` elements)."""
    tags = (
        "successorsRight",
        "successorsStraight",
        "successorsLeft",
        "outgoingRight",
        "outgoingStraight",
        "outgoingLeft",
    )
    out = set()
    for incoming in root.findall("intersection/incoming"):
        for tag in tags:
            out.update(_ref(el, f"{source}: an intersection") for el in incoming.findall(tag))
    return out


def _mark(marking: str, yellow: bool) -> str:
    pattern = LINE_MARKING_PATTERNS.get(marking, "UNKNOWN")
    if pattern in ("NONE", "UNKNOWN"):
        return pattern
    return f"{pattern}_{'YELLOW' if yellow else 'WHITE'}"


def commonroad_map(
    root: ElementTree.Element, yellow_left_edge: bool = True, source: str = "scenario"
) -> Tuple[MapElements, int]:
    r"""Turn the lanelets of a parsed CommonRoad XML (its ``<commonRoad>`` element) into
    :class:`~pyg_gorela.data.MapElements`.

    Each lanelet becomes a :class:`~pyg_gorela.data.Lane` of the same id: centre vertices the mean of the
    left and right vertices, left / right vertices as boundaries, width the mean distance between paired left
    and right vertices, successors and predecessors, left / right neighbours only where the adjacent lanelet
    runs the same direction, speed limit from ``MAX_SPEED`` traffic signs (2018b: the ``speedLimit``).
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

    Raises:
        CommonRoadReadError: a lanelet is malformed (a bound missing or of fewer than 2 points, bounds of
            different lengths, an id that is no integer or appears twice); ``source`` names the file.
        NoLaneletsError: no lanelet is drivable.
    """
    version = root.get("commonRoadVersion")
    lanelets = [_lanelet(el, version, source) for el in root.findall("lanelet")]
    ids = [ll.id for ll in lanelets]
    if len(set(ids)) != len(ids):
        twice = sorted({i for i in ids if ids.count(i) > 1})
        raise CommonRoadReadError(f"{source}: lanelet id(s) {twice} appear more than once")
    max_speeds = _max_speeds(root, source)
    in_intersection = _intersection_lanelets(root, source)
    lanes, crosswalks = [], []
    for ll in lanelets:
        if "crosswalk" in ll.types:
            crosswalks.append(Crosswalk(id=ll.id, polygon=np.concatenate([ll.left, ll.right[::-1]])))
            continue
        if "sidewalk" in ll.types:
            continue
        limits = [v for sid in ll.traffic_signs for v in max_speeds.get(sid, ())]
        if ll.speed_limit is not None and math.isfinite(ll.speed_limit) and ll.speed_limit >= 0:
            limits.append(ll.speed_limit)
        width = float(np.linalg.norm(ll.left - ll.right, axis=1).mean())
        lanes.append(
            Lane(
                id=ll.id,
                centerline=0.5 * (ll.left + ll.right),
                left_boundary=ll.left,
                right_boundary=ll.right,
                successors=list(ll.successors),
                predecessors=list(ll.predecessors),
                left_neighbor=ll.left_neighbor,
                right_neighbor=ll.right_neighbor,
                lane_type="BIKE"
                if "bicycleLane" in ll.types
                else "BUS"
                if ll.types & {"busLane", "busStop"}
                else "VEHICLE",
                left_mark=_mark(ll.left_marking, yellow_left_edge and ll.left_neighbor is None),
                right_mark=_mark(ll.right_marking, False),
                is_intersection="intersection" in ll.types or ll.id in in_intersection,
                speed_limit=min(limits) if limits else None,
                width=width if width and math.isfinite(width) else None,
            )
        )
    if not lanes:
        raise NoLaneletsError("the scenario has no drivable lanelet (only crosswalks or sidewalks)")
    return MapElements(lanes=lanes, crosswalks=crosswalks).drop_dangling_references()


# --- reading: tracks -----------------------------------------------------------------------------
def _shape_center(el: ElementTree.Element, where: str) -> np.ndarray:
    """The centre of a ``<rectangle>`` / ``<circle>`` (``<center>``, default the origin) or a ``<polygon>``
    (its area centroid)."""
    if el.tag == "polygon":
        v = _polyline(el, where)
        x, y = v[:, 0], v[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        area = cross.sum() / 2.0
        if len(v) < 3 or area == 0:
            return v.mean(0)
        return np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) / (6 * area)
    center = el.find("center")
    return _point(center, where) if center is not None else np.zeros(2)


def _position(el: Optional[ElementTree.Element], where: str) -> Optional[np.ndarray]:
    """A ``<point>``, or the centre of an uncertain position (a shape; several: the mean of their centres);
    None where there is none (missing, or given as lanelets)."""
    if el is None:
        return None
    if el.find("point") is not None:
        return _point(el.find("point"), where)
    shapes = [child for child in el if child.tag in ("rectangle", "circle", "polygon")]
    if not shapes:
        return None
    return np.mean([_shape_center(s, where) for s in shapes], axis=0)


@dataclass
class _State:
    """What the recording takes from an ``<initialState>`` or a trajectory ``<state>``."""

    time: float  # the time step (an interval: its middle)
    position: Optional[np.ndarray]
    orientation: float  # NaN where missing
    velocity: float  # NaN where missing
    velocity_y: float  # a point-mass state's lateral velocity; NaN where missing


def _state(el: ElementTree.Element, where: str) -> _State:
    time = el.find("time")
    if time is None:
        raise CommonRoadReadError(f"{where}: a <{el.tag}> has no <time>")
    lo, hi = _interval(time, where, int)
    return _State(
        time=lo if lo == hi else 0.5 * (lo + hi),
        position=_position(el.find("position"), where),
        orientation=_angle(el.find("orientation"), where),
        velocity=_value(el.find("velocity"), where),
        velocity_y=_value(el.find("velocityY"), where),
    )


def _box(shape: Optional[ElementTree.Element], where: str) -> Optional[Tuple[float, float]]:
    """(length, width) of the first shape of ``<shape>``: a rectangle's, a circle's diameter, a polygon's
    extent; None for other shapes (trucks) or none."""
    first = next(iter(shape), None) if shape is not None else None
    if first is None:
        return None
    if first.tag == "rectangle":
        return _number(_text(first, "length", where), where), _number(_text(first, "width", where), where)
    if first.tag == "circle":
        d = 2.0 * _number(_text(first, "radius", where), where)
        return d, d
    if first.tag == "polygon":
        v = _polyline(first, where)
        if len(v) == 0:
            return None
        ext = v.max(0) - v.min(0)
        return float(ext[0]), float(ext[1])
    return None


def _time_step_size(root: ElementTree.Element, source: str) -> float:
    text = root.get("timeStepSize")
    try:
        dt = float(text)
    except (TypeError, ValueError):
        dt = text
    if not (isinstance(dt, float) and math.isfinite(dt) and dt > 0):
        raise ResampleError(f"{source}: time step size (timeStepSize) must be a finite number > 0, got {dt}")
    return dt


def _dynamic_obstacles(root: ElementTree.Element) -> List[ElementTree.Element]:
    """2020a's ``<dynamicObstacle>``; 2018b's ``<obstacle>`` of role ``dynamic``."""
    if root.get("commonRoadVersion") == "2018b":
        return [o for o in root.findall("obstacle") if (o.findtext("role") or "").strip() == "dynamic"]
    return root.findall("dynamicObstacle")


def commonroad_recording(root: ElementTree.Element, source: str = "scenario") -> TrackRecording:
    r"""The dynamic obstacles of a parsed CommonRoad XML (its ``<commonRoad>`` element) as a
    :class:`TrackRecording`, in obstacle id order: position, orientation and speed (CommonRoad's ``velocity``,
    along the heading) of the initial state and of every later state of the trajectory, at the scenario's
    ``timeStepSize``. Intervals are read at their middle (a time step's middle rounded toward zero), an
    uncertain position at its shape's centre. Types map by :obj:`OBSTACLE_TYPES`; sizes are the shape's length
    and width (a circle's diameter, a polygon's extent; else the type's default). A missing orientation is
    taken from the direction of motion (a point-mass state's: from its ``velocity`` and ``velocityY``), a
    missing speed from the motion along the heading; a point-mass state's speed is its velocity along the
    heading.

    Raises:
        CommonRoadReadError: an obstacle id is no integer or appears twice, or a state has no ``<time>`` or
            a value that is no number; ``source`` names the file.
    """
    dt = _time_step_size(root, source)
    obstacles = []
    for el in _dynamic_obstacles(root):
        if el.find("initialState") is None:  # no states (read_commonroad drops and lists these)
            continue
        oid = _ref(el, f"{source}: an obstacle", "id")
        where = f"{source}: obstacle {oid}"
        initial = _state(el.find("initialState"), where)
        later = [_state(s, where) for s in el.findall("trajectory/state")]
        obstacles.append((oid, el, [initial] + [s for s in later if s.time > initial.time]))
    obstacles.sort(key=lambda o: o[0])
    ids = [o[0] for o in obstacles]
    if len(set(ids)) != len(ids):
        raise CommonRoadReadError(f"{source}: obstacle id(s) {sorted({i for i in ids if ids.count(i) > 1})} repeat")
    t_max = max((int(s.time) for _, _, states in obstacles for s in states), default=0)
    a, t = len(obstacles), t_max + 1
    pos, yaw, speed = np.zeros((a, t, 2)), np.zeros((a, t)), np.zeros((a, t))
    seen = np.zeros((a, t), dtype=bool)
    lookup = {name: i for i, name in enumerate(OBJECT_TYPES)}
    otype = np.array(
        [lookup[OBSTACLE_TYPES.get((el.findtext("type") or "").strip(), "unknown")] for _, el, _ in obstacles],
        dtype=np.int64,
    )
    size = default_box_size(otype) if a else np.zeros((0, 2))
    for i, (oid, el, states) in enumerate(obstacles):
        box = _box(el.find("shape"), f"{source}: obstacle {oid}")
        if box is not None and all(math.isfinite(b) and b > 0 for b in box):
            size[i] = box
        for s in states:
            k = int(s.time)  # toward zero, as the middle of an interval of steps
            if k < 0 or s.position is None or not np.isfinite(s.position).all():
                continue
            pos[i, k], seen[i, k] = s.position, True
            yaw[i, k], speed[i, k] = s.orientation, s.velocity
            if math.isfinite(s.velocity_y):  # point mass: (velocity, velocityY) is the map-frame velocity
                if math.isnan(s.orientation):
                    yaw[i, k] = math.atan2(s.velocity_y, s.velocity)
                speed[i, k] = s.velocity * math.cos(yaw[i, k]) + s.velocity_y * math.sin(yaw[i, k])
        # fill missing orientations / speeds from the motion between consecutive observed steps
        ks = np.flatnonzero(seen[i])
        if len(ks) and (np.isnan(yaw[i, ks]).any() or np.isnan(speed[i, ks]).any()):
            d = np.gradient(pos[i, ks], ks * dt, axis=0) if len(ks) > 1 else np.zeros((1, 2))
            heading = np.arctan2(d[:, 1], d[:, 0])
            yaw[i, ks] = np.where(np.isnan(yaw[i, ks]), heading, yaw[i, ks])
            along = (d * np.stack([np.cos(yaw[i, ks]), np.sin(yaw[i, ks])], -1)).sum(-1)
            speed[i, ks] = np.where(np.isnan(speed[i, ks]), along, speed[i, ks])
    return TrackRecording(
        track_ids=[str(oid) for oid, _, _ in obstacles],
        object_type=otype,
        size=size,
        position=pos,
        yaw=yaw,
        speed=speed,
        observed=seen,
        dt=dt,
    )


def read_commonroad(path: str, yellow_left_edge: bool = True) -> CommonRoadScenario:
    r"""Read a CommonRoad XML scenario (2018b or 2020a) into the map and a :class:`TrackRecording`.

    Raises:
        NotCommonRoadError: the XML is not a CommonRoad scenario of a supported version.
        TruncatedXMLError: the file is not well-formed XML.
        NoLaneletsError: the scenario has no drivable lanelet.
        ResampleError: the time step size is not a finite number > 0.
        CommonRoadReadError: an element the dataset reads is malformed (the message names it).
    """
    root, dropped_obstacles = _parse_xml(path)
    source = f"'{path}'"
    _time_step_size(root, source)
    m, dropped_refs = commonroad_map(root, yellow_left_edge=yellow_left_edge, source=source)
    sid = (root.get("benchmarkID") or "").strip() or osp.splitext(osp.basename(path))[0]
    return CommonRoadScenario(
        scenario_id=sid,
        map=m,
        recording=commonroad_recording(root, source=source),
        repairs=dict(dropped_obstacles=dropped_obstacles, dropped_references=dropped_refs),
    )


# --- windows -------------------------------------------------------------------------------------
def _check_rates(dt: float, protocol: ForecastProtocol, source: str) -> None:
    for name in ("history_dt", "future_dt"):
        step = getattr(protocol, name)
        if step < dt * (1 - 1e-6):
            raise ResampleError(
                f"{source}: the scenario's time step {dt:g} s is coarser than the protocol's "
                f"{name} {step:g} s; resampling would invent motion between recorded states"
            )


def _sample(rec: TrackRecording, times: np.ndarray) -> Tuple[np.ndarray, ...]:
    """States at ``times`` (seconds since step 0): exact where a time falls on a step, else linear between
    the two neighbouring steps (observed only if both are; yaw along the shorter arc)."""
    u = times / rec.dt
    near = np.rint(u)
    exact = np.abs(u - near) < 1e-6
    lo = np.where(exact, near, np.floor(u)).astype(np.int64)
    hi = np.where(exact, near, np.ceil(u)).astype(np.int64)
    inside = (lo >= 0) & (hi < rec.num_steps)
    lo, hi = np.clip(lo, 0, rec.num_steps - 1), np.clip(hi, 0, rec.num_steps - 1)
    w = np.where(exact, 0.0, u - lo)
    obs = rec.observed[:, lo] & rec.observed[:, hi] & inside
    pos = (1 - w)[None, :, None] * rec.position[:, lo] + w[None, :, None] * rec.position[:, hi]
    d_yaw = np.arctan2(np.sin(rec.yaw[:, hi] - rec.yaw[:, lo]), np.cos(rec.yaw[:, hi] - rec.yaw[:, lo]))
    yaw = np.where(exact[None], rec.yaw[:, lo], rec.yaw[:, lo] + w[None] * d_yaw)
    yaw = np.where(exact[None], yaw, np.arctan2(np.sin(yaw), np.cos(yaw)))
    speed = (1 - w)[None] * rec.speed[:, lo] + w[None] * rec.speed[:, hi]
    pos[~obs], yaw[~obs], speed[~obs] = 0.0, 0.0, 0.0
    return pos, yaw, speed, obs


def cut_windows(
    rec: TrackRecording, protocol: ForecastProtocol, source: str = "recording"
) -> Tuple[List[Tuple[float, AgentTracks]], int]:
    r"""Cut a recording into the windows of ``protocol`` (see :class:`~pyg_gorela.datasets.ForecastProtocol`).

    The first window's t = 0 is ``protocol.history_seconds`` after step 0, the next ones ``stride`` later,
    as long as the future fits. A window's agents are the obstacles observed at t = 0; ``predict`` follows
    the protocol's scored rule; the focal agent is the scored agent that moves furthest in the future.
    Windows without a scored agent are left out and counted.

    Returns:
        ``([(t0 seconds since step 0, tracks), ...], num_windows_without_scored_agent)``.

    Raises:
        ResampleError: the recording's ``dt`` is coarser than a protocol rate.
        RecordingTooShortError: no window fits the recording, or none has a scored agent, or the recording
            has no obstacle.
    """
    _check_rates(rec.dt, protocol, source)
    if not rec.observed.any():
        raise RecordingTooShortError(f"{source}: the scenario has no dynamic obstacle with states: nothing to forecast")
    h, f = protocol.num_history, protocol.num_future
    if rec.duration + 1e-9 < protocol.window_seconds:
        raise RecordingTooShortError(
            f"{source}: the recording spans {rec.duration:.2f} s, shorter than one window of the protocol "
            f"({protocol.history_seconds:g} s of history + {protocol.future_seconds:g} s of future = "
            f"{protocol.window_seconds:g} s)"
        )
    hist_off = -(h - 1 - np.arange(h)) * protocol.history_dt
    fut_off = (np.arange(f) + 1) * protocol.future_dt
    out, empty = [], 0
    t0 = protocol.history_seconds
    while t0 + protocol.future_seconds <= rec.duration + 1e-9:
        hp, hy, hs, ho = _sample(rec, t0 + hist_off)
        fp, _, _, fo = _sample(rec, t0 + fut_off)
        agents = ho[:, -1]
        scored = agents & (ho.all(1) & fo.all(1) if protocol.scored == "full_window" else agents)
        if not scored.any():
            empty += 1
        else:
            idx = np.flatnonzero(agents)
            hv = hs[..., None] * np.stack([np.cos(hy), np.sin(hy)], -1)
            travel = np.where(
                scored, np.linalg.norm(np.where(fo[..., None], fp, hp[:, -1:]) - hp[:, -1:], axis=-1).max(1), -1.0
            )
            focal = np.zeros(rec.observed.shape[0], bool)
            focal[int(np.argmax(travel))] = True
            out.append(
                (
                    float(t0),
                    AgentTracks(
                        track_ids=[rec.track_ids[i] for i in idx],
                        object_type=rec.object_type[idx],
                        history_position=hp[idx],
                        history_yaw=hy[idx],
                        history_velocity=hv[idx],
                        history_observed=ho[idx],
                        size=rec.size[idx],
                        predict=scored[idx],
                        history_dt=protocol.history_dt,
                        future_position=fp[idx],
                        future_valid=fo[idx],
                        future_dt=protocol.future_dt,
                        focal=focal[idx],
                    ),
                )
            )
        t0 += protocol.stride
    if not out:
        raise RecordingTooShortError(
            f"{source}: none of the {empty} window(s) of the protocol has a scored agent (rule {protocol.scored!r})"
        )
    return out, empty


def build_commonroad_scenes(
    path: str,
    protocol: ForecastProtocol = HIGHWAY_SIM_PROTOCOL,
    spacing: float = 3.0,
    yellow_left_edge: bool = True,
    **scene_kwargs: Any,
) -> Tuple[List[HeteroData], Dict]:
    r"""Read a CommonRoad file and build the scene graph of each of its windows (a pure function of the
    file: nothing is written). ``data.scenario_id`` is ``"<scenario id>@<t0>s"``; ``data.source_file`` and
    ``data.window_start`` (seconds since the recording's first step) say where a scene comes from.

    Returns:
        ``(scenes, info)``; ``info`` holds ``scenario_id``, ``dt``, ``duration``, the number of
        ``windows_without_scored_agent`` and the reader's ``repairs``.

    Raises:
        CommonRoadReadError: a subclass naming the problem (see :func:`read_commonroad`, :func:`cut_windows`).
    """
    from pyg_gorela.data.lane_graph import build_lane_graph
    from pyg_gorela.data.scene_graph import build_scene_graph

    sc = read_commonroad(path, yellow_left_edge=yellow_left_edge)
    windows, empty = cut_windows(sc.recording, protocol, source=f"'{path}'")
    lane_graph = build_lane_graph(sc.map, spacing=spacing)
    scenes = []
    for t0, tracks in windows:
        data = build_scene_graph(lane_graph, tracks, scenario_id=f"{sc.scenario_id}@{t0:.2f}s", **scene_kwargs)
        data.source_file = osp.basename(path)
        data.window_start = t0
        scenes.append(data)
    info = dict(
        scenario_id=sc.scenario_id,
        dt=sc.recording.dt,
        duration=sc.recording.duration,
        windows_without_scored_agent=empty,
        repairs=sc.repairs,
    )
    return scenes, info


# --- dataset -------------------------------------------------------------------------------------
def _build_file(args: Tuple[str, ForecastProtocol, float, bool, Dict[str, Any]]) -> List[Tuple[List[HeteroData], Dict]]:
    """Worker job of :class:`CommonRoad`: one file's scenes and what reading it gave (a bad file raises, and
    is skipped)."""
    path, protocol, spacing, yellow, scene_kwargs = args
    return [build_commonroad_scenes(path, protocol, spacing, yellow, **scene_kwargs)]


class CommonRoad(ProcessedDataset):
    r"""`CommonRoad <https://commonroad.in.tum.de>`_ scenarios cut into forecasting windows, as scene graphs
    (:func:`pyg_gorela.data.build_scene_graph`), one processed file per window.

    Reads ``root/<split>/*.xml`` (CommonRoad 2018b / 2020a, :func:`read_commonroad`). Each recording is cut
    into the windows of ``protocol`` (:func:`cut_windows`), so the same files serve the AV2 protocol
    (:obj:`~pyg_gorela.datasets.AV2_PROTOCOL`), HighwaySim's
    (:obj:`~pyg_gorela.datasets.HIGHWAY_SIM_PROTOCOL`) or a checkpoint's
    (:func:`~pyg_gorela.datasets.protocol_from_checkpoint`). The processed folder is
    ``processed_root/<split>_<hash of the settings>`` (the protocol, ``spacing``, ``yellow_left_edge``,
    ``scene_kwargs``, ``pre_transform``, ``pre_filter``), so other settings never share it. Processing runs in
    ``num_workers`` worker processes; files already processed are kept, so an interrupted run resumes, and
    each time the dataset is opened an edited or replaced file is processed again (:attr:`redone`) and a
    removed one dropped (:attr:`dropped`). A file that cannot be read or is too short for the protocol is
    skipped and listed, with the reason and a fingerprint of the file, in ``processed_dir/report.json``
    (:attr:`skipped`, see :class:`~pyg_gorela.datasets.processing.SkipReport`); every other file is
    processed, and a skipped file is tried again once it changes. A failure of the processing itself (a
    worker killed, Ctrl-C) raises and records nothing as skipped: run again to resume. :attr:`records` holds
    what each processed file gave (its number of scenes, ``dt``, duration and the reader's repairs). See
    :class:`~pyg_gorela.datasets.processing.ProcessedDataset`.

    Args:
        root (str): Folder holding the split folders.
        split (str): Sub-folder of ``root`` holding the ``.xml`` files. (default: ``"train"``)
        protocol (ForecastProtocol, optional): The windows. (default: HighwaySim's)
        spacing (float, optional): Lane node spacing in metres. (default: :obj:`3.0`)
        yellow_left_edge (bool, optional): Colour rule of line markings (see :func:`commonroad_map`).
            (default: :obj:`True`)
        scene_kwargs (dict, optional): More arguments of :func:`~pyg_gorela.data.build_scene_graph`.
        **kwargs: The arguments of :class:`~pyg_gorela.datasets.processing.ProcessedDataset`:
            ``transform``, ``pre_transform``, ``pre_filter`` (as in :class:`torch_geometric.data.Dataset`;
            picklable when ``num_workers > 0``), ``log``, ``force_reload``, ``processed_root``,
            ``processed_dir``, ``num_workers`` (default: ``min(8, os.cpu_count())``).
    """

    item_name = "files"
    raw_entry_name = ".xml file"
    raw_hint = (
        "Download CommonRoad scenarios (https://commonroad.in.tum.de/scenarios) and pass the folder holding "
        "'{split}/*.xml' as 'root'."
    )
    scenes_in_one_file = False  # a recording gives many windows: one file each, read one at a time

    def __init__(
        self,
        root: str,
        split: str = "train",
        protocol: Optional[ForecastProtocol] = None,
        spacing: float = 3.0,
        yellow_left_edge: bool = True,
        scene_kwargs: Optional[Dict[str, Any]] = None,
        **kwargs: Any,
    ) -> None:
        self.protocol = protocol if protocol is not None else HIGHWAY_SIM_PROTOCOL
        if not isinstance(self.protocol, ForecastProtocol):
            raise TypeError(f"'protocol' must be a ForecastProtocol, got {type(protocol).__name__}")
        self.spacing = check_positive("spacing", spacing)
        self.yellow_left_edge = bool(yellow_left_edge)
        self.scene_kwargs = dict(scene_kwargs or {})
        self._graph_settings = scene_graph_settings({"spacing": self.spacing}, self.scene_kwargs)
        super().__init__(root, split, **kwargs)

    def settings(self) -> Dict[str, Any]:
        return dict(protocol=self.protocol.to_dict(), yellow_left_edge=self.yellow_left_edge, **self._graph_settings)

    def is_raw_item(self, folder: str, entry: str) -> bool:
        return entry.endswith(".xml")

    def file_stem(self, key: str) -> str:
        return osp.splitext(key)[0]

    def item_job(self, key: str) -> Tuple[Callable, Any]:
        return _build_file, (
            osp.join(self.raw_dir, key),
            self.protocol,
            self.spacing,
            self.yellow_left_edge,
            self.scene_kwargs,
        )
