r"""Training and evaluation with PyTorch Lightning (the ``train`` extra: ``pip install pyg-gorela[train]``).

- :class:`ForecastingModule`: a LightningModule around any GoRela variant (Adam + StepLR, scale augmentation,
  AV2 metrics reduced exactly over processes).
- :class:`ForecastingDataModule`: HighwaySim (generated on first use) or Argoverse 2, DDP-sharded.
- :func:`evaluate`, :func:`metrics_table`: evaluation without Lightning; :func:`invariance_summary`: how far
  forecasts move under a rigid motion of the map frame.
- :func:`train`, :class:`TrainConfig`: the main job (``gorela train``).
- :func:`load_checkpoint`: a checkpoint's :class:`ForecastingModule` (opened with ``weights_only=True``;
  :meth:`GoRela.from_checkpoint <pyg_gorela.models.GoRela.from_checkpoint>` gives the model without Lightning).
"""

from pyg_gorela.training.evaluation import (
    HIGHWAY_TABLE_COLUMNS,
    INVARIANCE_TRANSFORM,
    TABLE_COLUMNS,
    evaluate,
    invariance_summary,
    invariance_table,
    metrics_table,
    update_metrics,
)

try:
    import lightning  # noqa: F401
except ImportError as e:  # pragma: no cover - exercised only without the extra
    _missing = e

    def __getattr__(name):
        raise ImportError(
            f"pyg_gorela.training.{name} needs PyTorch Lightning: pip install "
            f"'pyg-gorela[train]' (or pip install lightning)"
        ) from _missing
else:
    from pyg_gorela.training.datamodule import ForecastingDataModule
    from pyg_gorela.training.evaluate_checkpoint import (
        CheckpointError,
        UnsafeCheckpointError,
        datamodule_from_checkpoint,
        load_checkpoint,
        read_checkpoint,
    )
    from pyg_gorela.training.module import MODEL_NAMES, ForecastingModule, build_model
    from pyg_gorela.training.run import FULL, SMALL, SMOKE, TrainConfig, TrainResult, make_trainer, train

__all__ = [
    "ForecastingModule",
    "ForecastingDataModule",
    "build_model",
    "MODEL_NAMES",
    "evaluate",
    "update_metrics",
    "metrics_table",
    "invariance_summary",
    "invariance_table",
    "INVARIANCE_TRANSFORM",
    "TABLE_COLUMNS",
    "HIGHWAY_TABLE_COLUMNS",
    "TrainConfig",
    "TrainResult",
    "SMALL",
    "FULL",
    "SMOKE",
    "train",
    "make_trainer",
    "load_checkpoint",
    "read_checkpoint",
    "datamodule_from_checkpoint",
    "CheckpointError",
    "UnsafeCheckpointError",
]
