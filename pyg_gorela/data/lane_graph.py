"""The lane graph of a map (paper Sec. IV "Lane-graph encoder", appendix "Input features").

Centerlines are cut into lane-segment nodes of about ``spacing`` metres; crosswalk polygons are sampled
on a grid of the same pitch. Everything is vectorised over all lanes at once (a Python loop over lanes
only to collect their arrays), so the cost grows linearly with the map.
"""

from __future__ import annotations

import math
from typing import Dict, List, Tuple

import numpy as np
import torch
from torch_geometric.data import HeteroData

from pyg_gorela.data.map import LANE_TYPES, MARK_TYPES, MapElements
from pyg_gorela.data.spatial import first_minimum_per_group, nearest_in_groups, radius_pairs

#: Lane-lane relations, each stored as ``('lane', name, 'lane')``, in this order.
#: ``successor_k``: edge ``i -> j`` when ``j`` is reached from ``i`` in ``k`` successor hops;
#: ``predecessor_k`` is its reverse; ``left``/``right``: ``j`` is the nearest node of the left/right
#: neighbour lane of ``i``'s lane; ``conflict``: both directions, see :func:`build_lane_graph`.
LANE_RELATIONS: Tuple[str, ...] = tuple(
    [f"successor_{k}" for k in range(1, 6)] + [f"predecessor_{k}" for k in range(1, 6)] + ["left", "right", "conflict"]
)

#: Mark colours and patterns (one-hot each; ``NONE`` is all zeros).
MARK_COLORS: Tuple[str, ...] = ("WHITE", "YELLOW", "BLUE")
MARK_PATTERNS: Tuple[str, ...] = (
    "SOLID",
    "DASHED",
    "DOUBLE_SOLID",
    "DOUBLE_DASH",
    "DASH_SOLID",
    "SOLID_DASH",
    "UNKNOWN",
)


def _mark_table() -> np.ndarray:
    table = np.zeros((len(MARK_TYPES), len(MARK_COLORS) + len(MARK_PATTERNS)), dtype=np.float32)
    for i, name in enumerate(MARK_TYPES):
        if name == "NONE":
            continue
        for c, color in enumerate(MARK_COLORS):
            if name.endswith(color):
                table[i, c] = 1
                name = name[: -len(color) - 1]
        # longest pattern name first so that DASH_SOLID is not read as SOLID
        for p in sorted(range(len(MARK_PATTERNS)), key=lambda k: -len(MARK_PATTERNS[k])):
            if name == MARK_PATTERNS[p]:
                table[i, len(MARK_COLORS) + p] = 1
                break
        else:
            raise AssertionError(f"unparsed mark type {name}")
    return table


_MARK_TABLE = _mark_table()
_MARK_INDEX = {name: i for i, name in enumerate(MARK_TYPES)}
_MARK_FEATURES = [f"{c.lower()}" for c in MARK_COLORS] + [p.lower() for p in MARK_PATTERNS]

#: Column names of ``data['lane'].x``.
LANE_FEATURE_NAMES: Tuple[str, ...] = tuple(
    [
        "length",
        "width",
        "curvature",
        "speed_limit",
        "speed_limit_known",
        "left_boundary_distance",
        "right_boundary_distance",
    ]
    + [f"left_mark_{f}" for f in _MARK_FEATURES]
    + [f"right_mark_{f}" for f in _MARK_FEATURES]
    + ["is_intersection", "is_crosswalk"]
    + [f"lane_type_{t.lower()}" for t in LANE_TYPES]
    + [f"degree_{r}" for r in LANE_RELATIONS]
)
LANE_FEATURE_DIM: int = len(LANE_FEATURE_NAMES)

DEFAULT_LANE_WIDTH = 3.5  # metres, used when a lane has neither width nor boundaries


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


#: Groups (a lane and its boundary, a pair of neighbour lanes) with at most this many (node, candidate)
#: pairs measure them all; larger ones search spatially. Both give the same bits; the bound keeps the
#: all-pairs work linear (at most 64 pairs a node) and spares the search's overhead on urban maps.
_ALL_PAIRS_LIMIT = 4096


