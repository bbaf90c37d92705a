r"""Evaluation without Lightning: run a forecaster over a loader and accumulate the AV2 metrics, keep them per
agent (errors by speed, bootstrap intervals of the difference between two models), measure how far its
forecasts move under a rigid motion of the map frame, and format the tables."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch_geometric.data import HeteroData

from pyg_gorela.metrics import ForecastMetrics, forecast_errors
from pyg_gorela.models.forecast import Forecast
from pyg_gorela.testing import se2_invariance_distances

__all__ = [
    "update_metrics",
    "evaluate",
    "invariance_summary",
    "invariance_table",
    "metrics_table",
    "AgentErrors",
    "agent_errors",
    "bootstrap_difference",
    "difference_table",
    "speed_table",
    "SPEED_BUCKETS",
    "TABLE_COLUMNS",
    "HIGHWAY_TABLE_COLUMNS",
    "INVARIANCE_TRANSFORM",
]

#: Columns of the metrics table (AV2's leaderboard metrics at K = 1 and 6).
TABLE_COLUMNS: List[str] = ["minADE_1", "minFDE_1", "MR_1", "minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6"]
#: On HighwaySim the paper also reports along- and cross-track errors.
HIGHWAY_TABLE_COLUMNS: List[str] = TABLE_COLUMNS + ["minATE_6", "minCTE_6", "brier_minCTE_6"]
#: The rigid motion of the map frame that :func:`invariance_summary` applies by default: 2 rad and a
#: (3, -7) km shift.
INVARIANCE_TRANSFORM = (2.0, (3000.0, -7000.0))


def update_metrics(metrics: ForecastMetrics, forecast: Forecast, batch: HeteroData) -> None:
    r"""Adds the predicted agents of ``forecast`` to ``metrics``. Targets are
    ``batch['agent'].y[forecast.agent_index]`` with ``y_valid``; both the forecast and the targets are in the
    scene frame (the city frame translated by ``data.origin``), so the errors are the city-frame errors."""
    agent = batch["agent"]
    if "y" not in agent or "y_valid" not in agent:
        raise ValueError("the batch has no ground truth (data['agent'].y / y_valid): it cannot be evaluated")
    idx = forecast.agent_index
    target = agent.y[idx]
    if target.size(1) != forecast.num_steps:
        raise ValueError(
            f"the forecast has {forecast.num_steps} future steps but the targets have "
            f"{target.size(1)}: build the model with num_future_steps={target.size(1)}"
        )
    metrics.update(forecast.trajectories, forecast.probabilities, target, agent.y_valid[idx].bool())


@torch.no_grad()
def evaluate(
    model: Callable[[HeteroData], Forecast],
    loader: Iterable[HeteroData],
    ks: Sequence[int] = (1, 6),
    along_cross_track: bool = False,
    transform: Optional[Callable[[HeteroData], HeteroData]] = None,
    device: Optional[torch.device | str] = None,
    dist_sync: bool = False,
) -> Dict[str, float]:
    r"""Dataset-level metrics of ``model`` over ``loader`` (see :class:`~pyg_gorela.metrics.ForecastMetrics`).

    Args:
        model (callable): Maps a scene batch to a :class:`~pyg_gorela.models.Forecast` (a
            :class:`torch.nn.Module` is put in ``eval()`` mode for the call and restored afterwards).
        loader (iterable): Scene batches with ground truth, e.g. a
            :class:`torch_geometric.loader.DataLoader`.
        ks (sequence of int, optional): :math:`K` values. (default: ``(1, 6)``)
        along_cross_track (bool, optional): Also ATE / CTE (highway). (default: :obj:`False`)
        transform (callable, optional): Applied to every batch first (e.g. a rotation of the scene).
        device (torch.device, optional): Where to run. (default: the model's device, else CPU)
        dist_sync (bool, optional): Sum over processes when :mod:`torch.distributed` is initialised.
            (default: :obj:`False`)
    """
    metrics = ForecastMetrics(ks=ks, along_cross_track=along_cross_track, dist_sync=dist_sync)
    with _evaluating(model, device) as device:
        for batch in loader:
            batch = batch.to(device)
            if transform is not None:
                batch = transform(batch)
            update_metrics(metrics, model(batch), batch)
    return metrics.compute()


@contextmanager
def _evaluating(model: Callable[[HeteroData], Forecast], device: Optional[torch.device | str]):
    """A :class:`torch.nn.Module` in ``eval()`` mode for the block (restored afterwards); yields the device to
    run on (default: the model's, else CPU)."""
    was_training = isinstance(model, torch.nn.Module) and model.training
    if isinstance(model, torch.nn.Module):
        model.eval()
        if device is None:
            p = next(model.parameters(), None)
            device = p.device if p is not None else torch.device("cpu")
    try:
        yield torch.device(device or "cpu")
    finally:
        if was_training:
            model.train()


def invariance_summary(
    model: Callable[[HeteroData], Forecast],
    loader: Iterable[HeteroData],
    angle: float = INVARIANCE_TRANSFORM[0],
    translation: Sequence[float] = INVARIANCE_TRANSFORM[1],
    device: Optional[torch.device | str] = None,
) -> Dict[str, float]:
    r"""How far each predicted agent's forecast moves when every scene of ``loader`` is seen after the rigid
    motion ``(angle, translation)`` of the map frame: :func:`~pyg_gorela.testing.se2_invariance_distances`
    (modes compared as a set), summarised as ``se2_agents``, ``se2_median_m``, ``se2_over_1m`` (the share of
    agents whose forecast moves by more than 1 m) and ``se2_max_m``. An exactly invariant model gives float
    rounding; a model in reduced precision or a non-invariant one shows here what its frame costs.
    """
    with _evaluating(model, device) as device:
        parts = [se2_invariance_distances(model, batch.to(device), angle, translation).cpu() for batch in loader]
    dist = torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)
    if dist.numel() == 0:
        raise ValueError("invariance_summary: the loader has no predicted agents")
    return {
        "se2_agents": int(dist.numel()),
        "se2_median_m": float(dist.median()),
        "se2_over_1m": float((dist > 1.0).double().mean()),
        "se2_max_m": float(dist.max()),
    }


def invariance_table(rows: Mapping[str, Mapping[str, float]]) -> str:
    r"""The Markdown table of :func:`invariance_summary` results, one row per model."""
    lines = ["| model | agents | median (m) | over 1 m | max (m) |", "|---|---:|---:|---:|---:|"]
    for name, vals in rows.items():
        lines.append(
            f"| {name} | {vals['se2_agents']} | {vals['se2_median_m']:.2e} | "
            f"{100 * vals['se2_over_1m']:.1f} % | {vals['se2_max_m']:.3g} |"
        )
    return "\n".join(lines)


def _fmt(v: float, key: str) -> str:
    return f"{v:.3f}" if key.startswith("MR") else f"{v:.2f}"


def metrics_table(
    rows: Mapping[str, Mapping[str, float]],
    columns: Optional[Sequence[str]] = None,
    spread: Optional[Mapping[str, Mapping[str, float]]] = None,
) -> str:
    r"""A Markdown table, one row per model: ``rows[name][metric]``; with ``spread``, cells read
    ``mean ± spread``. Columns default to :obj:`TABLE_COLUMNS` (those present)."""
    if not rows:
        raise ValueError("'rows' is empty")
    first = next(iter(rows.values()))
    columns = [c for c in (columns or TABLE_COLUMNS) if c in first]
    lines = ["| model | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for name, vals in rows.items():
        cells = []
        for c in columns:
            cell = _fmt(vals[c], c)
            if spread is not None and name in spread and c in spread[name]:
                cell += f" ± {_fmt(spread[name][c], c)}"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: Edges (m/s) of the current-speed buckets of :func:`speed_table`: 0-5, 5-10, 10-15, 15-20, 20-25, > 25.
SPEED_BUCKETS: Tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 25.0)


@dataclass
class AgentErrors:
    r"""The metrics of every evaluated agent of a split, with what groups them (see :func:`agent_errors`).

    Attributes:
        values (dict): Metric name -> ``[n]`` float64 per-agent values (those of
            :func:`~pyg_gorela.metrics.forecast_errors`); their means are the metrics of :func:`evaluate`.
        speed (numpy.ndarray): ``[n]`` current speed (m/s): the norm of ``data['agent'].velocity`` (the
            recorded velocity at t = 0), else of the last history displacement.
        recording (numpy.ndarray): ``[n]`` str, the recording an agent's scene was cut from: the scene's
            ``source_file`` (CommonRoad), else ``map<map_index>`` (HighwaySim), else its ``scenario_id``.
        window (numpy.ndarray): ``[n]`` str, the scene (``scenario_id``; its position in the loader when
            it has none).
        agent (numpy.ndarray): ``[n]`` int64, the agent's index within its scene's ``data['agent']``.
    """

    values: Dict[str, np.ndarray]
    speed: np.ndarray
    recording: np.ndarray
    window: np.ndarray
    agent: np.ndarray

    def __len__(self) -> int:
        return int(self.speed.shape[0])

    def means(self) -> Dict[str, float]:
        r"""The metrics (averages over the agents) with ``num_agents``, as :func:`evaluate` returns them."""
        if len(self) == 0:
            raise ValueError("AgentErrors.means: no evaluated agent")
        return {**{k: float(v.mean()) for k, v in self.values.items()}, "num_agents": float(len(self))}

    def select(self, mask: np.ndarray) -> "AgentErrors":
        r"""The agents where ``mask`` (``[n]`` bool) is true."""
        return AgentErrors(
            {k: v[mask] for k, v in self.values.items()},
            self.speed[mask],
            self.recording[mask],
            self.window[mask],
            self.agent[mask],
        )

    @staticmethod
    def concat(parts: Sequence["AgentErrors"]) -> "AgentErrors":
        r"""The agents of several :class:`AgentErrors` (e.g. the held-out files of several folds) in order."""
        if not parts:
            raise ValueError("AgentErrors.concat: nothing to concatenate")
        names = list(parts[0].values)
        for p in parts[1:]:
            if list(p.values) != names:
                raise ValueError(f"AgentErrors.concat: other metrics ({list(p.values)} vs {names})")
        return AgentErrors(
            {k: np.concatenate([p.values[k] for p in parts]) for k in names},
            np.concatenate([p.speed for p in parts]),
            np.concatenate([p.recording for p in parts]),
            np.concatenate([p.window for p in parts]),
            np.concatenate([p.agent for p in parts]),
        )

    def to_dict(self) -> Dict[str, list]:
        r"""Plain lists (JSON); :meth:`from_dict` reads them back."""
        return {
            "values": {k: v.tolist() for k, v in self.values.items()},
            "speed": self.speed.tolist(),
            "recording": self.recording.tolist(),
            "window": self.window.tolist(),
            "agent": self.agent.tolist(),
        }

    @staticmethod
    def from_dict(d: Mapping[str, object]) -> "AgentErrors":
        return AgentErrors(
            {k: np.asarray(v, dtype=np.float64) for k, v in d["values"].items()},
            np.asarray(d["speed"], dtype=np.float64),
            np.asarray(d["recording"], dtype=object),
            np.asarray(d["window"], dtype=object),
            np.asarray(d["agent"], dtype=np.int64),
        )


def _per_scene(batch: HeteroData, name: str, num_scenes: int) -> Optional[list]:
    """A scene-level attribute of a scene or a batch as a list of ``num_scenes`` values (``None`` if absent)."""
    if name not in batch:
        return None
    value = batch[name]
    if isinstance(value, torch.Tensor):
        value = value.view(-1).tolist()
    elif not isinstance(value, (list, tuple)):
        value = [value]
    return list(value) if len(value) == num_scenes else None


@torch.no_grad()
def agent_errors(
    model: Callable[[HeteroData], Forecast],
    loader: Iterable[HeteroData],
    ks: Sequence[int] = (1, 6),
    along_cross_track: bool = False,
    device: Optional[torch.device | str] = None,
) -> AgentErrors:
    r"""The metrics of every evaluated agent of ``loader`` (agents whose final target step is valid, as in
    :class:`~pyg_gorela.metrics.ForecastMetrics`), with each agent's current speed, recording and scene;
    :meth:`AgentErrors.means` equals :func:`evaluate`. Two models run over the same loader give the same
    agents in the same order, which :func:`bootstrap_difference` pairs.

    Args:
        model (callable): Maps a scene batch to a :class:`~pyg_gorela.models.Forecast`.
        loader (iterable): Scene batches with ground truth.
        ks (sequence of int, optional): :math:`K` values. (default: ``(1, 6)``)
        along_cross_track (bool, optional): Also ATE / CTE (highway). (default: :obj:`False`)
        device (torch.device, optional): Where to run. (default: the model's device, else CPU)
    """
    values: Dict[str, List[np.ndarray]] = {}
    speed, recording, window, index = [], [], [], []
    seen = 0
    with _evaluating(model, device) as device:
        for batch in loader:
            batch = batch.to(device)
            forecast = model(batch)
            agent = batch["agent"]
            if "y" not in agent or "y_valid" not in agent:
                raise ValueError("the batch has no ground truth (data['agent'].y / y_valid): it cannot be evaluated")
            idx = forecast.agent_index
            target = agent.y[idx]
            if target.size(1) != forecast.num_steps:
                raise ValueError(
                    f"the forecast has {forecast.num_steps} future steps but the targets have {target.size(1)}"
                )
            valid = agent.y_valid[idx].bool()
            vals, evaluated = forecast_errors(
                forecast.trajectories, forecast.probabilities, target, valid, ks, along_cross_track=along_cross_track
            )
            for k, v in vals.items():
                values.setdefault(k, []).append(v.cpu().numpy())
            idx = idx[evaluated]
            if "velocity" not in agent:
                raise ValueError(
                    "the scenes have no data['agent'].velocity (each agent's current speed): build them with "
                    "build_scene_graph"
                )
            v = agent.velocity[idx].norm(dim=-1)
            speed.append(v.double().cpu().numpy())
            scene = (agent.batch[idx] if "batch" in agent else torch.zeros_like(idx)).cpu().numpy()
            num_scenes = int(batch.num_graphs) if hasattr(batch, "num_graphs") else 1
            ids = _per_scene(batch, "scenario_id", num_scenes) or [f"scene{seen + i}" for i in range(num_scenes)]
            files = _per_scene(batch, "source_file", num_scenes)
            maps = _per_scene(batch, "map_index", num_scenes)
            rec = files or ([f"map{int(m)}" for m in maps] if maps is not None else ids)
            window.append(np.asarray([str(ids[s]) for s in scene], dtype=object))
            recording.append(np.asarray([str(rec[s]) for s in scene], dtype=object))
            start = agent.ptr[:-1][agent.batch[idx]] if "ptr" in agent else torch.zeros_like(idx)
            index.append((idx - start).cpu().numpy())
            seen += num_scenes
    if not speed:
        raise ValueError("agent_errors: the loader gave no batch")
    return AgentErrors(
        {k: np.concatenate(v) for k, v in values.items()},
        np.concatenate(speed),
        np.concatenate(recording),
        np.concatenate(window),
        np.concatenate(index).astype(np.int64),
    )


def _check_paired(a: AgentErrors, b: AgentErrors) -> None:
    if len(a) != len(b) or not (
        np.array_equal(a.window, b.window)
        and np.array_equal(a.agent, b.agent)
        and np.array_equal(a.recording, b.recording)
    ):
        raise ValueError(
            "the two models were not evaluated on the same agents (run agent_errors of both over the same loader)"
        )


def bootstrap_difference(
    a: AgentErrors,
    b: AgentErrors,
    metric: str,
    level: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> Tuple[float, float, float]:
    r"""``(difference, low, high)``: the metric of ``a`` minus that of ``b`` on the same agents, with a
    ``level`` percentile interval of a two-level bootstrap that resamples the recordings (with replacement),
    then the windows within each drawn recording (with replacement), and takes every agent of the drawn
    windows, the two models' agents together (paired). Windows cut from one recording share its traffic,
    and a recording's agents appear in several overlapping windows, so resampling agents alone would
    give intervals far too narrow. Seeded: the same errors give the same interval.

    Raises:
        ValueError: the two models were not evaluated on the same agents, or ``metric`` is unknown.
    """
    _check_paired(a, b)
    if metric not in a.values or metric not in b.values:
        raise ValueError(f"unknown metric {metric!r} (have: {', '.join(a.values)})")
    if not 0 < level < 1:
        raise ValueError(f"'level' must lie in (0, 1), got {level}")
    if len(a) == 0:
        raise ValueError("bootstrap_difference: no evaluated agent")
    diff = a.values[metric] - b.values[metric]
    # per window: summed difference and agent count; windows grouped by recording
    windows, w_of_agent = np.unique(a.window, return_inverse=True)
    sums = np.bincount(w_of_agent, weights=diff, minlength=len(windows))
    counts = np.bincount(w_of_agent, minlength=len(windows)).astype(np.float64)
    rec_of_window = np.empty(len(windows), dtype=object)
    rec_of_window[w_of_agent] = a.recording
    recordings = sorted(set(rec_of_window.tolist()))
    members = [np.flatnonzero(rec_of_window == r) for r in recordings]
    rng = np.random.default_rng(seed)
    # [resamples, recordings]: how often each recording is drawn; a recording drawn c times then gets
    # c * (its windows) window draws, uniform over its windows (the same law as c separate rounds)
    drawn = rng.integers(0, len(recordings), (resamples, len(recordings)))
    times = np.stack([np.bincount(row, minlength=len(recordings)) for row in drawn])
    weight = np.zeros((resamples, len(windows)))
    for r, m in enumerate(members):
        weight[:, m] = rng.multinomial(times[:, r] * len(m), np.full(len(m), 1.0 / len(m)))
    stats = (weight @ sums) / (weight @ counts)
    tail = (1 - level) / 2
    low, high = np.quantile(stats, [tail, 1 - tail])
    return float(diff.mean()), float(low), float(high)


def difference_table(
    errors: Mapping[str, AgentErrors],
    pairs: Sequence[Tuple[str, str]],
    columns: Optional[Sequence[str]] = None,
    level: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> str:
    r"""A Markdown table of paired differences, one row per ``(model, reference)`` pair of ``pairs``:
    each cell reads ``difference (low to high)`` (:func:`bootstrap_difference`; negative: ``model`` has
    the smaller error)."""
    if not pairs:
        raise ValueError("'pairs' is empty")
    first = errors[pairs[0][0]]
    columns = [c for c in (columns or TABLE_COLUMNS) if c in first.values]
    pct = f"{100 * level:g} %"
    lines = [
        f"| difference ({pct} interval) | " + " | ".join(columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for model, ref in pairs:
        cells = []
        for c in columns:
            d, lo, hi = bootstrap_difference(errors[model], errors[ref], c, level, resamples, seed)
            cells.append(
                f"{d:+.2f} ({lo:+.2f} to {hi:+.2f})" if not c.startswith("MR") else f"{d:+.3f} ({lo:+.3f} to {hi:+.3f})"
            )
        lines.append(f"| {model} - {ref} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def speed_table(
    errors: Mapping[str, AgentErrors],
    metrics: Sequence[str] = ("minADE_1", "minFDE_1"),
    edges: Sequence[float] = SPEED_BUCKETS,
) -> str:
    r"""A Markdown table of ``metrics`` (default: the K = 1 errors) by current speed: one row per bucket of
    ``edges`` (m/s; 0-5, 5-10, ..., > 25 by default) with its number of agents, one column per model and
    metric, and a last row of all agents; a bucket without agents shows ``-``. All models must have been
    evaluated on the same agents."""
    if not errors:
        raise ValueError("'errors' is empty")
    edges = [float(e) for e in edges]
    if any(b <= a for a, b in zip(edges, edges[1:])) or not edges or edges[0] <= 0:
        raise ValueError(f"'edges' must be increasing speeds > 0, got {edges}")
    items = list(errors.items())
    for _, e in items[1:]:
        _check_paired(items[0][1], e)
    speed = items[0][1].speed
    bucket = np.searchsorted(np.asarray(edges), speed, side="right")
    labels = [f"{lo:g}-{hi:g}" for lo, hi in zip([0.0] + edges[:-1], edges)] + [f"> {edges[-1]:g}"]
    head = [f"{name} {m}" for name, _ in items for m in metrics]
    lines = ["| speed (m/s) | agents | " + " | ".join(head) + " |", "|---|---:" + "|---:" * len(head) + "|"]
    rows = [(label, bucket == i) for i, label in enumerate(labels)] + [("all", np.ones_like(bucket, dtype=bool))]
    for label, mask in rows:
        n = int(mask.sum())
        cells = [f"{e.values[m][mask].mean():.2f}" if n else "-" for _, e in items for m in metrics]
        lines.append(f"| {label} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
