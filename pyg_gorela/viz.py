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


#: Longest side / shortest side of the frame :func:`plot_scene` draws: a long
#: road gets a strip, not a square and not a sliver.
MAX_FRAME_ASPECT = 3.0
#: Width of the longer side of a new figure, inches.
FIGURE_INCHES = 9.0
_LABEL_FONT = 7  # points


def _extent(points: Sequence[np.ndarray]) -> np.ndarray:
    """``[[xmin, ymin], [xmax, ymax]]`` of the finite rows of ``[N, 2]`` arrays."""
    xy = np.concatenate([p.reshape(-1, 2) for p in points if p is not None and p.size])
    xy = xy[np.isfinite(xy).all(-1)]
    return np.stack([xy.min(0), xy.max(0)])


def _frame(box: np.ndarray) -> np.ndarray:
    """``box`` with a margin, widened along its short side to an aspect of at most :obj:`MAX_FRAME_ASPECT`."""
    lo, hi = box
    size = np.maximum(hi - lo, 1e-6)
    pad = 0.04 * size.max() + 2.0  # metres
    lo, hi, size = lo - pad, hi + pad, size + 2 * pad
    short = int(size[0] > size[1])  # index of the shorter side
    need = size[1 - short] / MAX_FRAME_ASPECT
    if size[short] < need:
        grow = 0.5 * (need - size[short])
        lo[short] -= grow
        hi[short] += grow
    return np.stack([lo, hi])


def frame_figsize(frame: np.ndarray) -> tuple:
    """``(width, height)`` inches of a figure for ``frame`` (``[[xmin, ymin], [xmax, ymax]]``): the longer side
    :obj:`FIGURE_INCHES`, the other in proportion."""
    dx, dy = frame[1] - frame[0]
    if dx >= dy:
        return (FIGURE_INCHES, max(FIGURE_INCHES * dy / dx, 2.0))
    return (max(FIGURE_INCHES * dx / dy, 2.0), FIGURE_INCHES)


def _label_boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool((a[0] < b[2]) and (b[0] < a[2]) and (a[1] < b[3]) and (b[1] < a[3]))


def _place_labels(ax: Any, labels: list) -> list:
    """Draws the ``(probability, text, xy)`` labels, most probable first, leaving out each one whose box
    would overlap a label already drawn or leave the axes. Returns the texts drawn."""
    # the final data-to-pixel transform: after the layout and the "equal" aspect have set the axes box
    ax.figure.draw_without_rendering()
    ax.apply_aspect()
    px = ax.figure.dpi / 72.0
    offset = np.array([3.0, 3.0]) * px
    bounds = ax.get_window_extent().extents
    kept, drawn = [], []
    for _, text, xy in sorted(labels, key=lambda item: -item[0]):
        x0, y0 = ax.transData.transform(xy) + offset
        # DejaVu Sans digits are 0.64 em wide, the line 1.2 em high: a slightly generous box
        box = np.array([x0, y0, x0 + 0.68 * len(text) * _LABEL_FONT * px, y0 + 1.25 * _LABEL_FONT * px])
        inside = box[0] >= bounds[0] and box[1] >= bounds[1] and box[2] <= bounds[2] and box[3] <= bounds[3]
        if not inside or any(_label_boxes_overlap(box, other) for other in kept):
            continue
        kept.append(box)
        drawn.append(ax.annotate(text, xy, xytext=(3, 3), textcoords="offset points", fontsize=_LABEL_FONT, zorder=6))
    return drawn


