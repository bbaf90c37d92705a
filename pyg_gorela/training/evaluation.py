r"""Evaluation without Lightning: run a forecaster over a loader and accumulate the AV2 metrics, and format
metric tables."""
from __future__ import annotations

from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence

import torch
from torch_geometric.data import HeteroData

from pyg_gorela.metrics import ForecastMetrics
from pyg_gorela.models.forecast import Forecast

__all__ = ["update_metrics", "evaluate", "metrics_table", "TABLE_COLUMNS", "HIGHWAY_TABLE_COLUMNS"]

#: Columns of the metrics table (AV2's leaderboard metrics at K = 1 and 6).
TABLE_COLUMNS: List[str] = ["minADE_1", "minFDE_1", "MR_1", "minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6"]
#: On HighwaySim the paper also reports along- and cross-track errors.
HIGHWAY_TABLE_COLUMNS: List[str] = TABLE_COLUMNS + ["minATE_6", "minCTE_6", "brier_minCTE_6"]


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
        raise ValueError(f"the forecast has {forecast.num_steps} future steps but the targets have "
                         f"{target.size(1)}: build the model with num_future_steps={target.size(1)}")
    metrics.update(forecast.trajectories, forecast.probabilities, target, agent.y_valid[idx].bool())


@torch.no_grad()
def evaluate(model: Callable[[HeteroData], Forecast], loader: Iterable[HeteroData], ks: Sequence[int] = (1, 6),
             along_cross_track: bool = False, transform: Optional[Callable[[HeteroData], HeteroData]] = None,
             device: Optional[torch.device | str] = None, dist_sync: bool = False) -> Dict[str, float]:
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
    was_training = isinstance(model, torch.nn.Module) and model.training
    if isinstance(model, torch.nn.Module):
        model.eval()
        if device is None:
            p = next(model.parameters(), None)
            device = p.device if p is not None else torch.device("cpu")
    device = torch.device(device or "cpu")
    metrics = ForecastMetrics(ks=ks, along_cross_track=along_cross_track, dist_sync=dist_sync)
    try:
        for batch in loader:
            batch = batch.to(device)
            if transform is not None:
                batch = transform(batch)
            update_metrics(metrics, model(batch), batch)
    finally:
        if was_training:
            model.train()
    return metrics.compute()


def _fmt(v: float, key: str) -> str:
    return f"{v:.3f}" if key.startswith("MR") else f"{v:.2f}"


def metrics_table(rows: Mapping[str, Mapping[str, float]], columns: Optional[Sequence[str]] = None,
                  spread: Optional[Mapping[str, Mapping[str, float]]] = None) -> str:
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

