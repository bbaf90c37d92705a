"""Track container: the agents of one scenario, their past and (when known) their future.

Arrays are numpy, float64, map frame, metres / radians / m/s. Time index ``T_h - 1`` of the history is the
current time t = 0; earlier indices are the past at ``history_dt`` spacing.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Tuple

import numpy as np

#: Object type names (Argoverse 2's, in this order); ``AgentTracks.object_type`` indexes into it.
OBJECT_TYPES: Tuple[str, ...] = (
    "vehicle",
    "pedestrian",
    "motorcyclist",
    "cyclist",
    "bus",
    "static",
    "background",
    "construction",
    "riderless_bicycle",
    "unknown",
)

#: Box size (length, width) in metres used when a dataset gives none (AV2 ships no box sizes).
#: Typical dimensions of each class; only used as a shape input, never as a target.
DEFAULT_BOX_SIZE: Dict[str, Tuple[float, float]] = {
    "vehicle": (4.5, 2.0),
    "pedestrian": (0.7, 0.7),
    "motorcyclist": (2.0, 0.8),
    "cyclist": (1.8, 0.7),
    "bus": (12.0, 2.6),
    "static": (1.0, 1.0),
    "background": (1.0, 1.0),
    "construction": (1.0, 1.0),
    "riderless_bicycle": (1.8, 0.6),
    "unknown": (1.0, 1.0),
}


def default_box_size(object_type: np.ndarray) -> np.ndarray:
    """``[A, 2]`` float64 default (length, width) for ``object_type`` ``[A]`` (indices into OBJECT_TYPES)."""
    table = np.array([DEFAULT_BOX_SIZE[name] for name in OBJECT_TYPES], dtype=np.float64)
    return table[np.asarray(object_type, dtype=np.int64)]


@dataclass
class AgentTracks:
    r"""Per-agent, per-timestep states of one scenario.

    Args:
        track_ids (list[str]): Track ids ``[A]``.
        object_type (np.ndarray): ``[A]`` int64 index into :obj:`OBJECT_TYPES`.
        history_position (np.ndarray): ``[A, T_h, 2]`` float64 map frame; last index is t = 0.
        history_yaw (np.ndarray): ``[A, T_h]`` float64 radians.
        history_velocity (np.ndarray): ``[A, T_h, 2]`` float64 map frame, m/s.
        history_observed (np.ndarray): ``[A, T_h]`` bool; values at unobserved steps are ignored.
        size (np.ndarray): ``[A, 2]`` float64 (length, width) metres.
        predict (np.ndarray): ``[A]`` bool, agents to forecast (AV2: focal + scored).
        history_dt (float): Seconds between history steps. (default: ``0.1``)
        future_position (np.ndarray, optional): ``[A, T_f, 2]`` float64 map frame. (default: :obj:`None`)
        future_valid (np.ndarray, optional): ``[A, T_f]`` bool. (default: :obj:`None`)
        future_dt (float): Seconds between future steps. (default: ``0.1``)
        focal (np.ndarray, optional): ``[A]`` bool (AV2 focal track). (default: :obj:`None`)
    """

    track_ids: List[str]
    object_type: np.ndarray
    history_position: np.ndarray
    history_yaw: np.ndarray
    history_velocity: np.ndarray
    history_observed: np.ndarray
    size: np.ndarray
    predict: np.ndarray
    history_dt: float = 0.1
    future_position: Optional[np.ndarray] = None
    future_valid: Optional[np.ndarray] = None
    future_dt: float = 0.1
    focal: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.track_ids = [str(t) for t in self.track_ids]
        self.object_type = np.asarray(self.object_type, dtype=np.int64)
        self.history_position = np.asarray(self.history_position, dtype=np.float64)
        self.history_yaw = np.asarray(self.history_yaw, dtype=np.float64)
        self.history_velocity = np.asarray(self.history_velocity, dtype=np.float64)
        self.history_observed = np.asarray(self.history_observed, dtype=bool)
        self.size = np.asarray(self.size, dtype=np.float64)
        self.predict = np.asarray(self.predict, dtype=bool)
        if self.future_position is not None:
            self.future_position = np.asarray(self.future_position, dtype=np.float64)
            if self.future_valid is None:
                self.future_valid = np.isfinite(self.future_position).all(-1)
        if self.future_valid is not None:
            self.future_valid = np.asarray(self.future_valid, dtype=bool)
        if self.focal is not None:
            self.focal = np.asarray(self.focal, dtype=bool)

    @property
    def num_agents(self) -> int:
        return len(self.track_ids)

    @property
    def num_history(self) -> int:
        return int(self.history_position.shape[1])

    def validate(self) -> None:
        """Check shapes, types and values; raise :class:`ValueError` naming the field (and track) at fault.

        Observed steps must have finite position, yaw and velocity; valid future steps finite positions;
        sizes must be finite and positive. Values at unobserved or invalid steps are not checked.
        """
        a = len(self.track_ids)
        if a == 0:
            raise ValueError("'tracks' has no agents: a scene needs at least one agent")
        if len(set(self.track_ids)) != a:
            raise ValueError("'track_ids' has duplicate ids")
        if (
            self.history_position.ndim != 3
            or self.history_position.shape[0] != a
            or self.history_position.shape[2] != 2
        ):
            raise ValueError(
                f"'history_position' must have shape [A={a}, T_h, 2], got {tuple(self.history_position.shape)}"
            )
        t = self.history_position.shape[1]
        if t < 1:
            raise ValueError("'history_position' needs at least one timestep")
        expect = {
            "object_type": (a,),
            "history_yaw": (a, t),
            "history_velocity": (a, t, 2),
            "history_observed": (a, t),
            "size": (a, 2),
            "predict": (a,),
        }
        if self.focal is not None:
            expect["focal"] = (a,)
        for name, shape in expect.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"'{name}' must have shape {list(shape)}, got {list(getattr(self, name).shape)}")
        if ((self.object_type < 0) | (self.object_type >= len(OBJECT_TYPES))).any():
            raise ValueError(f"'object_type' must index OBJECT_TYPES (0..{len(OBJECT_TYPES) - 1})")
        obs = self.history_observed
        for name, val in (
            ("history_position", self.history_position),
            ("history_velocity", self.history_velocity),
            ("history_yaw", self.history_yaw[..., None]),
        ):
            bad = obs & ~np.isfinite(val).all(-1)
            if bad.any():
                i = int(np.argwhere(bad)[0, 0])
                raise ValueError(
                    f"'{name}' has NaN or infinite values at observed steps of track {self.track_ids[i]!r}"
                )
        if not (np.isfinite(self.size).all() and (self.size > 0).all()):
            raise ValueError("'size' must be finite and positive")
        for name in ("history_dt", "future_dt"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"'{name}' must be finite and > 0, got {v}")
        if self.future_position is not None:
            fp = self.future_position
            if fp.ndim != 3 or fp.shape[0] != a or fp.shape[2] != 2:
                raise ValueError(f"'future_position' must have shape [A={a}, T_f, 2], got {list(fp.shape)}")
            if tuple(self.future_valid.shape) != fp.shape[:2]:
                raise ValueError(
                    f"'future_valid' must have shape {list(fp.shape[:2])}, got {list(self.future_valid.shape)}"
                )
            bad = self.future_valid & ~np.isfinite(fp).all(-1)
            if bad.any():
                i = int(np.argwhere(bad)[0, 0])
                raise ValueError(
                    f"'future_position' has NaN or infinite values at valid steps of track {self.track_ids[i]!r}"
                )

    def select(self, index: np.ndarray) -> "AgentTracks":
        """Return the tracks of the agents ``index`` (bool mask or int indices)."""
        idx = np.arange(self.num_agents)[np.asarray(index)]
        out = copy.copy(self)
        out.track_ids = [self.track_ids[i] for i in idx]
        for name in (
            "object_type",
            "history_position",
            "history_yaw",
            "history_velocity",
            "history_observed",
            "size",
            "predict",
            "future_position",
            "future_valid",
            "focal",
        ):
            v = getattr(self, name)
            if v is not None:
                setattr(out, name, v[idx].copy())
        return out

    def transform(self, yaw: float, translation: Iterable[float]) -> "AgentTracks":
        """Return a copy moved rigidly in the map frame: ``p -> R(yaw) p + translation``, yaw + ``yaw``,
        velocities rotated (float64)."""
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        t = np.asarray(list(translation), dtype=np.float64)
        out = copy.deepcopy(self)
        out.history_position = self.history_position @ rot.T + t
        out.history_velocity = self.history_velocity @ rot.T
        out.history_yaw = np.arctan2(np.sin(self.history_yaw + yaw), np.cos(self.history_yaw + yaw))
        if self.future_position is not None:
            out.future_position = self.future_position @ rot.T + t
        return out