class _Segments:
    """The segments of a list of polylines (a one-point polyline is one segment of length 0) and the
    distance of points to chosen segments, computed on 1-D components in a fixed order of operations:
    a pair's distance has the same bits whichever other pairs are computed with it."""

    def __init__(self, polylines: List[np.ndarray]):
        a = np.concatenate([p[:-1] if len(p) > 1 else p for p in polylines])
        b = np.concatenate([p[1:] if len(p) > 1 else p for p in polylines])
        self.count = np.array([max(len(p) - 1, 1) for p in polylines], dtype=np.int64)
        self.start = np.cumsum(self.count) - self.count
        self.half_length = 0.5 * np.linalg.norm(b - a, axis=1)
        self.ax, self.ay = a[:, 0].copy(), a[:, 1].copy()
        self.abx, self.aby = b[:, 0] - self.ax, b[:, 1] - self.ay
        denom = self.abx * self.abx + self.aby * self.aby
        self.denom = np.where(denom > 0, denom, 1.0)

    def distance(self, px: np.ndarray, py: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """Distance of the points ``(px[i], py[i])`` to the segments ``seg[i]``."""
        ax, ay, sx, sy = self.ax[seg], self.ay[seg], self.abx[seg], self.aby[seg]
        t = (px - ax) * sx
        t += (py - ay) * sy
        t /= self.denom[seg]
        np.clip(t, 0.0, 1.0, out=t)
        # p - (a + t * ab), squared norm, square root
        dx = px - (ax + t * sx)
        dy = py - (ay + t * sy)
        dx *= dx
        dy *= dy
        dx += dy
        return np.sqrt(dx, out=dx)


def _point_polyline_distance(points: np.ndarray, point_group: np.ndarray, polylines: List[np.ndarray]) -> np.ndarray:
    """Distance of each point to the polyline ``polylines[point_group[i]]`` (vectorised over groups).

    Only the segments that can be the nearest are measured where a polyline has many (long highway
    lanes), so the cost is linear in the number of points and vertices, not in their product. With ``U``
    the distance to the nearest vertex of the polyline, the nearest segment has an end point within
    ``U + half its length`` (its closest point lies on it, at most half its length from one end): those
    segments are the candidates, and the result is the minimum over all segments, bit for bit.
    Returns ``[len(points)]`` float64."""
    segs = _Segments(polylines)
    cost = np.bincount(point_group, minlength=len(polylines)) * segs.count
    dense = cost[point_group] <= _ALL_PAIRS_LIMIT
    out = np.full(len(points), np.nan)
    # small groups: every (point, segment) pair, in point order
    q = np.flatnonzero(dense)
    if len(q):
        reps = segs.count[point_group[q]]
        owner, seg = _expand_lanes(segs.start[point_group[q]], reps)
        d = segs.distance(points[q, 0][owner], points[q, 1][owner], seg)
        out[q] = np.minimum.reduceat(d, np.cumsum(reps) - reps)
    q_sparse = np.flatnonzero(~dense)
    if len(q_sparse):
        q, seg = _candidate_segments(points[q_sparse], point_group[q_sparse], polylines, segs)
        q = q_sparse[q]
        order = np.argsort(q, kind="stable")
        q, seg = q[order], seg[order]
        d = segs.distance(points[q, 0], points[q, 1], seg)
        start = np.flatnonzero(np.r_[True, q[1:] != q[:-1]])
        out[q[start]] = np.minimum.reduceat(d, start)
    return out


def _candidate_segments(
    points: np.ndarray, point_group: np.ndarray, polylines: List[np.ndarray], segs: _Segments
) -> Tuple[np.ndarray, np.ndarray]:
    """(point, segment) pairs that include a nearest segment of each point's polyline (see
    :func:`_point_polyline_distance`), found by radius searches around the points."""
    groups = np.unique(point_group)
    nv = np.array([len(polylines[g]) for g in groups], dtype=np.int64)
    vert = np.concatenate([polylines[g] for g in groups])
    vert_group = np.repeat(groups, nv)
    vert_local = np.arange(len(vert)) - np.repeat(np.cumsum(nv) - nv, nv)
    half_max = np.maximum.reduceat(segs.half_length, segs.start)
    first = max(float(half_max[groups].max()), 1.0)
    _, u = nearest_in_groups(points, point_group, vert, vert_group, search_radius=first)
    scale = float(np.abs(vert).max(initial=0.0)) + float(np.abs(points).max(initial=0.0))
    reach = u + half_max[point_group] + 1e-6 * (1.0 + scale * 1e-3)  # a margin far above rounding
    # radius search in bins of reaches within a factor two, each point's vertices within its reach
    level = np.floor(np.log2(reach / reach.min())).astype(np.int64)
    q_all, v_all = [], []
    for k in np.unique(level):
        sel = np.flatnonzero(level == k)
        qi, vi, d = radius_pairs(points[sel], vert, float(reach[sel].max()), point_group[sel], vert_group)
        keep = d < reach[sel[qi]]
        q_all.append(sel[qi[keep]])
        v_all.append(vi[keep])
    q, v = np.concatenate(q_all), np.concatenate(v_all)
    # the segments before and after each candidate vertex
    g, j = vert_group[v], vert_local[v]
    q = np.concatenate([q, q])
    local = np.concatenate([j - 1, j])
    g = np.concatenate([g, g])
    ok = (local >= 0) & (local < segs.count[g])
    return q[ok], segs.start[g[ok]] + local[ok]


def _resample_lanes(map: MapElements, spacing: float) -> Dict[str, np.ndarray]:
    """Cut every centerline into segments of about ``spacing`` metres (vectorised over all lanes)."""
    lines = []
    for lane in map.lanes:
        c = lane.centerline
        keep = np.ones(len(c), dtype=bool)
        keep[1:] = np.abs(np.diff(c, axis=0)).sum(1) > 0  # repair: drop repeated consecutive points
        lines.append(c[keep])
    counts = np.array([len(c) for c in lines], dtype=np.int64)
    pts = np.concatenate(lines)
    lane_of_pt = np.repeat(np.arange(len(lines)), counts)
    pt_start = np.cumsum(counts) - counts
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    seg[pt_start[1:] - 1] = 0.0  # no arc length between the end of one lane and the start of the next
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    lane_len = cum[pt_start + counts - 1] - cum[pt_start]
    # global, strictly increasing arc length: lane l occupies [off_l, off_l + len_l], gaps of 1 m between
    off = np.cumsum(np.concatenate([[0.0], lane_len[:-1] + 1.0]))
    s_glob = cum - cum[pt_start][lane_of_pt] + off[lane_of_pt]

    n_seg = np.maximum(1, np.round(lane_len / spacing)).astype(np.int64)
    node_lane = np.repeat(np.arange(len(lines)), n_seg)
    k = np.arange(int(n_seg.sum())) - np.repeat(np.cumsum(n_seg) - n_seg, n_seg)
    step = lane_len / n_seg
    s0 = off[node_lane] + k * step[node_lane]
    s1 = np.minimum(s0 + step[node_lane], off[node_lane] + lane_len[node_lane])
    sm = 0.5 * (s0 + s1)

    def interp(s: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(s, s_glob, pts[:, 0]), np.interp(s, s_glob, pts[:, 1])], axis=1)

    p0, p1, pm = interp(s0), interp(s1), interp(sm)
    yaw = np.arctan2(p1[:, 1] - p0[:, 1], p1[:, 0] - p0[:, 0])
    # tangent of the original polyline just after s0 and just before s1: their difference is the turning
    seg_dir = np.arctan2(np.diff(pts[:, 1]), np.diff(pts[:, 0]))
    first_seg = pt_start[node_lane]
    last_seg = pt_start[node_lane] + counts[node_lane] - 2
    i0 = np.clip(np.searchsorted(s_glob, s0, side="right") - 1, first_seg, last_seg)
    i1 = np.clip(np.searchsorted(s_glob, s1, side="left") - 1, first_seg, last_seg)
    curvature = _wrap(seg_dir[i1] - seg_dir[i0]) / step[node_lane]
    return dict(pos=pm, yaw=yaw, length=step[node_lane], curvature=curvature, lane=node_lane, n_seg=n_seg)


