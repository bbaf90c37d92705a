"""Radius and nearest-neighbour queries by spatial hashing in numpy (float64, no torch-cluster/pyg-lib).

Points are binned into square cells of side ``r``; a query only looks at the 3 x 3 cells around it, so the
cost grows with the number of points and the number of returned pairs, never with their product.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np


def _expand_ranges(lo: np.ndarray, hi: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """For ranges ``[lo_i, hi_i)`` return (range index, position) of every element, vectorised."""
    counts = hi - lo
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(lo)), counts)
    start = np.cumsum(counts) - counts
    pos = np.arange(total) - np.repeat(start, counts) + np.repeat(lo, counts)
    return owner, pos


def first_minimum_per_group(group: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Position of the first minimum of ``value`` in each run of equal ``group`` (``group`` sorted, so each
    group is contiguous): with candidates in ascending order inside a group, ties go to the lower one."""
    start = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    vmin = np.minimum.reduceat(value, start)
    hit = np.flatnonzero(value == np.repeat(vmin, np.diff(np.r_[start, len(group)])))
    return hit[np.r_[True, group[hit[1:]] != group[hit[:-1]]]]


def radius_pairs(
    query: np.ndarray,
    points: np.ndarray,
    r: float,
    query_group: Optional[np.ndarray] = None,
    point_group: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs ``(q, p)`` with ``|query[q] - points[p]| < r`` (and, when groups are given,
    ``query_group[q] == point_group[p]``).

    Args:
        query (np.ndarray): ``[Q, 2]`` float64.
        points (np.ndarray): ``[P, 2]`` float64.
        r (float): Radius (strict), > 0.
        query_group (np.ndarray, optional): ``[Q]`` non-negative int64 group of each query.
        point_group (np.ndarray, optional): ``[P]`` group of each point; given with ``query_group``.

    Returns:
        ``(q_index [M], p_index [M], distance [M])``, sorted by ``q`` then ``p``.
    """
    query = np.asarray(query, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))
    if (query_group is None) != (point_group is None):
        raise ValueError("'query_group' and 'point_group' must be given together")
    if len(query) == 0 or len(points) == 0:
        return empty
    if not r > 0:
        raise ValueError(f"'r' must be > 0, got {r}")
    lo = np.minimum(query.min(0), points.min(0))
    cq = np.floor((query - lo) / r).astype(np.int64) + 1
    cp = np.floor((points - lo) / r).astype(np.int64) + 1
    nx = int(max(cq[:, 0].max(), cp[:, 0].max())) + 2
    ny = int(max(cq[:, 1].max(), cp[:, 1].max())) + 2
    kp = cp[:, 0] * ny + cp[:, 1]
    kq = cq[:, 0] * ny + cq[:, 1]
    if query_group is not None:
        # one block of nx * ny cells per group: the 3 x 3 neighbourhood never leaves its block
        gq = np.asarray(query_group, dtype=np.int64)
        gp = np.asarray(point_group, dtype=np.int64)
        if (int(max(gq.max(), gp.max())) + 1) * nx * ny >= 2**62:
            raise ValueError(f"radius {r} is too small for the extent of the points and the number of groups")
        kp = kp + gp * (nx * ny)
        kq = kq + gq * (nx * ny)
    order = np.argsort(kp, kind="stable")
    kp_sorted = kp[order]
    # The three cells (x + dx, y - 1 .. y + 1) are consecutive keys: one range per column, three per query.
    keys = (kq[:, None] + (np.arange(-1, 2) * ny)[None, :]).reshape(-1)  # [Q * 3]
    start = np.searchsorted(kp_sorted, keys - 1, side="left")
    stop = np.searchsorted(kp_sorted, keys + 1, side="right")
    owner, pos = _expand_ranges(start, stop)
    qi = owner // 3
    pi = order[pos]
    d = np.linalg.norm(query[qi] - points[pi], axis=1)
    keep = d < r
    qi, pi, d = qi[keep], pi[keep], d[keep]
    # qi is already ascending; order p within each q with one sort of a combined key
    srt = np.argsort(qi * len(points) + pi)
    return qi[srt], pi[srt], d[srt]


def nearest(
    query: np.ndarray, points: np.ndarray, search_radius: float = 25.0, chunk: int = 4096, exact: bool = True
) -> Tuple[np.ndarray, np.ndarray]:
    """Index and distance of the nearest point of ``points`` ``[P, 2]`` for each ``query`` ``[Q, 2]``.

    Candidates come from :func:`radius_pairs` within ``search_radius``; the few queries with none
    there fall back to an exact search over all points, in chunks of ``chunk`` queries (with
    ``exact=False`` they get index ``-1`` and distance ``inf`` instead). Ties break towards the lower
    point index.
    """
    query = np.asarray(query, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        raise ValueError("'points' is empty: no nearest neighbour exists")
    idx = np.full(len(query), -1, dtype=np.int64)
    dist = np.full(len(query), np.inf)
    if len(query) == 0:
        return idx, dist
    qi, pi, d = radius_pairs(query, points, search_radius)
    if len(qi):
        # pairs come sorted by q then p: per q, the first pair at the minimum distance is the nearest
        # point with ties to the lower index (no sort needed)
        hit = first_minimum_per_group(qi, d)
        idx[qi[hit]] = pi[hit]
        dist[qi[hit]] = d[hit]
    missing = np.flatnonzero(idx < 0) if exact else np.zeros(0, dtype=np.int64)
    for s in range(0, len(missing), chunk):
        m = missing[s : s + chunk]
        dd = np.linalg.norm(query[m, None, :] - points[None, :, :], axis=-1)
        j = dd.argmin(1)
        idx[m] = j
        dist[m] = dd[np.arange(len(m)), j]
    return idx, dist


def nearest_in_groups(
    query: np.ndarray,
    query_group: np.ndarray,
    points: np.ndarray,
    point_group: np.ndarray,
    search_radius: float,
) -> Tuple[np.ndarray, np.ndarray]:
    """Index and distance of the nearest point of the same group for each query (exact; ties break
    towards the lower point index).

    A query first looks within ``search_radius``; the queries with no candidate there look again with
    twice the radius, until the radius spans all the points. Queries of a group with no points get
    index ``-1`` and distance ``inf``. The cost grows with the points near each query, so nearest
    neighbours among long polylines stay linear in their length.

    Args:
        query (np.ndarray): ``[Q, 2]`` float64.
        query_group (np.ndarray): ``[Q]`` non-negative int64.
        points (np.ndarray): ``[P, 2]`` float64.
        point_group (np.ndarray): ``[P]`` non-negative int64.
        search_radius (float): First search radius, > 0.
    """
    query = np.asarray(query, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    query_group = np.asarray(query_group, dtype=np.int64)
    point_group = np.asarray(point_group, dtype=np.int64)
    idx = np.full(len(query), -1, dtype=np.int64)
    dist = np.full(len(query), np.inf)
    todo = np.flatnonzero(np.isin(query_group, point_group))
    if len(todo) == 0:
        return idx, dist
    lo = np.minimum(query.min(0), points.min(0))
    hi = np.maximum(query.max(0), points.max(0))
    span = float(np.linalg.norm(hi - lo))
    r = float(search_radius)
    while len(todo):
        # only the points of the groups still searched take part
        cand = np.flatnonzero(np.isin(point_group, query_group[todo]))
        qi, pi, d = radius_pairs(query[todo], points[cand], r, query_group[todo], point_group[cand])
        if len(qi):
            hit = first_minimum_per_group(qi, d)
            idx[todo[qi[hit]]] = cand[pi[hit]]
            dist[todo[qi[hit]]] = d[hit]
        todo = todo[idx[todo] < 0]
        if r > span:  # every point was within reach: nothing can be left
            assert len(todo) == 0
        r *= 2.0
    return idx, dist
