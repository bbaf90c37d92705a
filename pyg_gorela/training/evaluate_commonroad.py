r"""Evaluate a training checkpoint on CommonRoad scenes under the checkpoint's own protocol (sim to real)."""

from __future__ import annotations

import os
from typing import Any, Dict, Optional, Tuple, Union

from pyg_gorela.datasets.protocol import ForecastProtocol, protocol_from_datamodule_config
from pyg_gorela.models.checkpoint import checkpoint_source, read_checkpoint

__all__ = ["scene_settings_from_checkpoint", "evaluate_commonroad"]


def scene_settings_from_checkpoint(
    checkpoint: Union[str, "os.PathLike[str]", Dict[str, Any]],
) -> Tuple[ForecastProtocol, float, Dict[str, Any]]:
    r"""``(protocol, lane spacing, scene_kwargs)`` a checkpoint's training scenes were built with, from its
    saved datamodule hyper-parameters (HighwaySim: its ``lane_spacing`` (10 m) and ``scene_kwargs``; AV2:
    3 m). ``checkpoint``: a path (read with
    :func:`~pyg_gorela.models.checkpoint.read_checkpoint`, ``weights_only=True``) or the
    dictionary it returned."""
    ckpt, name = checkpoint_source(checkpoint)
    hp = ckpt.get("datamodule_hyper_parameters")
    if hp is None:
        raise ValueError(f"{name} has no 'datamodule_hyper_parameters': not a checkpoint of gorela train")
    if hp.get("dataset", "highway") == "av2":
        return protocol_from_datamodule_config(hp), 3.0, {}
    kw = dict(hp.get("highway_kwargs") or {})
    return protocol_from_datamodule_config(hp), float(kw.get("lane_spacing", 10.0)), dict(kw.get("scene_kwargs") or {})


def evaluate_commonroad(
    path: str,
    root: str,
    split: str = "test",
    protocol: Optional[ForecastProtocol] = None,
    batch_size: int = 8,
    baseline: bool = True,
    processed_root: Optional[str] = None,
    num_workers: Optional[int] = None,
    log: bool = False,
) -> Tuple[Dict[str, Dict[str, float]], str, Dict[str, str]]:
    r"""Metrics of a checkpoint (and of constant velocity) on the CommonRoad files ``root/<split>/*.xml``.

    The files are cut into windows of the checkpoint's protocol (:func:`scene_settings_from_checkpoint`; or
    ``protocol``, whose future must have the checkpoint's number of steps), with the checkpoint's lane
    spacing and scene settings. The table has the columns of the highway table (minADE / minFDE / MR /
    brier at K = 1 and 6, ATE / CTE); files that give no scene (too short for the protocol, unreadable)
    are listed under it with their reason.

    Returns:
        ``(rows, table, skipped)``: ``rows[model_name] = metrics``, the Markdown table, ``{file: reason}``.

    Raises:
        ValueError: the protocol's future does not match the checkpoint, or no file gives a scene.
        FileNotFoundError: ``root/<split>`` is missing or holds no ``.xml`` file.
    """
    from torch_geometric.loader import DataLoader

    from pyg_gorela.datasets.commonroad import CommonRoad
    from pyg_gorela.training.evaluate_checkpoint import load_checkpoint
    from pyg_gorela.training.evaluation import HIGHWAY_TABLE_COLUMNS, evaluate, metrics_table
    from pyg_gorela.training.module import build_model

    ckpt = read_checkpoint(path)
    own, spacing, scene_kwargs = scene_settings_from_checkpoint(ckpt)
    protocol = protocol or own
    module = load_checkpoint(ckpt)
    if protocol.num_future != module.hparams.num_future_steps:
        raise ValueError(
            f"the checkpoint predicts {module.hparams.num_future_steps} future steps but the "
            f"protocol has {protocol.num_future}"
        )
    ds = CommonRoad(
        root,
        split=split,
        protocol=protocol,
        spacing=spacing,
        scene_kwargs=scene_kwargs,
        processed_root=processed_root,
        num_workers=num_workers,
        log=log,
    )
    skipped = ds.skipped
    if len(ds) == 0:
        reasons = "; ".join(f"{k}: {v}" for k, v in sorted(skipped.items()))
        raise ValueError(f"no CommonRoad scene under '{ds.raw_dir}' for this protocol ({reasons})")
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False)
    rows = {module.hparams.model: evaluate(module.model, loader, along_cross_track=True)}
    if baseline:
        cv = build_model("constant_velocity", protocol.num_future, protocol.future_dt, protocol.history_dt)
        rows["constant_velocity"] = evaluate(cv, loader, along_cross_track=True)
    table = metrics_table(rows, HIGHWAY_TABLE_COLUMNS)
    num_files = len(ds.raw_file_names)
    table += (
        f"\n\n{len(ds)} scenes from {num_files - len(skipped)} of {num_files} files "
        f"({protocol.num_history} history steps at {protocol.history_dt:g} s, {protocol.num_future} future "
        f"steps at {protocol.future_dt:g} s, windows {protocol.stride:g} s apart)"
    )
    if skipped:
        table += f"\n\nSkipped {len(skipped)} of {num_files} files:\n" + "\n".join(
            f"- {name}: {reason}" for name, reason in sorted(skipped.items())
        )
    return rows, table, skipped
