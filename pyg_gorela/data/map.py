"""Map container: lanes and crosswalks that any dataset can fill.

All coordinates are float64 metres in the *map frame* (e.g. AV2 city coordinates). Nothing here is a
tensor: the containers are the exchange format between readers (Argoverse 2, HighwaySim, networkx) and the
graph builders (:func:`pyg_gorela.data.build_lane_graph`).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields
from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np

#: Lane boundary mark names (Argoverse 2 ``LaneMarkType``). Colour and pattern are parsed from the name.
MARK_TYPES: Tuple[str, ...] = (
    "DASH_SOLID_YELLOW",
    "DASH_SOLID_WHITE",
    "DASHED_WHITE",
    "DASHED_YELLOW",
    "DOUBLE_SOLID_YELLOW",
    "DOUBLE_SOLID_WHITE",
    "DOUBLE_DASH_YELLOW",
    "DOUBLE_DASH_WHITE",
    "SOLID_YELLOW",
    "SOLID_WHITE",
    "SOLID_DASH_WHITE",
    "SOLID_DASH_YELLOW",
    "SOLID_BLUE",
    "NONE",
    "UNKNOWN",
)

#: Lane types (Argoverse 2 ``LaneType``).
LANE_TYPES: Tuple[str, ...] = ("VEHICLE", "BIKE", "BUS")


def _as_points(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise ValueError(f"'{name}' must have shape [P, 2], got {tuple(arr.shape)}")
    return np.ascontiguousarray(arr[:, :2])


@dataclass
class Lane:
    r"""One lane segment of a map.

    Args:
        id (int): Unique lane id.
        centerline (np.ndarray): Centerline polyline ``[P, 2]`` float64, map frame, metres, at least two
            distinct points.
        left_boundary (np.ndarray, optional): Left boundary polyline ``[Q, 2]``. (default: :obj:`None`)
        right_boundary (np.ndarray, optional): Right boundary polyline ``[Q, 2]``. (default: :obj:`None`)
        successors (list[int]): Ids of lanes that continue this one. (default: ``[]``)
        predecessors (list[int]): Ids of lanes this one continues. (default: ``[]``)
        left_neighbor (int, optional): Id of the lane to the left. (default: :obj:`None`)
        right_neighbor (int, optional): Id of the lane to the right. (default: :obj:`None`)
        lane_type (str): One of :obj:`LANE_TYPES`. (default: ``"VEHICLE"``)
        left_mark (str): Left boundary mark, one of :obj:`MARK_TYPES`. (default: ``"NONE"``)
        right_mark (str): Right boundary mark. (default: ``"NONE"``)
        is_intersection (bool): Whether the lane lies in an intersection. (default: :obj:`False`)
        speed_limit (float, optional): Speed limit in m/s, if known. (default: :obj:`None`)
        width (float, optional): Lane width in metres; when :obj:`None` it is derived from the
            boundaries (see :meth:`resolved_width`). (default: :obj:`None`)
    """

    id: int
    centerline: np.ndarray
    left_boundary: Optional[np.ndarray] = None
    right_boundary: Optional[np.ndarray] = None
    successors: List[int] = field(default_factory=list)
    predecessors: List[int] = field(default_factory=list)
    left_neighbor: Optional[int] = None
    right_neighbor: Optional[int] = None
    lane_type: str = "VEHICLE"
    left_mark: str = "NONE"
    right_mark: str = "NONE"
    is_intersection: bool = False
    speed_limit: Optional[float] = None
    width: Optional[float] = None

    def __post_init__(self) -> None:
        self.id = int(self.id)
        self.centerline = _as_points(self.centerline, f"lane {self.id}: centerline")
        if self.left_boundary is not None:
            self.left_boundary = _as_points(self.left_boundary, f"lane {self.id}: left_boundary")
        if self.right_boundary is not None:
            self.right_boundary = _as_points(self.right_boundary, f"lane {self.id}: right_boundary")
        self.successors = [int(s) for s in self.successors]
        self.predecessors = [int(p) for p in self.predecessors]
        if self.left_neighbor is not None:
            self.left_neighbor = int(self.left_neighbor)
        if self.right_neighbor is not None:
            self.right_neighbor = int(self.right_neighbor)

    @property
    def length(self) -> float:
        """Arc length of the centerline in metres."""
        return float(np.linalg.norm(np.diff(self.centerline, axis=0), axis=1).sum())

    def resolved_width(self, default: float = 3.5) -> float:
        """The lane width: :attr:`width` if set, else the mean distance between the two boundaries
        (each resampled to the centerline's point count), else ``default``."""
        if self.width is not None:
            return float(self.width)
        if self.left_boundary is not None and self.right_boundary is not None:
            n = max(len(self.left_boundary), len(self.right_boundary), 2)
            left = resample_polyline_count(self.left_boundary, n)
            right = resample_polyline_count(self.right_boundary, n)
            w = float(np.linalg.norm(left - right, axis=1).mean())
            if math.isfinite(w) and w > 0:
                return w
        return float(default)


@dataclass
class Crosswalk:
    """A pedestrian crossing.

    Args:
        id (int): Unique id (shares the id space of nothing; lanes and crosswalks are counted apart).
        polygon (np.ndarray): Outline ``[P, 2]`` float64, map frame, metres, ``P >= 3`` (AV2 gives
            the two long edges; see :func:`pyg_gorela.datasets.argoverse2.read_av2_map`).
    """

    id: int
    polygon: np.ndarray

    def __post_init__(self) -> None:
        self.id = int(self.id)
        self.polygon = _as_points(self.polygon, f"crosswalk {self.id}: polygon")


def resample_polyline_count(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline ``[P, 2]`` to ``num`` points evenly spaced in arc length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], num, axis=0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


_LANE_FIELDS = tuple(f.name for f in fields(Lane))


@dataclass
class MapElements:
    r"""The lanes and crosswalks of one map.

    Args:
        lanes (list[Lane]): Lane segments.
        crosswalks (list[Crosswalk]): Pedestrian crossings. (default: ``[]``)
    """

    lanes: List[Lane]
    crosswalks: List[Crosswalk] = field(default_factory=list)

    @property
    def lane_ids(self) -> List[int]:
        return [lane.id for lane in self.lanes]

    def validate(self) -> None:
        """Check the map; raise :class:`ValueError` naming the lane (or crosswalk) id and the problem.

        Checked: at least one lane; unique lane ids; finite coordinates; every centerline has at least two
        distinct points and a positive length; every successor, predecessor and neighbour id exists.
        Dangling references can be repaired with :meth:`drop_dangling_references`.
        """
        if len(self.lanes) == 0:
            raise ValueError("map has no lanes: a scene needs at least one lane")
        seen: Dict[int, int] = {}
        for i, lane in enumerate(self.lanes):
            if not isinstance(lane, Lane):
                raise TypeError(f"'lanes[{i}]' must be a Lane, got {type(lane).__name__}")
            if lane.id in seen:
                raise ValueError(f"duplicate lane id {lane.id} (lanes[{seen[lane.id]}] and lanes[{i}])")
            seen[lane.id] = i
        # geometry, vectorised over all lanes; the slow per-lane path only runs to name a culprit
        for name in ("centerline", "left_boundary", "right_boundary"):
            arrays = [getattr(lane, name) for lane in self.lanes if getattr(lane, name) is not None]
            if arrays and not np.isfinite(np.concatenate(arrays)).all():
                for lane in self.lanes:
                    pts = getattr(lane, name)
                    if pts is not None and not np.isfinite(pts).all():
                        raise ValueError(f"lane {lane.id}: '{name}' has NaN or infinite coordinates")
        counts = np.array([len(lane.centerline) for lane in self.lanes])
        pts = np.concatenate([lane.centerline for lane in self.lanes])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        owner = np.repeat(np.arange(len(self.lanes)), counts)
        inside = owner[1:] == owner[:-1]
        lengths = np.bincount(owner[1:][inside], weights=seg[inside], minlength=len(self.lanes))
        if (counts < 2).any() or not (lengths > 0).all():
            i = int(np.flatnonzero((counts < 2) | ~(lengths > 0))[0])
            c = self.lanes[i].centerline
            raise ValueError(
                f"lane {self.lanes[i].id}: centerline needs at least two distinct points (a "
                f"positive length), got {len(c)} point(s), {len(np.unique(c, axis=0))} distinct"
            )
        for lane in self.lanes:
            if lane.lane_type not in LANE_TYPES:
                raise ValueError(f"lane {lane.id}: 'lane_type' must be one of {LANE_TYPES}, got {lane.lane_type!r}")
            for name in ("left_mark", "right_mark"):
                if getattr(lane, name) not in MARK_TYPES:
                    raise ValueError(
                        f"lane {lane.id}: '{name}' must be one of {MARK_TYPES}, got {getattr(lane, name)!r}"
                    )
            if lane.speed_limit is not None and not (math.isfinite(lane.speed_limit) and lane.speed_limit >= 0):
                raise ValueError(f"lane {lane.id}: 'speed_limit' must be finite and >= 0, got {lane.speed_limit}")
            if lane.width is not None and not (math.isfinite(lane.width) and lane.width > 0):
                raise ValueError(f"lane {lane.id}: 'width' must be finite and > 0, got {lane.width}")
            for rel, ids in (
                ("successors", lane.successors),
                ("predecessors", lane.predecessors),
                ("left_neighbor", [lane.left_neighbor]),
                ("right_neighbor", [lane.right_neighbor]),
            ):
                for other in ids:
                    if other is not None and other not in seen:
                        raise ValueError(
                            f"lane {lane.id}: '{rel}' refers to lane id {other}, which does not "
                            f"exist (repair with MapElements.drop_dangling_references())"
                        )
        cw_seen = set()
        for cw in self.crosswalks:
            if cw.id in cw_seen:
                raise ValueError(f"duplicate crosswalk id {cw.id}")
            cw_seen.add(cw.id)
            if not np.isfinite(cw.polygon).all():
                raise ValueError(f"crosswalk {cw.id}: 'polygon' has NaN or infinite coordinates")
            if len(cw.polygon) < 2 or len(np.unique(cw.polygon, axis=0)) < 2:
                raise ValueError(f"crosswalk {cw.id}: polygon needs at least two distinct points")

    def drop_dangling_references(self) -> Tuple["MapElements", int]:
        """Repair: return a copy where successor, predecessor and neighbour ids that name no lane of this
        map are removed, and the number of references removed. Cropped maps (AV2 log maps) refer to lanes
        outside the crop; this is the documented repair for them."""
        ids = set(self.lane_ids)
        out = copy.deepcopy(self)
        dropped = 0
        for lane in out.lanes:
            for rel in ("successors", "predecessors"):
                kept = [i for i in getattr(lane, rel) if i in ids]
                dropped += len(getattr(lane, rel)) - len(kept)
                setattr(lane, rel, kept)
            for rel in ("left_neighbor", "right_neighbor"):
                if getattr(lane, rel) is not None and getattr(lane, rel) not in ids:
                    setattr(lane, rel, None)
                    dropped += 1
        return out, dropped

    def transform(self, yaw: float, translation: Iterable[float]) -> "MapElements":
        """Return a copy with every point mapped by ``p -> R(yaw) p + translation`` (float64)."""
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        t = np.asarray(list(translation), dtype=np.float64)
        out = copy.deepcopy(self)
        for lane in out.lanes:
            for name in ("centerline", "left_boundary", "right_boundary"):
                pts = getattr(lane, name)
                if pts is not None:
                    setattr(lane, name, pts @ rot.T + t)
        for cw in out.crosswalks:
            cw.polygon = cw.polygon @ rot.T + t
        return out

    # networkx interchange ------------------------------------------------------------------------
    def to_networkx(self) -> "nx.DiGraph":  # noqa: F821
        """Export the lane topology as a :class:`networkx.DiGraph`.

        One node per lane, keyed by lane id, whose attributes are the :class:`Lane` fields (``id`` included;
        polylines as numpy arrays). One edge ``u -> v`` with ``relation="successor"`` for every successor
        ``v`` of ``u``. Neighbours and predecessors are node attributes. Crosswalks go into
        ``graph.graph["crosswalks"]`` as a list of ``{"id", "polygon"}`` dicts.
        """
        import networkx as nx

        g = nx.DiGraph()
        for lane in self.lanes:
            g.add_node(lane.id, **{name: copy.deepcopy(getattr(lane, name)) for name in _LANE_FIELDS})
        for lane in self.lanes:
            for s in lane.successors:
                g.add_edge(lane.id, s, relation="successor")
        g.graph["crosswalks"] = [{"id": cw.id, "polygon": cw.polygon.copy()} for cw in self.crosswalks]
        return g

    @classmethod
    def from_networkx(cls, graph: "nx.DiGraph") -> "MapElements":  # noqa: F821
        """Build a map from a :class:`networkx.DiGraph` (the inverse of :meth:`to_networkx`).

        Node keys are the lane ids and must be integers (relabel other keys with
        ``networkx.convert_node_labels_to_integers(graph, label_attribute="name")``). Each node needs a
        ``centerline`` attribute; other :class:`Lane` fields are optional. Successors are the out-edges
        (every edge is a successor link unless its ``relation`` attribute says otherwise); predecessors are
        the node attribute ``predecessors`` if present, else the in-edges. Crosswalks are read from
        ``graph.graph["crosswalks"]`` if present.
        """
        import networkx as nx

        if not isinstance(graph, nx.DiGraph):
            raise TypeError(f"'graph' must be a networkx.DiGraph, got {type(graph).__name__}")
        lanes = []
        for node, attrs in graph.nodes(data=True):
            if isinstance(node, (bool, np.bool_)) or not isinstance(node, (int, np.integer)):
                raise TypeError(
                    f"'graph' node keys must be integer lane ids, got {node!r}; relabel with "
                    "networkx.convert_node_labels_to_integers(graph, label_attribute='name')"
                )
            if "centerline" not in attrs:
                raise ValueError(f"lane {node}: node has no 'centerline' attribute")
            kwargs = {k: copy.deepcopy(v) for k, v in attrs.items() if k in _LANE_FIELDS}
            kwargs["id"] = int(node)
            kwargs["successors"] = [
                int(v) for _, v, r in graph.out_edges(node, data="relation") if r in (None, "successor")
            ]
            if "predecessors" not in attrs:
                kwargs["predecessors"] = [
                    int(u) for u, _, r in graph.in_edges(node, data="relation") if r in (None, "successor")
                ]
            lanes.append(Lane(**kwargs))
        crosswalks = [Crosswalk(id=c["id"], polygon=c["polygon"]) for c in graph.graph.get("crosswalks", [])]
        return cls(lanes=lanes, crosswalks=crosswalks)
