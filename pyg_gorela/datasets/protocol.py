"""Forecasting protocols: how a recording of any length is cut into scenes (history, future, rates, stride)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Dict

#: Scored-agent rules of :class:`ForecastProtocol`.
SCORED_RULES = ("full_window", "present")


@dataclass(frozen=True)
class ForecastProtocol:
    r"""The windows a forecasting benchmark cuts from a recording.

    A window's current time t = 0 is its last history step; the history holds ``num_history`` steps
    ``history_dt`` apart ending at t = 0, the future ``num_future`` steps ``future_dt`` apart after it.
    Consecutive windows of one recording are ``stride`` seconds apart, the first as early as its history
    allows. The agents of a window are those observed at t = 0; which of them are scored (``predict``):

    * ``"full_window"``: observed at every history and future step of the window (AV2's scored tracks);
    * ``"present"``: every agent observed at t = 0 (HighwaySim: every vehicle on the map is predicted).

    Args:
        num_history (int): History steps, t = 0 included.
        num_future (int): Future steps.
        history_dt (float): Seconds between history steps.
        future_dt (float): Seconds between future steps.
        stride (float, optional): Seconds between the t = 0 of consecutive windows. (default: the window
            length, so that windows do not overlap)
        scored (str): The scored-agent rule, one of :obj:`SCORED_RULES`. (default: ``"full_window"``)
    """

    num_history: int
    num_future: int
    history_dt: float
    future_dt: float
    stride: float = 0.0
    scored: str = "full_window"

    def __post_init__(self) -> None:
        for name in ("num_history", "num_future"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"'{name}' must be an integer >= 1, got {v!r}")
        for name in ("history_dt", "future_dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"'{name}' must be a finite number > 0, got {v!r}")
        if not (isinstance(self.stride, (int, float)) and math.isfinite(self.stride) and self.stride >= 0):
            raise ValueError(f"'stride' must be a finite number >= 0 (0: the window length), got {self.stride!r}")
        if self.stride == 0:
            object.__setattr__(self, "stride", self.window_seconds)
        if self.scored not in SCORED_RULES:
            raise ValueError(f"'scored' must be one of {SCORED_RULES}, got {self.scored!r}")

    @property
    def history_seconds(self) -> float:
        """Seconds from the first history step to t = 0."""
        return (self.num_history - 1) * self.history_dt

    @property
    def future_seconds(self) -> float:
        """Seconds from t = 0 to the last future step."""
        return self.num_future * self.future_dt

    @property
    def window_seconds(self) -> float:
        """Seconds a window spans, first history step to last future step."""
        return self.history_seconds + self.future_seconds

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


#: Argoverse 2: 5 s of history (50 steps) and 6 s of future (60 steps) at 10 Hz; scored: the whole window.
AV2_PROTOCOL = ForecastProtocol(
    num_history=50, num_future=60, history_dt=0.1, future_dt=0.1, stride=1.0, scored="full_window"
)
#: HighwaySim: 0.5 s of history at 10 Hz (5 steps), 6 s of future at 2 Hz (12 steps); every agent present
#: at t = 0 is scored; windows 6.5 s apart (its ``scene_interval``).
HIGHWAY_SIM_PROTOCOL = ForecastProtocol(
    num_history=5, num_future=12, history_dt=0.1, future_dt=0.5, stride=6.5, scored="present"
)


def protocol_from_checkpoint(path: str) -> ForecastProtocol:
    r"""The protocol a training checkpoint's data was cut with, from its saved datamodule hyper-parameters:
    AV2's for ``dataset="av2"``, the saved one for ``dataset="commonroad"``, HighwaySim's (with the
    checkpoint's ``highway_kwargs`` overrides of ``history_seconds``, ``history_dt``, ``future_seconds``,
    ``future_dt`` and ``scene_interval``) otherwise.

    The file is opened with ``weights_only=True``: it cannot run code.

    Raises:
        UnsafeCheckpointError: the file holds objects other than tensors and plain settings (nothing of it
            ran).
        ValueError: the file holds no datamodule hyper-parameters (not a ``gorela train`` checkpoint).
    """
    from pyg_gorela.models.checkpoint import open_checkpoint

    ckpt = open_checkpoint(path)
    hp = ckpt.get("datamodule_hyper_parameters") if isinstance(ckpt, dict) else None
    if hp is None:
        raise ValueError(f"'{path}' has no 'datamodule_hyper_parameters': not a checkpoint of gorela train")
    return protocol_from_datamodule_config(hp)


def protocol_from_datamodule_config(hp: Dict[str, Any]) -> ForecastProtocol:
    """The protocol of a :class:`~pyg_gorela.training.ForecastingDataModule` configuration (its
    hyper-parameters dict); see :func:`protocol_from_checkpoint`."""
    if hp.get("dataset", "highway") == "av2":
        return AV2_PROTOCOL
    if hp.get("dataset") == "commonroad":
        saved = (hp.get("commonroad_kwargs") or {}).get("protocol")
        if saved is None:
            raise ValueError("a dataset='commonroad' configuration without 'commonroad_kwargs' protocol")
        return ForecastProtocol(**saved)
    kw = dict(hp.get("highway_kwargs") or {})
    history_dt = float(kw.get("history_dt", 0.1))
    future_dt = float(kw.get("future_dt", 0.5))
    return ForecastProtocol(
        num_history=int(round(float(kw.get("history_seconds", 0.5)) / history_dt)),
        num_future=int(round(float(kw.get("future_seconds", 6.0)) / future_dt)),
        history_dt=history_dt,
        future_dt=future_dt,
        stride=float(kw.get("scene_interval", 6.5)),
        scored="present",
    )
