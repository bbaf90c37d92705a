"""CommonRoad scenarios: a reader into the containers and a PyG dataset of forecasting windows.

`CommonRoad <https://commonroad.in.tum.de>`_ publishes recorded traffic (NGSIM US-101 and I-80, highD-derived
scenarios, urban NGSIM, ...) with lanelet maps as XML (formats 2018b and 2020a). Files are read through
the maintained ``commonroad-io`` package (the ``commonroad`` extra: ``pip install pyg-gorela[commonroad]``).
How lanelets, markings, obstacles and states map onto :class:`~pyg_gorela.data.MapElements` and
:class:`~pyg_gorela.data.AgentTracks` is documented in ``docs/data.md`` ("CommonRoad").
"""

from __future__ import annotations

import logging
import math
import os.path as osp
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple
from xml.etree import ElementTree

import numpy as np
from torch_geometric.data import HeteroData

from pyg_gorela.data.map import Crosswalk, Lane, MapElements
from pyg_gorela.data.tracks import OBJECT_TYPES, AgentTracks, default_box_size
from pyg_gorela.datasets.processing import ProcessedDataset, check_positive, scene_graph_settings
from pyg_gorela.datasets.protocol import HIGHWAY_SIM_PROTOCOL, ForecastProtocol

log = logging.getLogger(__name__)

#: CommonRoad XML versions ``commonroad-io`` reads.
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


def _require_commonroad():
    try:
        from commonroad.common.reader.file_reader_xml import XMLFileReader
    except ImportError as e:
        raise ImportError(
            f"Reading CommonRoad scenarios needs commonroad-io, which is not installed ({e}). "
            "Install the extra with `pip install pyg-gorela[commonroad]` (or `pip install "
            "commonroad-io`)."
        ) from e
    return XMLFileReader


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
def _parse_xml(path: str) -> Tuple[ElementTree.Element, List[str]]:
    """Parse and check the XML before commonroad-io sees it; drop obstacles without states (repair)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise CommonRoadReadError(f"could not read '{path}': {e}") from e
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


def read_commonroad(path: str, yellow_left_edge: bool = True) -> CommonRoadScenario:
    r"""Read a CommonRoad XML scenario (2018b or 2020a) into the map and a :class:`TrackRecording`.

    Raises:
        NotCommonRoadError: the XML is not a CommonRoad scenario of a supported version.
        TruncatedXMLError: the file is not well-formed XML.
        NoLaneletsError: the scenario has no drivable lanelet.
        CommonRoadReadError: ``commonroad-io`` rejects the file (its message is kept).
    """
    reader_cls = _require_commonroad()
    root, dropped_obstacles = _parse_xml(path)
    try:
        scenario, _ = reader_cls(ElementTree.tostring(root)).open()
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

    Reads ``root/<split>/*.xml`` (CommonRoad 2018b / 2020a through ``commonroad-io``, the ``commonroad``
    extra). Each recording is cut into the windows of ``protocol`` (:func:`cut_windows`), so the same files
    serve the AV2 protocol (:obj:`~pyg_gorela.datasets.AV2_PROTOCOL`), HighwaySim's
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
        _require_commonroad()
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