def _sample_crosswalks(map: MapElements, spacing: float) -> Dict[str, np.ndarray]:
    """Sample crosswalk polygons uniformly on a grid aligned with each polygon's longest edge."""
    pos, yaw, length, width, owner = [], [], [], [], []
    for c, cw in enumerate(map.crosswalks):
        poly = cw.polygon
        ring = np.concatenate([poly, poly[:1]])
        edges = np.diff(ring, axis=0)
        elen = np.linalg.norm(edges, axis=1)
        # first edge (in polygon order) of maximal length; the tolerance makes ties of equal sides
        # (rectangles) resolve the same way after a rotation, so the nodes stay equivariant
        e = int(np.flatnonzero(elen >= elen.max() * (1 - 1e-9))[0])
        theta = math.atan2(edges[e, 1], edges[e, 0])
        u = np.array([math.cos(theta), math.sin(theta)])
        v = np.array([-u[1], u[0]])
        center = poly.mean(0)
        pu, pv = (poly - center) @ u, (poly - center) @ v
        span_u, span_v = pu.max() - pu.min(), pv.max() - pv.min()
        nu = max(1, int(round(span_u / spacing)))
        nv = max(1, int(round(span_v / spacing)))
        gu = pu.min() + (np.arange(nu) + 0.5) * span_u / nu
        gv = pv.min() + (np.arange(nv) + 0.5) * span_v / nv
        grid = center + gu[:, None, None] * u + gv[None, :, None] * v
        grid = grid.reshape(-1, 2)
        inside = _points_in_polygon(grid, poly)
        grid = grid[inside] if inside.any() else center[None]
        pos.append(grid)
        yaw.append(np.full(len(grid), theta))
        length.append(np.full(len(grid), span_u / nu))
        width.append(np.full(len(grid), span_v))
        owner.append(np.full(len(grid), c, dtype=np.int64))
    if not pos:
        z = np.zeros(0)
        return dict(pos=np.zeros((0, 2)), yaw=z, length=z, width=z, crosswalk=np.zeros(0, np.int64))
    return dict(
        pos=np.concatenate(pos),
        yaw=np.concatenate(yaw),
        length=np.concatenate(length),
        width=np.concatenate(width),
        crosswalk=np.concatenate(owner),
    )


