"""Plotting of scene graphs: lane graph, agent boxes, histories, ground-truth futures and K forecasts.

Needs matplotlib, the ``viz`` extra: ``pip install pyg-gorela[viz]``.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Union

import numpy as np
from torch import Tensor

from pyg_gorela.data.tracks import OBJECT_TYPES

_TYPE_COLORS = {
    "vehicle": "tab:blue",
    "bus": "tab:purple",
    "motorcyclist": "tab:green",
    "pedestrian": "tab:red",
    "cyclist": "tab:olive",
}


def _require_matplotlib():
    try:
        import matplotlib.pyplot as plt
        from matplotlib.patches import Polygon
    except ImportError as e:  # pragma: no cover - exercised by monkeypatching in the tests
        raise ImportError("pyg_gorela.viz needs matplotlib: pip install pyg-gorela[viz]") from e
    return plt, Polygon


def _np(x: Union[Tensor, np.ndarray, None]) -> Optional[np.ndarray]:
    if x is None:
        return None
    if isinstance(x, Tensor):
        return x.detach().cpu().double().numpy() if x.is_floating_point() else x.detach().cpu().numpy()
    return np.asarray(x)


def _box(pose: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Corners ``[4, 2]`` of the box of length/width ``size`` at ``pose`` (x, y, yaw)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    half = 0.5 * size
    local = np.array([[half[0], half[1]], [-half[0], half[1]], [-half[0], -half[1]], [half[0], -half[1]]])
    return local @ np.array([[c, s], [-s, c]]) + pose[:2]


def plot_scene(
    data: Any,
    ax: Optional[Any] = None,
    forecasts: Optional[Union[Tensor, np.ndarray]] = None,
    probabilities: Optional[Union[Tensor, np.ndarray]] = None,
    forecast_agents: Optional[Sequence[int]] = None,
    show_future: bool = True,
    show_lane_nodes: bool = False,
    highlight: Optional[Sequence[int]] = None,
    title: Optional[str] = None,
    legend: bool = True,
    radius: Optional[float] = None,
) -> Any:
    r"""Draw one scene graph (the schema of :func:`pyg_gorela.data.build_scene_graph`).

    Lanes are drawn from the ``successor_1`` edges of the lane nodes (their centerlines), agents as boxes at
    t = 0 coloured by type with their observed history, the ground truth future dashed, and forecasts with
    their probability (opacity and label).

    Args:
        data (HeteroData): One scene (for a batch, pass ``batch.get_example(i)``).
        ax (matplotlib.axes.Axes, optional): Where to draw. (default: a new figure)
        forecasts (Tensor, optional): ``[A, K, T, 2]`` trajectories in the scene frame, for all agents or for
            the agents ``forecast_agents`` (then ``[len(forecast_agents), K, T, 2]``). (default: :obj:`None`)
        probabilities (Tensor, optional): ``[A, K]`` (or ``[len(forecast_agents), K]``) mode probabilities.
            (default: :obj:`None`)
        forecast_agents (list[int], optional): Agent indices the forecasts belong to. (default: all agents)
        show_future (bool): Draw the ground-truth futures ``agent.y`` where valid. (default: :obj:`True`)
        show_lane_nodes (bool): Mark the lane node centroids. (default: :obj:`False`)
        highlight (list[int], optional): Agents drawn in orange (e.g. the one whose forecasts are shown).
        title (str, optional): Axes title. (default: :obj:`None`)
        legend (bool): Draw a legend of the agent types. (default: :obj:`True`)
        radius (float, optional): Show only ``radius`` metres around the highlighted agents (all agents when
            none is highlighted); the whole scene when :obj:`None`. (default: :obj:`None`)

    Returns:
        The matplotlib Axes.
    """
    plt, Polygon = _require_matplotlib()
    if not hasattr(data, "node_types") or "lane" not in data.node_types:
        raise TypeError("'data' must be a scene HeteroData with 'lane' nodes (see build_scene_graph)")
    if getattr(data, "num_graphs", 1) > 1 and hasattr(data, "batch_size"):
        raise ValueError(f"'data' is a batch of {data.num_graphs} scenes; pass one: batch.get_example(i)")
    if ax is None:
        _, ax = plt.subplots(figsize=(8, 8))
    lane_pose = _np(data["lane"].pose)
    et = ("lane", "successor_1", "lane")
    if et in data.edge_types and data[et].edge_index.numel():
        ei = _np(data[et].edge_index)
        segs = np.stack([lane_pose[ei[0], :2], lane_pose[ei[1], :2]], 1)
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors="0.75", linewidths=1.0, zorder=1))
    if show_lane_nodes or et not in data.edge_types:
        ax.scatter(lane_pose[:, 0], lane_pose[:, 1], s=3, c="0.6", zorder=1)
    highlight = set(int(i) for i in (highlight or []))
    seen_types = set()
    if "agent" in data.node_types and data["agent"].num_nodes:
        agent = data["agent"]
        pose = _np(agent.pose)
        size = _np(agent.size) if "size" in agent else np.tile([4.5, 2.0], (len(pose), 1))
        types = _np(agent.type) if "type" in agent else np.zeros(len(pose), np.int64)
        hist = _np(agent.history_pose) if "history_pose" in agent else None
        obs = _np(agent.history_observed) if "history_observed" in agent else None
        for a in range(len(pose)):
            name = OBJECT_TYPES[int(types[a])] if 0 <= int(types[a]) < len(OBJECT_TYPES) else "unknown"
            color = "tab:orange" if a in highlight else _TYPE_COLORS.get(name, "tab:gray")
            label = None if name in seen_types else name
            seen_types.add(name)
            ax.add_patch(
                Polygon(
                    _box(pose[a], size[a]),
                    closed=True,
                    facecolor=color,
                    edgecolor="k",
                    linewidth=0.5,
                    alpha=0.9,
                    zorder=4,
                    label=label,
                )
            )
            if hist is not None:
                h = hist[a][obs[a]] if obs is not None else hist[a]
                ax.plot(h[:, 0], h[:, 1], "-", color=color, linewidth=2.0, zorder=3)
            if show_future and "y" in agent:
                y = _np(agent.y)[a]
                valid = _np(agent.y_valid)[a] if "y_valid" in agent else np.ones(len(y), bool)
                if valid.any():
                    f = np.concatenate([pose[a][None, :2], y[valid]])
                    ax.plot(f[:, 0], f[:, 1], "--", color="0.35", linewidth=1.0, zorder=2)
    if forecasts is not None:
        fc = _np(forecasts)
        if fc.ndim != 4 or fc.shape[-1] != 2:
            raise ValueError(f"'forecasts' must have shape [A, K, T, 2], got {list(fc.shape)}")
        who = list(range(len(fc))) if forecast_agents is None else [int(i) for i in forecast_agents]
        if len(who) != len(fc):
            raise ValueError(f"'forecasts' has {len(fc)} agents but 'forecast_agents' names {len(who)}")
        prob = _np(probabilities)
        if prob is not None and prob.shape != fc.shape[:2]:
            raise ValueError(f"'probabilities' must have shape {list(fc.shape[:2])}, got {list(prob.shape)}")
        cmap = plt.get_cmap("autumn")
        for row, a in enumerate(who):
            start = _np(data["agent"].pose)[a, :2]
            for k in range(fc.shape[1]):
                p = 1.0 / fc.shape[1] if prob is None else float(prob[row, k])
                traj = np.concatenate([start[None], fc[row, k]])
                ax.plot(
                    traj[:, 0],
                    traj[:, 1],
                    "-",
                    color=cmap(k / max(fc.shape[1] - 1, 1)),
                    alpha=0.3 + 0.7 * min(max(p, 0.0), 1.0),
                    linewidth=1.5,
                    zorder=5,
                )
                if prob is not None:
                    ax.annotate(f"{p:.2f}", traj[-1], fontsize=7, zorder=6)
    if legend and seen_types:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.autoscale_view()
    if radius is not None and "agent" in data.node_types and data["agent"].num_nodes:
        pose = _np(data["agent"].pose)
        sel = sorted(highlight) if highlight else list(range(len(pose)))
        c = pose[sel, :2].mean(0)
        ax.set_xlim(c[0] - radius, c[0] + radius)
        ax.set_ylim(c[1] - radius, c[1] + radius)
    if title:
        ax.set_title(title)
    return ax
