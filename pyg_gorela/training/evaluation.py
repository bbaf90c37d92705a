r"""Evaluation without Lightning: run a forecaster over a loader and accumulate the AV2 metrics, measure how far
its forecasts move under a rigid motion of the map frame, and format the tables."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence

import torch
from torch_geometric.data import HeteroData

from pyg_gorela.metrics import ForecastMetrics
from pyg_gorela.models.forecast import Forecast
from pyg_gorela.testing import se2_invariance_distances

__all__ = [
    "update_metrics",
    "evaluate",
    "invariance_summary",
    "invariance_table",
    "metrics_table",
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