def _points_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorised over points and edges."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    px, py = points[:, 0:1], points[:, 1:2]
    cond = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    dy = b[:, 1] - a[:, 1]
    x_cross = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / np.where(dy == 0, 1, dy)
    return ((cond & (px < x_cross)).sum(1) % 2) == 1


def _expand_lanes(first: np.ndarray, count: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(range index, element) of every element ``first[i] .. first[i] + count[i] - 1`` of every range ``i``."""
    owner = np.repeat(np.arange(len(first)), count)
    return owner, np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count) + first[owner]


def _neighbour_edges(
    pos: np.ndarray, first_node: np.ndarray, n_seg: np.ndarray, lane_pairs: np.ndarray, n: int, spacing: float
) -> np.ndarray:
    """Edges ``s -> t`` from every node ``s`` of lane ``a`` to the nearest node ``t`` of lane ``b`` (ties to
    the lower ``t``), for every lane pair ``(a, b)`` of ``lane_pairs`` ``[K, 2]``.

    Pairs of long lanes use a nearest-neighbour search grouped by lane pair, so the cost grows with the
    nodes of the two lanes, not with their product (two parallel 20 km lanes have 45 million node pairs)."""
    if len(lane_pairs) == 0:
        return np.zeros((2, 0), dtype=np.int64)
    na, nb = n_seg[lane_pairs[:, 0]], n_seg[lane_pairs[:, 1]]
    dense = na * nb <= _ALL_PAIRS_LIMIT
    # small pairs: all (node of a, node of b) combinations; per node s (its candidates t contiguous,
    # t ascending) the nearest t, ties to the lower t
    lp = lane_pairs[dense]
    pair_of, w = _expand_lanes(np.zeros(len(lp), dtype=np.int64), na[dense] * nb[dense])
    nb_of = nb[dense][pair_of]
    s = first_node[lp[pair_of, 0]] + w // nb_of
    t = first_node[lp[pair_of, 1]] + w % nb_of
    hit = first_minimum_per_group(s, np.linalg.norm(pos[s] - pos[t], axis=1)) if len(s) else s
    src, dst = [s[hit]], [t[hit]]
    lp = lane_pairs[~dense]
    if len(lp):
        # large pairs (long lanes side by side): the nearest node is usually within a few spacings
        pair_s, s = _expand_lanes(first_node[lp[:, 0]], n_seg[lp[:, 0]])
        pair_t, t = _expand_lanes(first_node[lp[:, 1]], n_seg[lp[:, 1]])
        hit, _ = nearest_in_groups(pos[s], pair_s, pos[t], pair_t, search_radius=max(4.0 * spacing, 10.0))
        src.append(s)
        dst.append(t[hit])
    return _unique_edges(np.concatenate(src), np.concatenate(dst), n)


def _unique_edges(src: np.ndarray, dst: np.ndarray, n: int) -> np.ndarray:
    key = np.unique(src.astype(np.int64) * n + dst.astype(np.int64))
    return np.stack([key // n, key % n])


def _by_destination(edge_index: np.ndarray) -> np.ndarray:
    """Edges ordered by destination, then source: the scatter of a max over each node's messages then reads
    them in order (2-4x faster on CPU), and so do the decoder's copies of them."""
    return edge_index[:, np.lexsort((edge_index[0], edge_index[1]))]


def _dilate(hop1: np.ndarray, num: int, n: int) -> List[np.ndarray]:
    """``[hop1, hop2, ..., hop_num]``: k-hop reachability by edge composition (no self loops)."""
    order = np.argsort(hop1[0], kind="stable")
    src_sorted, dst_sorted = hop1[0][order], hop1[1][order]
    out = [hop1]
    cur = hop1
    for _ in range(num - 1):
        lo = np.searchsorted(src_sorted, cur[1], side="left")
        hi = np.searchsorted(src_sorted, cur[1], side="right")
        counts = hi - lo
        owner = np.repeat(np.arange(cur.shape[1]), counts)
        pos = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(lo, counts)
        s, d = cur[0][owner], dst_sorted[pos]
        keep = s != d
        cur = _unique_edges(s[keep], d[keep], n)
        out.append(cur)
    return out


def build_lane_graph(
    map: MapElements,
    spacing: float = 3.0,
    crosswalk_spacing: float | None = None,
    conflict_radius: float = 2.5,
    validate: bool = True,
) -> HeteroData:
    r"""Builds the lane graph of a map: lane-segment and crosswalk nodes and the lane relations of
    `"GoRela" <https://arxiv.org/abs/2211.02545>`_ (Sec. IV, appendix "Input features").

    Every centerline of length :math:`L` is cut into :math:`\max(1, \mathrm{round}(L / s))` segments of
    equal arc length (:math:`s` = ``spacing``). A segment node's pose is its arc-length midpoint and the
    heading of its chord. Crosswalks are sampled on a grid of pitch ``crosswalk_spacing`` aligned with the
    polygon's longest edge (the polygon's centroid if no grid point falls inside), with that edge's heading.

    Relations (``('lane', r, 'lane')`` for ``r`` in :obj:`LANE_RELATIONS`, edge ``i -> j`` = source
    ``i``, target ``j``): ``successor_k`` (``j`` is ``k`` hops downstream of ``i``, :math:`k = 1..5`),
    ``predecessor_k`` (its reverse), ``left`` / ``right`` (``j`` is the node of the left / right neighbour
    lane nearest to ``i``), and ``conflict``: both directions of every pair of nodes closer than
    ``conflict_radius`` that belong to distinct map entities and are not linked by any other relation.

    Node features ``data['lane'].x`` are listed in :obj:`LANE_FEATURE_NAMES`: length, width, curvature
    (signed, 1/m, left turn positive), speed limit (m/s, 0 when unknown) and a known flag, distance from
    the centerline to the left / right boundary, left / right mark colour and pattern (one-hot), intersection
    and crosswalk flags, lane type (one-hot) and the in-degree of each relation. All are invariant to
    rotations and translations of the map.

    Args:
        map (MapElements): The map (validated first unless ``validate=False``).
        spacing (float, optional): Node spacing in metres along centerlines (3 urban, 10 highway).
            (default: :obj:`3.0`)
        crosswalk_spacing (float, optional): Grid pitch for crosswalk nodes; ``spacing`` when
            :obj:`None`. (default: :obj:`None`)
        conflict_radius (float, optional): Conflict edge radius in metres. (default: :obj:`2.5`)
        validate (bool, optional): Call :meth:`MapElements.validate` first. (default: :obj:`True`)

    Returns:
        :class:`~torch_geometric.data.HeteroData` with ``data['lane'].pose`` ``[N, 3]`` float64 (map frame),
        ``x`` ``[N, F]`` float32, ``entity`` ``[N]`` int64 (lanes ``0..L-1`` in map order, then crosswalks),
        ``is_crosswalk`` ``[N]`` bool, ``length`` ``[N]`` float32, ``map_id`` ``[N]`` int64 (lane or crosswalk
        id), and the thirteen relations, each ordered by target node, then source node.
    """
    if not isinstance(map, MapElements):
        raise TypeError(f"'map' must be a MapElements, got {type(map).__name__}")
    for name, val in (("spacing", spacing), ("conflict_radius", conflict_radius)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"'{name}' must be a finite number > 0, got {val!r}")
    crosswalk_spacing = spacing if crosswalk_spacing is None else crosswalk_spacing
    if not (math.isfinite(crosswalk_spacing) and crosswalk_spacing > 0):
        raise ValueError(f"'crosswalk_spacing' must be a finite number > 0, got {crosswalk_spacing!r}")
    if validate:
        map.validate()
    elif len(map.lanes) == 0:
        raise ValueError("map has no lanes: a scene needs at least one lane")

    lanes = map.lanes
    num_lanes = len(lanes)
    ln = _resample_lanes(map, float(spacing))
    cw = _sample_crosswalks(map, float(crosswalk_spacing))
    n_lane_nodes = len(ln["lane"])
    n = n_lane_nodes + len(cw["crosswalk"])
    first_node = np.cumsum(ln["n_seg"]) - ln["n_seg"]
    last_node = first_node + ln["n_seg"] - 1
    index_of = {lane.id: i for i, lane in enumerate(lanes)}

    # successor_1: inside each lane, then last node of a lane -> first node of each successor lane
    inner = np.arange(n_lane_nodes - 1)
    inner = inner[ln["lane"][inner] == ln["lane"][inner + 1]]
    pairs = [(i, index_of[s]) for i, lane in enumerate(lanes) for s in lane.successors if s in index_of]
    pairs += [(index_of[p], i) for i, lane in enumerate(lanes) for p in lane.predecessors if p in index_of]
    lp = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    src = np.concatenate([inner, last_node[lp[:, 0]]])
    dst = np.concatenate([inner + 1, first_node[lp[:, 1]]])
    keep = src != dst
    succ = _dilate(_unique_edges(src[keep], dst[keep], n), 5, n)
    edges: Dict[str, np.ndarray] = {}
    for k in range(5):
        edges[f"successor_{k + 1}"] = succ[k]
        edges[f"predecessor_{k + 1}"] = succ[k][::-1].copy()

    # left / right: each node -> nearest node of the neighbour lane
    for side in ("left", "right"):
        lp = np.array(
            [
                (i, index_of[getattr(lane, f"{side}_neighbor")])
                for i, lane in enumerate(lanes)
                if getattr(lane, f"{side}_neighbor") in index_of
            ],
            dtype=np.int64,
        ).reshape(-1, 2)
        lp = lp[lp[:, 0] != lp[:, 1]]
        edges[side] = _neighbour_edges(ln["pos"], first_node, ln["n_seg"], lp, n, spacing)

    pos = np.concatenate([ln["pos"], cw["pos"]])
    yaw = np.concatenate([ln["yaw"], cw["yaw"]])
    entity = np.concatenate([ln["lane"], num_lanes + cw["crosswalk"]]).astype(np.int64)

    # conflict: close pairs of distinct entities not linked otherwise (symmetric)
    qi, pj, _ = radius_pairs(pos, pos, conflict_radius)
    keep = (qi < pj) & (entity[qi] != entity[pj])
    qi, pj = qi[keep], pj[keep]
    linked = np.concatenate([np.minimum(e[0], e[1]) * n + np.maximum(e[0], e[1]) for e in edges.values()])
    keep = ~np.isin(qi * n + pj, linked)
    qi, pj = qi[keep], pj[keep]
    edges["conflict"] = _unique_edges(np.concatenate([qi, pj]), np.concatenate([pj, qi]), n)

    # node features ----------------------------------------------------------------------------
    lane_node_lane = ln["lane"]
    x = np.zeros((n, LANE_FEATURE_DIM), dtype=np.float64)
    col = {name: i for i, name in enumerate(LANE_FEATURE_NAMES)}
    length = np.concatenate([ln["length"], cw["length"]])
    x[:, col["length"]] = length
    x[:n_lane_nodes, col["curvature"]] = ln["curvature"]

    # boundary distances: per node, to the lane's own boundary polylines; width/2 where unknown
    lane_width = np.array([lane.width if lane.width is not None else np.nan for lane in lanes])
    dist = {}
    for side in ("left", "right"):
        has = np.array([getattr(lane, f"{side}_boundary") is not None for lane in lanes], dtype=bool)
        dd = np.full(n_lane_nodes, np.nan)
        node_has = has[lane_node_lane]
        if node_has.any():
            polys = [getattr(lane, f"{side}_boundary") for lane in lanes]
            group = np.cumsum(has) - 1
            dd[node_has] = _point_polyline_distance(
                ln["pos"][node_has], group[lane_node_lane[node_has]], [p for p in polys if p is not None]
            )
        dist[side] = dd
    both = ~np.isnan(dist["left"]) & ~np.isnan(dist["right"])
    width = np.where(both, dist["left"] + dist["right"], DEFAULT_LANE_WIDTH)
    explicit = ~np.isnan(lane_width[lane_node_lane])
    width = np.where(explicit, lane_width[lane_node_lane], width)
    for side in ("left", "right"):
        dist[side] = np.where(np.isnan(dist[side]), 0.5 * width, dist[side])
    x[:n_lane_nodes, col["width"]] = width
    x[n_lane_nodes:, col["width"]] = cw["width"]
    x[:n_lane_nodes, col["left_boundary_distance"]] = dist["left"]
    x[:n_lane_nodes, col["right_boundary_distance"]] = dist["right"]
    x[n_lane_nodes:, col["left_boundary_distance"]] = 0.5 * cw["width"]
    x[n_lane_nodes:, col["right_boundary_distance"]] = 0.5 * cw["width"]

    speed = np.array([lane.speed_limit if lane.speed_limit is not None else np.nan for lane in lanes])
    sp = speed[lane_node_lane]
    x[:n_lane_nodes, col["speed_limit"]] = np.nan_to_num(sp, nan=0.0)
    x[:n_lane_nodes, col["speed_limit_known"]] = ~np.isnan(sp)
    nm = len(_MARK_FEATURES)
    for side in ("left", "right"):
        marks = np.array([_MARK_INDEX[getattr(lane, f"{side}_mark")] for lane in lanes], dtype=np.int64)
        c0 = col[f"{side}_mark_{_MARK_FEATURES[0]}"]
        x[:n_lane_nodes, c0 : c0 + nm] = _MARK_TABLE[marks[lane_node_lane]]
    inter = np.array([bool(lane.is_intersection) for lane in lanes])
    x[:n_lane_nodes, col["is_intersection"]] = inter[lane_node_lane]
    x[n_lane_nodes:, col["is_crosswalk"]] = 1.0
    ltype = np.array([LANE_TYPES.index(lane.lane_type) for lane in lanes], dtype=np.int64)
    c0 = col["lane_type_" + LANE_TYPES[0].lower()]
    x[np.arange(n_lane_nodes), c0 + ltype[lane_node_lane]] = 1.0
    for r in LANE_RELATIONS:
        x[:, col[f"degree_{r}"]] = np.bincount(edges[r][1], minlength=n)

    data = HeteroData()
    store = data["lane"]
    store.num_nodes = n
    store.pose = torch.from_numpy(np.concatenate([pos, yaw[:, None]], axis=1))
    store.x = torch.from_numpy(x.astype(np.float32))
    store.entity = torch.from_numpy(entity)
    store.is_crosswalk = torch.from_numpy(np.arange(n) >= n_lane_nodes)
    store.length = torch.from_numpy(length.astype(np.float32))
    ids = np.array([lane.id for lane in lanes] + [c.id for c in map.crosswalks], dtype=np.int64)
    store.map_id = torch.from_numpy(ids[entity])
    for r in LANE_RELATIONS:
        data["lane", r, "lane"].edge_index = torch.from_numpy(
            np.ascontiguousarray(_by_destination(edges[r]), dtype=np.int64)
        )
    return data
