r"""The LightningDataModule over HighwaySim (generated on first use), a processed Argoverse 2 folder or folders of
CommonRoad recordings."""

from __future__ import annotations

import os.path as osp
import itertools
import math
from typing import Any, Callable, Dict, Iterator, Optional

import lightning.pytorch as L
from torch.utils.data import Dataset, DistributedSampler, Sampler, Subset
from torch_geometric.loader import DataLoader

from pyg_gorela.data.batching import SceneLoader
from pyg_gorela.serialization import plain_value

__all__ = [
    "ForecastingDataModule",
    "EmptySplitError",
    "DATASETS",
    "DEFAULT_HIGHWAY_ROOT",
    "COMMONROAD_DEFAULTS",
    "CommonRoadFolderError",
    "commonroad_dataset",
]

DATASETS = ("highway", "av2", "commonroad")
#: Where HighwaySim is generated when no ``root`` is given (relative to the working directory).
DEFAULT_HIGHWAY_ROOT = osp.join("data", "highway_sim")
# HighwaySim's recording protocol (its defaults: 0.5 s of history at 10 Hz, 6 s of future at 2 Hz).
_HIGHWAY_PROTOCOL = {"history_dt": 0.1, "future_seconds": 6.0, "future_dt": 0.5}
#: ``dataset="commonroad"`` defaults: HighwaySim's windows (0.5 s of history at 10 Hz, 6 s of future at 2 Hz, every
#: agent present at t = 0 scored), one every second, on a lane graph of 10 m nodes (HighwaySim's), so that a model
#: trained on recordings and one trained on HighwaySim read the same scenes.
COMMONROAD_DEFAULTS: Dict[str, Any] = {
    "protocol": dict(num_history=5, num_future=12, history_dt=0.1, future_dt=0.5, stride=1.0, scored="present"),
    "spacing": 10.0,
    "scene_kwargs": {},
}


class CommonRoadFolderError(ValueError):
    r"""No CommonRoad file of a folder gives a window of the protocol (each file's reason in the message)."""


def commonroad_dataset(root: str, split: str, protocol, spacing: float, scene_kwargs=None, **kwargs: Any) -> Dataset:
    r"""The :class:`~pyg_gorela.datasets.CommonRoad` windows of ``root/<split>/*.xml`` (``kwargs``: its other
    arguments).

    Raises:
        CommonRoadFolderError: no file gives a scene (too short for the protocol, unreadable: the reasons).
        FileNotFoundError: ``root/<split>`` is missing or holds no ``.xml`` file.
    """
    from pyg_gorela.datasets import CommonRoad

    ds = CommonRoad(root, split=split, protocol=protocol, spacing=spacing, scene_kwargs=scene_kwargs, **kwargs)
    if len(ds) == 0:
        reasons = "; ".join(f"{k}: {v}" for k, v in sorted(ds.skipped.items()))
        raise CommonRoadFolderError(f"no CommonRoad scene under '{ds.raw_dir}' for this protocol ({reasons})")
    return ds


def _highway_kwargs(saved: Dict[str, Any]) -> Dict[str, Any]:
    r"""HighwaySim's arguments from their saved (plain) form: the map and traffic configs as data classes."""
    from pyg_gorela.sim import HighwayMapConfig, TrafficConfig

    kwargs = dict(saved)
    for key, config in (("map_config", HighwayMapConfig), ("traffic_config", TrafficConfig)):
        if isinstance(kwargs.get(key), dict):
            kwargs[key] = config(**kwargs[key])
    return kwargs


class EmptySplitError(ValueError):
    r"""A split the run needs has no scene (every scenario of it was skipped, or it is empty)."""


