"""Track container: the agents of one scenario, their past and (when known) their future.

Arrays are numpy, float64, map frame, metres / radians / m/s. Time index ``T_h - 1`` of the history is the
current time t = 0; earlier indices are the past at ``history_dt`` spacing.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

#: Object type names (Argoverse 2's, in this order); ``AgentTracks.object_type`` indexes into it (and takes
#: these names).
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


#: Slowest speed (m/s) whose direction of motion is taken as the heading where headings are derived.
MIN_HEADING_SPEED = 0.5


def object_type_index(object_type: Union[np.ndarray, Sequence[Union[str, int]]]) -> np.ndarray:
    """``[A]`` int64 indices into :obj:`OBJECT_TYPES` of names (``"vehicle"``, ...) or indices.

    Raises a :class:`ValueError` naming the unknown names and the valid ones.
    """
    if isinstance(object_type, (list, tuple)):
        items, shape = list(object_type), (len(object_type),)  # names and indices may mix
    else:
        values = np.asarray(object_type)
        if values.dtype.kind in "iu":
            return values.astype(np.int64)
        if values.dtype.kind not in "USO":
            raise TypeError(f"'object_type' must hold names from OBJECT_TYPES or int indices, got dtype {values.dtype}")
        items, shape = values.reshape(-1).tolist(), values.shape
    lookup = {name: i for i, name in enumerate(OBJECT_TYPES)}
    index, unknown = [], []
    for value in items:
        if isinstance(value, str):
            if value not in lookup:
                unknown.append(value)
            index.append(lookup.get(value, -1))
        elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            index.append(int(value))
        else:
            raise TypeError(f"'object_type' must hold names from OBJECT_TYPES or int indices, got {value!r}")
    if unknown:
        raise ValueError(
            f"'object_type' has unknown names {sorted(set(unknown))}: the valid names are {list(OBJECT_TYPES)}"
        )
    return np.asarray(index, dtype=np.int64).reshape(shape)


def default_box_size(object_type: np.ndarray) -> np.ndarray:
    """``[A, 2]`` float64 default (length, width) for ``object_type`` ``[A]`` (indices into OBJECT_TYPES)."""
    table = np.array([DEFAULT_BOX_SIZE[name] for name in OBJECT_TYPES], dtype=np.float64)
    index = np.asarray(object_type, dtype=np.int64)
    if index.size and (index.min() < 0 or index.max() >= len(OBJECT_TYPES)):
        raise ValueError(f"'object_type' must index OBJECT_TYPES (0..{len(OBJECT_TYPES) - 1})")
    return table[index]


def history_velocity_from_positions(position: np.ndarray, observed: np.ndarray, dt: float) -> np.ndarray:
    r"""``[A, T, 2]`` velocities (m/s) from positions ``[A, T, 2]`` observed at ``observed`` ``[A, T]``,
    ``dt`` seconds apart, by finite differences over observed neighbours only: central,
    :math:`(p_{t+1} - p_{t-1}) / 2\Delta t`, where both neighbours are observed; one-sided,
    :math:`(p_{t+1} - p_t) / \Delta t` or :math:`(p_t - p_{t-1}) / \Delta t`, where one is (the ends of a
    run of observed steps, such as t = 0); zero where none is and at unobserved steps."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"'history_dt' must be finite and > 0, got {dt}")
    observed = np.asarray(observed, dtype=bool)
    pos = np.where(observed[..., None], position, 0.0)  # unobserved values never enter
    prev_ok = np.zeros_like(observed)
    prev_ok[:, 1:] = observed[:, 1:] & observed[:, :-1]
    next_ok = np.zeros_like(observed)
    next_ok[:, :-1] = observed[:, :-1] & observed[:, 1:]
    backward = np.zeros_like(pos)
    backward[:, 1:] = (pos[:, 1:] - pos[:, :-1]) / dt
    forward = np.zeros_like(pos)
    forward[:, :-1] = (pos[:, 1:] - pos[:, :-1]) / dt
    central = 0.5 * (backward + forward)
    return np.where(
        (prev_ok & next_ok)[..., None],
        central,
        np.where(next_ok[..., None], forward, np.where(prev_ok[..., None], backward, 0.0)),
    )


def history_yaw_from_velocity(
    velocity: np.ndarray, observed: np.ndarray, min_speed: float = MIN_HEADING_SPEED
) -> np.ndarray:
    """``[A, T]`` headings (radians) from velocities ``[A, T, 2]``: the direction of motion at the observed
    steps with a speed of at least ``min_speed`` m/s; elsewhere the heading of the nearest such step of the
    same track (the earlier one when two are as near), and 0 for a track without one."""
    observed = np.asarray(observed, dtype=bool)
    speed = np.linalg.norm(np.where(observed[..., None], velocity, 0.0), axis=-1)
    moving = observed & (speed >= min_speed)
    yaw = np.arctan2(velocity[..., 1], velocity[..., 0])
    out = np.zeros(observed.shape, dtype=np.float64)
    steps = np.arange(observed.shape[1])
    for a in range(observed.shape[0]):
        have = np.flatnonzero(moving[a])
        if not have.size:
            continue
        # nearest moving step, ties to the earlier one (argmin returns the first minimum)
        nearest = have[np.abs(steps[:, None] - have[None, :]).argmin(axis=1)]
        out[a] = yaw[a, nearest]
    return out


