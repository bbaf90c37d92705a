r"""SIGTERM and SIGINT during training: the step that runs finishes, the run's state is saved to
``last.ckpt``, and :class:`TrainingInterrupted` says where (``gorela train`` prints it as one line and
exits with 128 + the signal: 143 for SIGTERM, 130 for SIGINT).

SIGTERM is how SLURM and Kubernetes preempt a job; ``--resume last`` then continues the run exactly,
from the middle of its epoch (the training sampler skips the batches that epoch has done).
"""

from __future__ import annotations

import os.path as osp
import signal
import threading
from typing import Any, Dict, Optional

import torch
from lightning.pytorch.callbacks import Callback

__all__ = ["TrainingInterrupted", "SignalCheckpoint", "SIGNALS"]

#: The signals that stop a run with a checkpoint.
SIGNALS = (signal.SIGTERM, signal.SIGINT)


class TrainingInterrupted(BaseException):
    r"""A run stopped by a signal. ``checkpoint`` is the resumable state it left (:obj:`None` when there is
    none), ``global_step`` the optimiser steps that state holds, and ``when`` one of ``"before"`` (training
    had not started), ``"during"`` (the state of the step that ran was saved), ``"again"`` (a second signal
    came before that save: ``checkpoint`` is the last one saved before, if any) and ``"after"`` (training
    had ended; the signal came during the final validation). A :class:`BaseException` like
    :class:`KeyboardInterrupt`, so that ``except Exception`` does not swallow it."""

    def __init__(
        self, signum: int, when: str, checkpoint: Optional[str] = None, global_step: Optional[int] = None
    ) -> None:
        self.signum = int(signum)
        self.when = when
        self.checkpoint = checkpoint
        self.global_step = global_step
        self.rank = 0  # the process (under DDP every process raises it; one reports it)
        super().__init__(self.message())

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_status(self) -> int:
        r"""The shell's status of a process killed by the signal (128 + its number)."""
        return 128 + self.signum

    def message(self) -> str:
        name = self.signal_name
        if self.when == "during":
            return (
                f"interrupted by {name} at step {self.global_step}: saved the run to {self.checkpoint}; "
                f"continue it with the same options and --resume last"
            )
        if self.when == "after":
            return (
                f"interrupted by {name} after training: the trained run is in {self.checkpoint}; "
                f"--resume last with the same options validates it"
            )
        if self.checkpoint is None:
            return f"interrupted by {name} before any checkpoint was saved: start the run again"
        return (
            f"interrupted by {name} before the running step was saved: the last saved state is {self.checkpoint}; "
            f"continue it with the same options and --resume last"
        )


class SignalCheckpoint(Callback):
    r"""Turns SIGTERM and SIGINT into a checkpoint and :class:`TrainingInterrupted`.

    Use it as a context manager around the run (its handlers replace the previous ones, which come back
    on exit) and as a callback of the run's trainer. During training a signal is noted and acted on at
    the end of the running batch: ``trainer.save_checkpoint(path)`` (on every process, which agree on
    the signal), then :class:`TrainingInterrupted`. Before and after training it raises at once; a second
    signal while the first waits for its batch raises at once as well.

    Args:
        path (str): Where the state goes (the run's ``checkpoints/last.ckpt``).
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self.received: Optional[int] = None
        self._training = False
        self._trained = False
        self._previous: Dict[int, Any] = {}

    # the handlers ----------------------------------------------------------------------------------
    def __enter__(self) -> "SignalCheckpoint":
        if threading.current_thread() is threading.main_thread():  # only the main thread gets signals
            for signum in SIGNALS:
                self._previous[signum] = signal.getsignal(signum)
                signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: Any) -> None:
        if self._training and self.received is None:
            self.received = signum  # acted on at the end of the running batch
            return
        if self._trained:
            raise TrainingInterrupted(signum, "after", self.path)
        saved = self.path if osp.isfile(self.path) else None
        raise TrainingInterrupted(signum, "again" if self.received is not None else "before", saved)

    # the callback ----------------------------------------------------------------------------------
    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        self._training = True
        # Lightning's own SIGTERM handler (set up by fit) would end the run with exit status 0 at the
        # next batch: this one replaces it for the training (the trainer's teardown restores it)
        if self._previous:
            signal.signal(signal.SIGTERM, self._handle)

    def on_train_batch_end(self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
        received = self.received or 0
        if trainer.world_size > 1:  # every process saves (a collective) and stops at the same step
            flag = torch.tensor(received, device=pl_module.device)
            received = int(trainer.strategy.reduce(flag, reduce_op="max"))
        if received:
            trainer.save_checkpoint(self.path)
            self._training = False
            interrupted = TrainingInterrupted(received, "during", self.path, int(trainer.global_step))
            interrupted.rank = int(trainer.global_rank)
            raise interrupted

    def on_train_end(self, trainer: Any, pl_module: Any) -> None:
        self._training = False
        self._trained = True
        if self.received is not None:  # the signal came after the last batch: the run is complete
            raise TrainingInterrupted(self.received, "after", self.path, int(trainer.global_step))
