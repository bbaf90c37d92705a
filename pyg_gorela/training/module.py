r"""The LightningModule that trains any GoRela variant (paper Sec. IV "Training", appendix "Training")."""

from __future__ import annotations

import hashlib
import math
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

import lightning.pytorch as L
import torch
from torch_geometric.data import HeteroData

from pyg_gorela.metrics import ForecastMetrics
from pyg_gorela.models import ConstantVelocity, ConstantVelocityAlongLane, GoRela
from pyg_gorela.models.gorela import VARIANTS
from pyg_gorela.serialization import plain_value
from pyg_gorela.training.evaluation import update_metrics
from pyg_gorela.transforms import RandomSceneScale, sample_predicted_agents

__all__ = [
    "ForecastingModule",
    "build_model",
    "lr_factor",
    "MODEL_NAMES",
    "BASELINE_NAMES",
    "PAPER_LR",
    "PAPER_APPENDIX_LR",
    "PAPER_DECAY_AT",
    "LR_SCHEDULES",
]

#: The kinematic baselines :func:`build_model` knows (nothing to train): constant velocity and constant
#: velocity along the lane.
BASELINE_NAMES: Tuple[str, ...] = ("constant_velocity", "constant_velocity_lane")
#: Names accepted by :func:`build_model`: the GoRela variants and the baselines.
MODEL_NAMES: Tuple[str, ...] = tuple(VARIANTS) + BASELINE_NAMES
#: Learning rate of the paper's main text (Sec. IV "Training"); the default.
PAPER_LR = 5e-4
#: Learning rate written in the paper's appendix ("Implementation details"); see "Options that matter" in
#: docs/getting_started.md.
PAPER_APPENDIX_LR = 1e-5
#: The paper decays the rate at epoch 15 of 17: at this fraction of training.
PAPER_DECAY_AT = 15 / 17
#: Learning-rate schedules by optimisation step (:func:`lr_factor`).
LR_SCHEDULES = ("step", "cosine")


def build_model(
    name: str, num_future_steps: int, future_dt: float = 0.1, history_dt: float = 0.1, **kwargs: Any
) -> torch.nn.Module:
    r"""A forecaster by name: a :meth:`GoRela.variant <pyg_gorela.models.GoRela.variant>` (``kwargs`` are
    :class:`~pyg_gorela.models.GoRelaConfig` fields) or a baseline of :obj:`BASELINE_NAMES`
    (``"constant_velocity"``: :class:`~pyg_gorela.models.ConstantVelocity`; ``"constant_velocity_lane"``:
    :class:`~pyg_gorela.models.ConstantVelocityAlongLane`, ``kwargs`` its options; both need the time
    steps)."""
    if name == "constant_velocity":
        return ConstantVelocity(num_future_steps=num_future_steps, future_dt=future_dt, history_dt=history_dt)
    if name == "constant_velocity_lane":
        return ConstantVelocityAlongLane(num_future_steps, future_dt=future_dt, history_dt=history_dt, **kwargs)
    if name not in VARIANTS:
        raise ValueError(f"'model' must be one of {list(MODEL_NAMES)}, got {name!r}")
    return GoRela.variant(name, num_future_steps=num_future_steps, **kwargs)


def lr_factor(
    schedule: str, total_steps: int, gamma: float = 0.25, decay_at: float = PAPER_DECAY_AT
) -> Callable[[int], float]:
    r"""The learning-rate factor of optimisation step ``step`` (0-based) of a run of ``total_steps``:
    ``"step"``: 1, then ``gamma`` from step ``round(decay_at * total_steps)`` on; ``"cosine"``: from 1 down
    to ``gamma`` along a half cosine, reached at the last step."""
    if schedule == "step":
        boundary = int(round(decay_at * total_steps))
        return lambda step: 1.0 if step < boundary else gamma
    if schedule == "cosine":
        last = max(1, total_steps - 1)
        return lambda step: gamma + (1 - gamma) * 0.5 * (1 + math.cos(math.pi * min(step, last) / last))
    raise ValueError(f"'lr_schedule' must be one of {LR_SCHEDULES}, got {schedule!r}")