@dataclass
class AgentTracks:
    r"""Per-agent, per-timestep states of one scenario.

    Only the ids, the types and the positions are needed; what is left out is derived:

    * velocities from the positions by finite differences over the observed steps
      (:func:`history_velocity_from_positions`): central differences inside a run of observed steps,
      one-sided ones at its ends (so the current velocity, at t = 0, is the backward difference), zero for a
      step observed alone;
    * headings from the velocities (given or derived; :func:`history_yaw_from_velocity`): the direction of
      motion where the speed is at least :obj:`MIN_HEADING_SPEED` (0.5 m/s), elsewhere the heading of the
      nearest observed step of the same track that has one (the earlier on a tie), and 0 for a track that
      never moves that fast;
    * ``history_observed``: the steps with finite positions; ``size``: :obj:`DEFAULT_BOX_SIZE` of each
      agent's type; ``predict``: every agent.

    Args:
        track_ids (list[str]): Track ids ``[A]``.
        object_type (np.ndarray or list): ``[A]`` names from :obj:`OBJECT_TYPES` (``"vehicle"``,
            ``"pedestrian"``, ...) or int64 indices into it; stored as indices.
        history_position (np.ndarray): ``[A, T_h, 2]`` float64 map frame; last index is t = 0.
        history_yaw (np.ndarray, optional): ``[A, T_h]`` float64 radians. (default: derived)
        history_velocity (np.ndarray, optional): ``[A, T_h, 2]`` float64 map frame, m/s. (default: derived)
        history_observed (np.ndarray, optional): ``[A, T_h]`` bool; values at unobserved steps are ignored.
            (default: where ``history_position`` is finite)
        size (np.ndarray, optional): ``[A, 2]`` float64 (length, width) metres. (default: by type)
        predict (np.ndarray, optional): ``[A]`` bool, agents to forecast (AV2: focal + scored).
            (default: every agent)
        history_dt (float): Seconds between history steps. (default: ``0.1``)
        future_position (np.ndarray, optional): ``[A, T_f, 2]`` float64 map frame. (default: :obj:`None`)
        future_valid (np.ndarray, optional): ``[A, T_f]`` bool. (default: :obj:`None`)
        future_dt (float): Seconds between future steps. (default: ``0.1``)
        focal (np.ndarray, optional): ``[A]`` bool (AV2 focal track). (default: :obj:`None`)
    """

    track_ids: List[str]
    object_type: Union[np.ndarray, Sequence[Union[str, int]]]
    history_position: np.ndarray
    history_yaw: Optional[np.ndarray] = None
    history_velocity: Optional[np.ndarray] = None
    history_observed: Optional[np.ndarray] = None
    size: Optional[np.ndarray] = None
    predict: Optional[np.ndarray] = None
    history_dt: float = 0.1
    future_position: Optional[np.ndarray] = None
    future_valid: Optional[np.ndarray] = None
    future_dt: float = 0.1
    focal: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.track_ids = [str(t) for t in self.track_ids]
        self.object_type = object_type_index(self.object_type)
        self.history_position = np.asarray(self.history_position, dtype=np.float64)
        derive = [
            name
            for name in ("history_yaw", "history_velocity", "history_observed", "size", "predict")
            if getattr(self, name) is None
        ]
        if derive and (self.history_position.ndim != 3 or self.history_position.shape[2] != 2):
            raise ValueError(
                f"'history_position' must have shape [A, T_h, 2] to derive {', '.join(derive)}, "
                f"got {list(self.history_position.shape)}"
            )
        if self.history_observed is None:
            self.history_observed = np.isfinite(self.history_position).all(-1)
        self.history_observed = np.asarray(self.history_observed, dtype=bool)
        if self.history_velocity is None:
            self.history_velocity = history_velocity_from_positions(
                self.history_position, self.history_observed, self.history_dt
            )
        self.history_velocity = np.asarray(self.history_velocity, dtype=np.float64)
        if self.history_yaw is None:
            self.history_yaw = history_yaw_from_velocity(self.history_velocity, self.history_observed)
        self.history_yaw = np.asarray(self.history_yaw, dtype=np.float64)
        if self.size is None:
            self.size = default_box_size(self.object_type)
        self.size = np.asarray(self.size, dtype=np.float64)
        if self.predict is None:
            self.predict = np.ones(len(self.track_ids), dtype=bool)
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
