"""Sanity checks of simulated traffic: box overlaps, physical bounds, lane changes (used by the tests and the
statistics script)."""

from __future__ import annotations

from typing import Dict

import numpy as np


def boxes_overlap(
    center_a: np.ndarray,
    yaw_a: np.ndarray,
    size_a: np.ndarray,
    center_b: np.ndarray,
    yaw_b: np.ndarray,
    size_b: np.ndarray,
) -> np.ndarray:
    r"""Whether oriented boxes overlap (separating axis theorem), elementwise.

    Args:
        center_a (np.ndarray): ``[N, 2]`` box centres. yaw_a: ``[N]``. size_a: ``[N, 2]`` (length, width).
        center_b, yaw_b, size_b: the same for the other box of each pair.

    Returns:
        ``[N]`` bool.
    """
    delta = center_b - center_a
    axes_a = np.stack([np.cos(yaw_a), np.sin(yaw_a)], 1), np.stack([-np.sin(yaw_a), np.cos(yaw_a)], 1)
    axes_b = np.stack([np.cos(yaw_b), np.sin(yaw_b)], 1), np.stack([-np.sin(yaw_b), np.cos(yaw_b)], 1)
    ha, hb = 0.5 * size_a, 0.5 * size_b
    separated = np.zeros(len(delta), bool)
    for n in (*axes_a, *axes_b):
        ra = ha[:, 0] * np.abs((axes_a[0] * n).sum(1)) + ha[:, 1] * np.abs((axes_a[1] * n).sum(1))
        rb = hb[:, 0] * np.abs((axes_b[0] * n).sum(1)) + hb[:, 1] * np.abs((axes_b[1] * n).sum(1))
        separated |= np.abs((delta * n).sum(1)) > ra + rb
    return ~separated


def find_overlaps(table: Dict[str, np.ndarray]) -> np.ndarray:
    r"""Rows ``[K, 2]`` of vehicle pairs whose boxes overlap at the same step of the same map, in a
    :meth:`pyg_gorela.sim.Recording.table`."""
    key = table["map"] * 1_000_000 + table["step"]
    order = np.argsort(key, kind="stable")
    key_s = key[order]
    bounds = np.flatnonzero(np.diff(key_s)) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [len(key_s)]])
    xy = np.stack([table["x"], table["y"]], 1)
    size = np.stack([table["length"], table["width"]], 1)
    reach = 0.5 * np.hypot(size[:, 0], size[:, 1])
    pairs = []
    for a, b in zip(starts, ends):
        idx = order[a:b]
        if len(idx) < 2:
            continue
        i, j = np.triu_indices(len(idx), 1)
        i, j = idx[i], idx[j]
        near = np.linalg.norm(xy[i] - xy[j], axis=1) < reach[i] + reach[j]
        i, j = i[near], j[near]
        if len(i):
            hit = boxes_overlap(xy[i], table["yaw"][i], size[i], xy[j], table["yaw"][j], size[j])
            pairs.append(np.stack([i[hit], j[hit]], 1))
    return np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)


def tracks_by_vehicle(table: Dict[str, np.ndarray]):
    """Yield ``(rows)`` index arrays, one per (map, vehicle), sorted by step."""
    order = np.lexsort((table["step"], table["uid"], table["map"]))
    m, u = table["map"][order], table["uid"][order]
    cut = np.flatnonzero((np.diff(m) != 0) | (np.diff(u) != 0)) + 1
    return np.split(order, cut)