def _forecast_rows(forecast: Any, num_agents: int) -> tuple:
    """``(trajectories, probabilities, agents)`` numpy/list of a one-scene :class:`Forecast`."""
    batch = forecast.batch
    if batch is not None and batch.numel() and int(batch.max()) > 0:
        raise ValueError(
            "'forecast' holds agents of several scenes (its 'batch' is set): pass one scene's, "
            "forecast.split(batch)[i] with batch.get_example(i)"
        )
    who = [int(i) for i in forecast.agent_index.tolist()]
    if who and max(who) >= num_agents:
        raise ValueError(
            f"'forecast' names agent {max(who)} but the scene has {num_agents} agents: pass the scene's own "
            f"forecast (forecast.split(batch)[i] for scene i of a batch)"
        )
    return _np(forecast.trajectories), _np(forecast.probabilities), who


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
    *,
    forecast: Optional[Any] = None,
    agents: Optional[Sequence[int]] = None,
    figsize: Optional[Sequence[float]] = None,
    probability_labels: str = "auto",
) -> Any:
    r"""Draw one scene graph (the schema of :func:`pyg_gorela.data.build_scene_graph`).

    Lanes are drawn from the ``successor_1`` edges of the lane nodes (their centerlines), agents as boxes at
    t = 0 coloured by type with their observed history, the ground truth future dashed, and forecasts with
    their probability (opacity and label).

    The frame is the scene's extent (lanes, agents, futures and forecasts; with ``radius``, what of them lies
    within ``radius`` of the highlighted agents, and the whole forecasts of the selected ``agents``) with a
    margin, widened along its short side only as far as an aspect of :obj:`MAX_FRAME_ASPECT` (3:1): a straight
    road is drawn as a strip. A new figure gets the frame's proportions (:func:`frame_figsize`).

    Probability labels are drawn where they can be read: ``"auto"`` labels every mode of each forecast agent
    when at most two are drawn (a selection), else only each agent's most probable mode; of labels that
    would overlap, the more probable one is drawn (and none leaves the axes).

    Args:
        data (HeteroData): One scene (for a batch, pass ``batch.get_example(i)``).
        ax (matplotlib.axes.Axes, optional): Where to draw. (default: a new figure)
        forecasts (Tensor, optional): ``[A, K, T, 2]`` trajectories in the scene frame, for all agents or for
            the agents ``forecast_agents`` (then ``[len(forecast_agents), K, T, 2]``); or pass ``forecast``.
            (default: :obj:`None`)
        probabilities (Tensor, optional): ``[A, K]`` (or ``[len(forecast_agents), K]``) mode probabilities.
            (default: :obj:`None`)
        forecast_agents (list[int], optional): Agent indices the forecasts belong to. (default: all agents)
        show_future (bool): Draw the ground-truth futures ``agent.y`` where valid. (default: :obj:`True`)
        show_lane_nodes (bool): Mark the lane node centroids. (default: :obj:`False`)
        highlight (list[int], optional): Agents drawn in orange. (default: ``agents``)
        title (str, optional): Axes title. (default: :obj:`None`)
        legend (bool): Draw a legend of the agent types. (default: :obj:`True`)
        radius (float, optional): Show only what lies within ``radius`` metres (a square) of the highlighted
            agents' mean position (all agents' when none is highlighted), and the selected ``agents``' whole
            forecasts; the whole scene when :obj:`None`. (default: :obj:`None`)
        forecast (Forecast, optional): The scene's :class:`~pyg_gorela.models.Forecast`, with agent indices
            within the scene: ``model(scene)``, or ``model(batch).split(batch)[i]`` for scene ``i`` of a batch.
            (default: :obj:`None`)
        agents (list[int], optional): Draw the forecasts of these agents only (indices within the scene);
            they are highlighted unless ``highlight`` is given. (default: every forecast agent)
        figsize (tuple, optional): ``(width, height)`` inches of the new figure (only without ``ax``).
            (default: the frame's proportions, :func:`frame_figsize`)
        probability_labels (str): ``"auto"``, ``"all"`` (every mode), ``"best"`` (each agent's most probable
            mode) or ``"none"``; overlapping labels are always left out. (default: :obj:`"auto"`)

    Returns:
        The matplotlib Axes.
    """
    plt, Polygon = _require_matplotlib()
    if not hasattr(data, "node_types") or "lane" not in data.node_types:
        raise TypeError("'data' must be a scene HeteroData with 'lane' nodes (see build_scene_graph)")
    if getattr(data, "num_graphs", 1) > 1 and hasattr(data, "batch_size"):
        raise ValueError(f"'data' is a batch of {data.num_graphs} scenes; pass one: batch.get_example(i)")
    if probability_labels not in ("auto", "all", "best", "none"):
        raise ValueError(f"probability_labels must be 'auto', 'all', 'best' or 'none', got {probability_labels!r}")
    if ax is not None and figsize is not None:
        raise ValueError("'figsize' sizes a new figure: pass it without 'ax' (or size ax's figure yourself)")
    has_agents = "agent" in data.node_types and data["agent"].num_nodes > 0
    num_agents = data["agent"].num_nodes if has_agents else 0

    # the forecasts to draw: fc [N, K, T, 2], prob [N, K] or None, who[n] the agent of row n
    fc, prob, who = None, None, []
    if forecast is not None:
        if forecasts is not None or probabilities is not None or forecast_agents is not None:
            raise ValueError("pass either 'forecast' or 'forecasts' / 'probabilities' / 'forecast_agents'")
        fc, prob, who = _forecast_rows(forecast, num_agents)
    elif forecasts is not None:
        fc = _np(forecasts)
        if fc.ndim != 4 or fc.shape[-1] != 2:
            raise ValueError(f"'forecasts' must have shape [A, K, T, 2], got {list(fc.shape)}")
        who = list(range(len(fc))) if forecast_agents is None else [int(i) for i in forecast_agents]
        if len(who) != len(fc):
            raise ValueError(f"'forecasts' has {len(fc)} agents but 'forecast_agents' names {len(who)}")
        prob = _np(probabilities)
        if prob is not None and prob.shape != fc.shape[:2]:
            raise ValueError(f"'probabilities' must have shape {list(fc.shape[:2])}, got {list(prob.shape)}")
    rows = list(range(len(who)))
    if agents is not None:
        agents = [int(a) for a in agents]
        missing = [a for a in agents if a not in who]
        if missing:
            raise ValueError(f"'agents' names {missing}, which have no forecast; forecast agents: {who}")
        rows = [r for r in rows if who[r] in agents]
        if highlight is None:
            highlight = agents

    lane_pose = _np(data["lane"].pose)
    pose = _np(data["agent"].pose) if has_agents else np.zeros((0, 3))
    highlight = set(int(i) for i in (highlight or []))
    content = [lane_pose[:, :2], pose[:, :2]]
    if fc is not None:
        content += [fc[rows]]
    if show_future and has_agents and "y" in data["agent"]:
        y = _np(data["agent"].y)
        valid = _np(data["agent"].y_valid) if "y_valid" in data["agent"] else np.ones(y.shape[:2], bool)
        content += [y[valid]]
    if radius is not None and has_agents:
        sel = sorted(highlight) if highlight else list(range(len(pose)))
        c = pose[sel, :2].mean(0)
        window = np.stack([c - radius, c + radius])
        # what lies in the window, and the selected agents' whole forecasts
        near = [xy[((xy >= window[0]) & (xy <= window[1])).all(-1)] for xy in (p.reshape(-1, 2) for p in content)]
        near += [fc[rows].reshape(-1, 2)] if fc is not None and agents is not None else []
        near += [pose[sel, :2]]
        box = _extent(near)
    else:
        box = _extent(content)
    frame = _frame(box)
    if ax is None:
        _, ax = plt.subplots(
            figsize=tuple(figsize) if figsize is not None else frame_figsize(frame), layout="constrained"
        )

    et = ("lane", "successor_1", "lane")
    if et in data.edge_types and data[et].edge_index.numel():
        ei = _np(data[et].edge_index)
        segs = np.stack([lane_pose[ei[0], :2], lane_pose[ei[1], :2]], 1)
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors="0.75", linewidths=1.0, zorder=1))
    if show_lane_nodes or et not in data.edge_types:
        ax.scatter(lane_pose[:, 0], lane_pose[:, 1], s=3, c="0.6", zorder=1)
    seen_types = set()
    if has_agents:
        agent = data["agent"]
        size = _np(agent.size) if "size" in agent else np.tile([4.5, 2.0], (len(pose), 1))
        types = _np(agent.type) if "type" in agent else np.zeros(len(pose), np.int64)
        hist = _np(agent.history_pose) if "history_pose" in agent else None
        obs = _np(agent.history_observed) if "history_observed" in agent else None
        for a in range(len(pose)):
            name = OBJECT_TYPES[int(types[a])] if 0 <= int(types[a]) < len(OBJECT_TYPES) else "unknown"
            if a in highlight:
                color, key = "tab:orange", "selected"
            else:
                color, key = _TYPE_COLORS.get(name, "tab:gray"), name
            label = None if key in seen_types else key
            seen_types.add(key)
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
                yv = _np(agent.y)[a]
                valid = _np(agent.y_valid)[a] if "y_valid" in agent else np.ones(len(yv), bool)
                if valid.any():
                    f = np.concatenate([pose[a][None, :2], yv[valid]])
                    ax.plot(f[:, 0], f[:, 1], "--", color="0.35", linewidth=1.0, zorder=2)

    labels = []
    if fc is not None:
        cmap = plt.get_cmap("autumn")
        num_modes = fc.shape[1]
        mode = "all" if probability_labels == "auto" and len(rows) <= 2 else probability_labels
        for row in rows:
            start = pose[who[row], :2]
            best = int(np.argmax(prob[row])) if prob is not None else -1
            for k in range(num_modes):
                p = 1.0 / num_modes if prob is None else float(prob[row, k])
                traj = np.concatenate([start[None], fc[row, k]])
                ax.plot(
                    traj[:, 0],
                    traj[:, 1],
                    "-",
                    color=cmap(k / max(num_modes - 1, 1)),
                    alpha=0.3 + 0.7 * min(max(p, 0.0), 1.0),
                    linewidth=1.5,
                    zorder=5,
                )
                if prob is not None and (mode == "all" or (mode in ("best", "auto") and k == best)):
                    labels.append((p, f"{p:.2f}", traj[-1]))
    if legend and seen_types:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlim(frame[0, 0], frame[1, 0])
    ax.set_ylim(frame[0, 1], frame[1, 1])
    if title:
        ax.set_title(title)
    if labels:
        _place_labels(ax, labels)
    return ax