def _step_seed(seed: int, step: int, rank: int) -> int:
    digest = hashlib.blake2b(f"{seed}/{step}/{rank}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


class ForecastingModule(L.LightningModule):
    r"""Trains and validates a GoRela variant with Lightning.

    Training: ``model.loss(batch)["total"]`` (focal goal classification + Huber goal offset + Huber
    waypoints with teacher forcing, weights 1.0) on batches that are first scale-augmented by a factor drawn
    uniformly from ``scale_augment`` per scene (paper appendix: 0.8-1.2) and, optionally, restricted to
    ``max_train_agents`` decoded agents per scene (a budget device; the paper decodes all). The random draws
    come from a generator seeded by ``(seed, global_step, rank)``, so a run resumed from a checkpoint
    continues exactly as the uninterrupted run would have. Adam with ``lr`` and a learning-rate schedule
    by optimisation step over the run's total steps (``Trainer.estimated_stepping_batches``), so that
    every budget gets its decay: ``"step"`` multiplies the rate by ``lr_gamma`` at ``lr_decay_at`` of the
    run (the paper: 0.25 at epoch 15 of 17, i.e. at 15/17 of training), ``"cosine"`` anneals it to
    ``lr_gamma`` times ``lr`` along a half cosine. ``lr_step_size`` (epochs) instead gives the paper's
    literal StepLR by epoch.

    Validation: the AV2 metrics (:class:`~pyg_gorela.metrics.ForecastMetrics`) on the predicted agents, in
    the scene frame, accumulated over the whole split and summed over processes before averaging (exact
    under DDP), logged as ``val/<metric>``.

    Args:
        model (str): A name of :obj:`MODEL_NAMES` other than the baselines (which have nothing to
            train; evaluate it with :func:`~pyg_gorela.training.evaluate`). (default: ``"gorela"``)
        num_future_steps (int): :math:`T_f` of the data (60 on AV2, 12 on HighwaySim). (default: ``60``)
        model_kwargs (dict, optional): :class:`~pyg_gorela.models.GoRelaConfig` fields.
        lr (float): Adam learning rate. (default: ``5e-4``, the paper's main text; its appendix says
            ``1e-5``)
        weight_decay (float): Adam weight decay. (default: ``0``)
        lr_schedule (str): ``"step"`` or ``"cosine"`` (by optimisation step, see above).
            (default: ``"step"``)
        lr_decay_at (float): Fraction of the run's steps after which ``"step"`` decays.
            (default: ``15 / 17``, the paper's epoch 15 of 17)
        lr_gamma (float): Decay factor (``"step"``), or final factor (``"cosine"``). (default: ``0.25``)
        lr_step_size (int, optional): A StepLR period in epochs instead of the schedule by step (the paper
            read literally; a run shorter than the period never decays). (default: :obj:`None`)
        scale_augment (tuple of float, optional): ``(low, high)`` of the scale augmentation, :obj:`None`
            to disable. (default: ``(0.8, 1.2)``)
        max_train_agents (int, optional): Decoded (supervised) agents per scene in training; :obj:`None`
            for all. (default: :obj:`None`)
        ks (sequence of int): :math:`K` of the validation metrics. (default: ``(1, 6)``)
        along_cross_track (bool): Also ATE / CTE in validation (highway). (default: :obj:`False`)
        seed (int): Seed of the augmentation draws. (default: ``0``)
    """

    def __init__(
        self,
        model: str = "gorela",
        num_future_steps: int = 60,
        model_kwargs: Optional[Dict[str, Any]] = None,
        lr: float = PAPER_LR,
        weight_decay: float = 0.0,
        lr_step_size: Optional[int] = None,
        lr_gamma: float = 0.25,
        lr_schedule: str = "step",
        lr_decay_at: float = PAPER_DECAY_AT,
        scale_augment: Optional[Sequence[float]] = (0.8, 1.2),
        max_train_agents: Optional[int] = None,
        ks: Sequence[int] = (1, 6),
        along_cross_track: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if model in BASELINE_NAMES:
            raise ValueError(
                f"'model'={model!r} has no parameters to train; evaluate it with pyg_gorela.training.evaluate"
            )
        if not lr > 0:
            raise ValueError(f"'lr' must be > 0, got {lr}")
        if lr_step_size is not None and (isinstance(lr_step_size, bool) or int(lr_step_size) < 1):
            raise ValueError(f"'lr_step_size' must be an integer >= 1 or None, got {lr_step_size}")
        if lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"'lr_schedule' must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
        if not 0 < lr_decay_at <= 1:
            raise ValueError(f"'lr_decay_at' must be in (0, 1], got {lr_decay_at}")
        if not 0 < lr_gamma <= 1:
            raise ValueError(f"'lr_gamma' must be in (0, 1], got {lr_gamma}")
        if scale_augment is not None:
            scale_augment = tuple(float(s) for s in scale_augment)
            if len(scale_augment) != 2:
                raise ValueError(f"'scale_augment' must be (low, high) or None, got {scale_augment}")
        if max_train_agents is not None and (isinstance(max_train_agents, bool) or int(max_train_agents) < 1):
            raise ValueError(f"'max_train_agents' must be an integer >= 1 or None, got {max_train_agents}")
        # saved in every checkpoint, which must open with weights_only=True: plain values only
        model_kwargs = plain_value(dict(model_kwargs or {}), "model_kwargs")
        self.save_hyperparameters(
            {
                "model": model,
                "num_future_steps": int(num_future_steps),
                "model_kwargs": model_kwargs,
                "lr": float(lr),
                "weight_decay": float(weight_decay),
                "lr_step_size": None if lr_step_size is None else int(lr_step_size),
                "lr_gamma": float(lr_gamma),
                "lr_schedule": lr_schedule,
                "lr_decay_at": float(lr_decay_at),
                "scale_augment": scale_augment,
                "max_train_agents": None if max_train_agents is None else int(max_train_agents),
                "ks": tuple(int(k) for k in ks),
                "along_cross_track": bool(along_cross_track),
                "seed": int(seed),
            }
        )
        self.model = build_model(model, int(num_future_steps), **model_kwargs)
        self.augment = (
            RandomSceneScale(*scale_augment, freq_mode=self.model.config.freq_mode)
            if scale_augment is not None
            else None
        )
        self.val_metrics = self._new_metrics()

    def _new_metrics(self) -> ForecastMetrics:
        return ForecastMetrics(ks=self.hparams.ks, along_cross_track=self.hparams.along_cross_track)

    def forward(self, data: HeteroData):
        return self.model(data)

    # training ------------------------------------------------------------------------------------
    def prepare_batch(self, batch: HeteroData) -> HeteroData:
        r"""The training-time batch: scale augmentation and agent sub-sampling, drawn from a generator
        seeded by ``(seed, global_step, global_rank)``."""
        g = torch.Generator().manual_seed(_step_seed(self.hparams.seed, int(self.global_step), int(self.global_rank)))
        if self.augment is not None:
            batch = self.augment.forward(batch, generator=g)
        if self.hparams.max_train_agents is not None:
            batch = sample_predicted_agents(batch, int(self.hparams.max_train_agents), g)
        return batch

    def training_step(self, batch: HeteroData, batch_idx: int) -> torch.Tensor:
        batch = self.prepare_batch(batch)
        losses = self.model.loss(batch)
        n = int(getattr(batch, "num_graphs", 1) or 1)
        self.log("train/loss", losses["total"], prog_bar=True, batch_size=n)
        for key in ("goal_cls", "goal_reg", "traj"):
            self.log(f"train/{key}", losses[key], batch_size=n)
        return losses["total"]

    # validation / test ---------------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        self.val_metrics = self._new_metrics().to(self.device)

    def validation_step(self, batch: HeteroData, batch_idx: int) -> None:
        update_metrics(self.val_metrics, self.model(batch), batch)

    def _log_metrics(self, prefix: str) -> None:
        if self.trainer is not None and self.trainer.sanity_checking:
            return
        # compute() sums the state over all processes (all_reduce) before dividing: exact dataset
        # averages under DDP, identical on every rank (so sync_dist's mean changes nothing).
        try:
            values = self.val_metrics.compute()
        except RuntimeError:  # no agent with a valid final step in the whole split
            return
        for name, value in values.items():
            self.log(
                f"{prefix}/{name}",
                torch.tensor(value, dtype=torch.float64, device=self.device),
                prog_bar=name == "brier_minFDE_6",
                sync_dist=True,
            )

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def on_test_epoch_start(self) -> None:
        self.val_metrics = self._new_metrics().to(self.device)

    def test_step(self, batch: HeteroData, batch_idx: int) -> None:
        update_metrics(self.val_metrics, self.model(batch), batch)

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test")

    # optimiser -----------------------------------------------------------------------------------
    def configure_optimizers(self):
        opt = torch.optim.Adam(self.model.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        hp = self.hparams
        if hp.lr_step_size is not None:
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=hp.lr_step_size, gamma=hp.lr_gamma)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
        total = max(1, int(self.trainer.estimated_stepping_batches)) if self._trainer is not None else 1
        factor = lr_factor(hp.lr_schedule, total, hp.lr_gamma, hp.lr_decay_at)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