class _SkipDoneBatches(Sampler):
    r"""The training sampler of a run resumed in the middle of an epoch (a checkpoint saved on a signal):
    the batches that epoch has done are skipped, so the run continues with the scenes it would have seen.

    The batches done are the optimiser steps past the epoch's start (one step a batch), so at the start of
    every epoch of an uninterrupted run nothing is skipped."""

    def __init__(self, sampler: DistributedSampler, batch_size: int, steps_done: Callable[[], int]) -> None:
        self.sampler = sampler
        self.batch_size = batch_size
        self.steps_done = steps_done
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.sampler.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.sampler)

    def __iter__(self) -> Iterator[int]:
        per_epoch = math.ceil(len(self.sampler) / self.batch_size)
        done = min(max(0, self.steps_done() - self.epoch * per_epoch), per_epoch)
        return itertools.islice(iter(self.sampler), done * self.batch_size, None)


class ForecastingDataModule(L.LightningDataModule):
    r"""Train / val / test scene graphs for :class:`~pyg_gorela.training.ForecastingModule`.

    ``dataset="highway"`` generates :class:`~pyg_gorela.datasets.HighwaySim` splits of ``num_train`` /
    ``num_val`` / ``num_test`` scenes under ``root`` on first use (in :meth:`prepare_data`, once per
    machine; later runs load them). ``dataset="av2"`` reads :class:`~pyg_gorela.datasets.Argoverse2` from
    ``root/<split>/<scenario_id>/`` (processed files under ``processed_root/<split>``, default
    ``root/processed/<split>``); ``num_*`` then cap the split sizes (``None``: all).
    ``dataset="commonroad"`` cuts the CommonRoad XML files of ``root/<split>/`` into the windows of
    ``commonroad_kwargs["protocol"]`` (:class:`~pyg_gorela.datasets.CommonRoad`, processed under
    ``processed_root``, default ``root/processed``; ``num_*`` cap the windows, ``None``: all).

    Under DDP every process gets a disjoint shard: training uses a
    :class:`~torch.utils.data.DistributedSampler` (shuffled per epoch from ``seed``, the same in a single
    process, so runs are reproducible and resumable), evaluation an unrepeated sampler, so every scene is
    evaluated exactly once and the metrics equal the single-process ones.

    Args:
        dataset (str): ``"highway"``, ``"av2"`` or ``"commonroad"``. (default: ``"highway"``)
        root (str, optional): Data folder. (default: :obj:`DEFAULT_HIGHWAY_ROOT` for highway; required for
            av2 and commonroad)
        batch_size (int): Scenes per batch and process (the paper: 64 in total over 16 GPUs, i.e. 4 per
            GPU). (default: ``8``)
        eval_batch_size (int, optional): Scenes per evaluation batch. (default: ``batch_size``)
        num_train (int, optional): Training scenes. (default: ``512``)
        num_val (int, optional): Validation scenes. (default: ``64``)
        num_test (int, optional): Test scenes. (default: ``0``)
        train_fraction (float): Use only the first ``train_fraction`` of the training split (sample
            efficiency experiments). (default: ``1.0``)
        num_workers (int): DataLoader workers (commonroad: also the processes that read the files).
            (default: ``0``)
        seed (int): Seed of HighwaySim and of the training shuffle. (default: ``0``)
        val_seed (int, optional): Seed of HighwaySim's validation and test splits, so that runs of
            several seeds are scored on the same scenes (the splits never share a map whatever the seeds).
            (default: :obj:`None`: ``seed``)
        train_split (str): AV2 training split folder. (default: ``"train"``)
        val_split (str): AV2 validation split folder. (default: ``"val"``)
        test_split (str): AV2 test split folder. (default: ``"test"``)
        processed_root (str, optional): AV2 processed files go to ``processed_root/<split>``.
        highway_kwargs (dict, optional): More :class:`~pyg_gorela.datasets.HighwaySim` arguments: plain values
            and its ``map_config`` / ``traffic_config`` (saved in checkpoints as dicts of their fields; a
            function or another object is refused with a :class:`ValueError`, since a checkpoint that held
            it could not be opened safely).
        commonroad_kwargs (dict, optional): ``dataset="commonroad"``: ``protocol`` (the
            :class:`~pyg_gorela.datasets.ForecastProtocol` fields as a dict), ``spacing`` (lane node
            spacing, m) and ``scene_kwargs`` (of :func:`~pyg_gorela.data.build_scene_graph`); missing keys
            take :obj:`COMMONROAD_DEFAULTS`.
        eval_transform (callable, optional): Transform of the val / test scenes (e.g. a rotation).
        progress (bool): Show the progress of generating / processing the splits in :meth:`prepare_data`
            (progress bars on stderr). (default: :obj:`True`)
    """

    def __init__(
        self,
        dataset: str = "highway",
        root: Optional[str] = None,
        batch_size: int = 8,
        eval_batch_size: Optional[int] = None,
        num_train: Optional[int] = 512,
        num_val: Optional[int] = 64,
        num_test: Optional[int] = 0,
        train_fraction: float = 1.0,
        num_workers: int = 0,
        seed: int = 0,
        val_seed: Optional[int] = None,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "test",
        processed_root: Optional[str] = None,
        highway_kwargs: Optional[Dict[str, Any]] = None,
        commonroad_kwargs: Optional[Dict[str, Any]] = None,
        eval_transform: Optional[Callable] = None,
        progress: bool = True,
    ) -> None:
        super().__init__()
        if dataset not in DATASETS:
            raise ValueError(f"'dataset' must be one of {DATASETS}, got {dataset!r}")
        if dataset == "av2" and root is None:
            raise ValueError("dataset='av2' needs 'root': the folder holding '<split>/<scenario_id>/'")
        if dataset == "commonroad":
            if root is None:
                raise ValueError("dataset='commonroad' needs 'root': the folder holding '<split>/*.xml'")
            commonroad_kwargs = _commonroad_settings(commonroad_kwargs)  # saved resolved: the checkpoint's protocol
        elif commonroad_kwargs:
            raise ValueError(f"'commonroad_kwargs' is for dataset='commonroad', not {dataset!r}")
        if isinstance(batch_size, bool) or int(batch_size) < 1:
            raise ValueError(f"'batch_size' must be an integer >= 1, got {batch_size}")
        if not 0 < train_fraction <= 1:
            raise ValueError(f"'train_fraction' must be in (0, 1], got {train_fraction}")
        for name, n in (("num_train", num_train), ("num_val", num_val), ("num_test", num_test)):
            if n is not None and (isinstance(n, bool) or int(n) < 0):
                raise ValueError(f"'{name}' must be an integer >= 0 or None, got {n}")
        if dataset == "highway" and (num_train is None or num_val is None or num_test is None):
            raise ValueError("HighwaySim needs explicit 'num_train', 'num_val' and 'num_test' sizes")
        self.save_hyperparameters(ignore=["eval_transform"])
        # Saved in every checkpoint, which must open with weights_only=True: plain values only (a path as its
        # string, a NumPy number as Python's, HighwaySim's map and traffic configs as dicts of their fields).
        self.hparams.update({name: plain_value(value, name) for name, value in self.hparams.items()})
        self.dataset_name = dataset
        self.root = self.hparams.root if root is not None else DEFAULT_HIGHWAY_ROOT
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size or batch_size)
        self.num_train, self.num_val, self.num_test = num_train, num_val, num_test
        self.train_fraction = float(train_fraction)
        self.num_workers = int(num_workers)
        self.seed = int(seed)
        self.val_seed = self.seed if val_seed is None else int(val_seed)
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.processed_root = self.hparams.processed_root
        self.highway_kwargs = _highway_kwargs(self.hparams.highway_kwargs or {})
        self.commonroad_kwargs = dict(commonroad_kwargs or {})
        self.eval_transform = eval_transform
        self.progress = bool(progress)
        self.train_set: Optional[Dataset] = None
        self.val_set: Optional[Dataset] = None
        self.test_set: Optional[Dataset] = None

    # protocol ------------------------------------------------------------------------------------
    @property
    def protocol(self):
        """The :class:`~pyg_gorela.datasets.ForecastProtocol` of the CommonRoad windows (``None`` for the
        other datasets)."""
        if self.dataset_name != "commonroad":
            return None
        from pyg_gorela.datasets.protocol import ForecastProtocol

        return ForecastProtocol(**self.commonroad_kwargs["protocol"])

    @property
    def num_future_steps(self) -> int:
        """:math:`T_f` of the scenes (known before any data is generated)."""
        if self.dataset_name == "av2":
            return 60
        if self.dataset_name == "commonroad":
            return self.protocol.num_future
        p = {**_HIGHWAY_PROTOCOL, **self.highway_kwargs}
        return int(round(p["future_seconds"] / p["future_dt"]))

    @property
    def future_dt(self) -> float:
        if self.dataset_name == "commonroad":
            return float(self.protocol.future_dt)
        return (
            0.1
            if self.dataset_name == "av2"
            else float(self.highway_kwargs.get("future_dt", _HIGHWAY_PROTOCOL["future_dt"]))
        )

    @property
    def history_dt(self) -> float:
        if self.dataset_name == "commonroad":
            return float(self.protocol.history_dt)
        return (
            0.1
            if self.dataset_name == "av2"
            else float(self.highway_kwargs.get("history_dt", _HIGHWAY_PROTOCOL["history_dt"]))
        )

    @property
    def along_cross_track(self) -> bool:
        """ATE / CTE are reported on the highway, as in the paper (HighwaySim and recorded traffic)."""
        return self.dataset_name in ("highway", "commonroad")

    # datasets ------------------------------------------------------------------------------------
    def _sizes(self) -> Dict[str, Optional[int]]:
        return {"train": self.num_train, "val": self.num_val, "test": self.num_test}

    def make_dataset(self, split: str, log: bool = True, transform: Optional[Callable] = None) -> Dataset:
        r"""The (full-size) dataset of ``split`` (``"train"``, ``"val"`` or ``"test"``)."""
        n = self._sizes()[split]
        if self.dataset_name == "highway":
            from pyg_gorela.datasets import HighwaySim

            kwargs = {"seed": self.seed if split == "train" else self.val_seed, **self.highway_kwargs}
            return HighwaySim(self.root, split=split, num_scenes=int(n), log=log, transform=transform, **kwargs)
        if self.dataset_name == "commonroad":
            return self._commonroad(split, n, log, transform)
        from pyg_gorela.datasets import Argoverse2

        folder = self.splits[split]
        processed = None if self.processed_root is None else osp.join(self.processed_root, folder)
        ds = Argoverse2(self.root, split=folder, processed_dir=processed, log=log, transform=transform)
        if n is not None and n < len(ds):
            ds = Subset(ds, range(n))
        return ds

    def _commonroad(self, split: str, n: Optional[int], log: bool, transform: Optional[Callable]) -> Dataset:
        kw = self.commonroad_kwargs
        ds = commonroad_dataset(
            self.root,
            self.splits[split],
            self.protocol,
            kw["spacing"],
            kw["scene_kwargs"],
            processed_root=self.processed_root,
            num_workers=self.num_workers,
            transform=transform,
            log=log,
        )
        if n is not None and n < len(ds):
            ds = Subset(ds, range(n))
        return ds

    def prepare_data(self) -> None:
        # Generation / processing, once per machine (Lightning calls this on local rank 0 only).
        for split, n in self._sizes().items():
            if n != 0:
                self.make_dataset(split, log=self.progress)

    def setup(self, stage: Optional[str] = None) -> None:
        sizes = self._sizes()
        if stage in (None, "fit") and self.train_set is None and sizes["train"] != 0:
            ds = self._not_empty("train", self.make_dataset("train", log=False))
            if self.train_fraction < 1:
                ds = Subset(ds, range(max(1, int(round(self.train_fraction * len(ds))))))
            self.train_set = ds
        if stage in (None, "fit", "validate") and self.val_set is None and sizes["val"] != 0:
            self.val_set = self._not_empty("val", self.make_dataset("val", log=False, transform=self.eval_transform))
        if stage in (None, "test") and self.test_set is None and sizes["test"] != 0:
            self.test_set = self.make_dataset("test", log=False, transform=self.eval_transform)

    def _not_empty(self, split: str, ds: Dataset) -> Dataset:
        r"""``ds``, or :class:`EmptySplitError` naming the split, its folder and why it has no scene."""
        if len(ds) > 0:
            return ds
        name = {"train": "training", "val": "validation", "test": "test"}[split]
        full = ds.dataset if isinstance(ds, Subset) else ds
        skipped = dict(getattr(full, "skipped", {}) or {})
        where = osp.join(self.root, self.splits[split]) if self.dataset_name == "av2" else self.root
        if skipped:
            sid, reason = next(iter(sorted(skipped.items())))
            report = osp.join(getattr(full, "processed_dir", where), "report.json")
            raise EmptySplitError(
                f"no {name} scenes: all {len(skipped)} scenarios of '{where}' were skipped (the first, '{sid}': "
                f"{reason}); see {report}"
            )
        raise EmptySplitError(f"no {name} scenes: '{where}' holds none for the '{self.splits[split]}' split")

    # loaders -------------------------------------------------------------------------------------
    def _world(self):
        trainer = self.trainer
        if trainer is None:
            return 1, 0
        return trainer.world_size, trainer.global_rank

    def _steps_done(self) -> int:
        return int(self.trainer.global_step) if self.trainer is not None else 0

    def train_dataloader(self) -> DataLoader:
        if self.train_set is None:
            raise RuntimeError("no training split: call setup('fit') with num_train > 0")
        world, rank = self._world()
        sampler = DistributedSampler(
            self.train_set, num_replicas=world, rank=rank, shuffle=True, seed=self.seed, drop_last=False
        )
        sampler = _SkipDoneBatches(sampler, self.batch_size, self._steps_done)
        return SceneLoader(
            self.train_set,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def _eval_loader(self, ds: Optional[Dataset], name: str) -> DataLoader:
        if ds is None:
            raise RuntimeError(f"no {name} split: set num_{name} > 0")
        world, rank = self._world()
        from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler

        sampler = UnrepeatedDistributedSampler(ds, num_replicas=world, rank=rank, shuffle=False)
        return SceneLoader(ds, batch_size=self.eval_batch_size, sampler=sampler, num_workers=self.num_workers)

    def val_dataloader(self) -> DataLoader:
        return self._eval_loader(self.val_set, "val")

    def test_dataloader(self) -> DataLoader:
        return self._eval_loader(self.test_set, "test")

    def eval_loader(self, split: str = "val", transform: Optional[Callable] = None) -> DataLoader:
        r"""A plain (single-process) loader over a split, for :func:`~pyg_gorela.training.evaluate`."""
        ds = self.make_dataset(split, log=False, transform=transform)
        return SceneLoader(ds, batch_size=self.eval_batch_size, shuffle=False, num_workers=self.num_workers)


def _commonroad_settings(given: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    """``commonroad_kwargs`` with the defaults filled in and the protocol checked (as plain values)."""
    from pyg_gorela.datasets.protocol import ForecastProtocol

    given = dict(given or {})
    unknown = sorted(set(given) - set(COMMONROAD_DEFAULTS))
    if unknown:
        raise ValueError(f"'commonroad_kwargs': unknown keys {unknown} (known: {sorted(COMMONROAD_DEFAULTS)})")
    protocol = given.get("protocol", COMMONROAD_DEFAULTS["protocol"])
    if isinstance(protocol, ForecastProtocol):
        protocol = protocol.to_dict()
    spacing = float(given.get("spacing", COMMONROAD_DEFAULTS["spacing"]))
    return {
        "protocol": ForecastProtocol(**protocol).to_dict(),
        "spacing": spacing,
        "scene_kwargs": dict(given.get("scene_kwargs") or {}),
    }
