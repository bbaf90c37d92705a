"""Argoverse 2 motion forecasting: readers into the containers and a PyG dataset over AV2's folder layout.

Reading needs :mod:`pyarrow` only (the ``av2`` extra: ``pip install pyg-gorela[av2]``); the map JSON is read
with the standard library. The ``av2`` package itself is never imported.
"""

from __future__ import annotations

import json
import logging
import os.path as osp
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
from torch_geometric.data import HeteroData

from pyg_gorela.data.map import Crosswalk, Lane, MapElements, resample_polyline_count
from pyg_gorela.data.tracks import OBJECT_TYPES, AgentTracks, default_box_size
from pyg_gorela.datasets.processing import ProcessedDataset, check_positive, scene_graph_settings

log = logging.getLogger(__name__)

#: AV2 ``TrackCategory`` values.
TRACK_FRAGMENT, UNSCORED_TRACK, SCORED_TRACK, FOCAL_TRACK = 0, 1, 2, 3
#: AV2 splits into 5 s of history (50 steps at 10 Hz) and 6 s of future (60 steps).
AV2_NUM_HISTORY, AV2_NUM_FUTURE, AV2_DT = 50, 60, 0.1
#: AV2's ``NUM_CENTERLINE_INTERP_PTS``: centerline points derived from lane boundaries.
NUM_CENTERLINE_INTERP_PTS = 10

_COLUMNS = [
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
]


class ScenarioReadError(ValueError):
    """An AV2 scenario or map file is missing, truncated or malformed."""


def _require_pyarrow():
    try:
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - exercised only without pyarrow
        if getattr(e, "name", None) in ("pyarrow", "pyarrow.parquet"):
            raise ImportError(
                "Reading Argoverse 2 scenarios needs pyarrow, which is not installed. Install the "
                "extra with `pip install pyg-gorela[av2]` (or `pip install pyarrow`)."
            ) from e
        # installed but broken (for example a pyarrow built for another NumPy): say what it said
        raise ImportError(f"Reading Argoverse 2 scenarios needs pyarrow, which failed to import: {e}") from e
    return pq


# --- map -----------------------------------------------------------------------------------------
def _xy(points: Any, what: str, z: bool = False) -> np.ndarray:
    try:
        if z:
            arr = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in points], dtype=np.float64)
        else:
            arr = np.array([[p["x"], p["y"]] for p in points], dtype=np.float64)
    except (TypeError, KeyError, AttributeError) as e:
        raise ScenarioReadError(f"{what}: expected a list of {{'x', 'y', 'z'}} points") from e
    return arr.reshape(-1, 3 if z else 2)


def centerline_from_boundaries(
    left: np.ndarray, right: np.ndarray, num_points: int = NUM_CENTERLINE_INTERP_PTS
) -> np.ndarray:
    """The centerline the av2 API derives from two lane boundaries (``compute_midpoint_line``): both
    boundaries resampled to ``num_points`` points equally spaced in arc length and averaged; a boundary of
    a single point (cul-de-sac) is pivoted around, giving ``len(other)`` midpoints. Boundaries may be
    ``[P, 2]`` or ``[P, 3]`` (av2 measures arc length in 3-D); returns ``[num_points, 2]``."""
    if len(left) == 1 or len(right) == 1:
        return ((left + right) / 2.0)[:, :2]
    return ((resample_polyline_count(left, num_points) + resample_polyline_count(right, num_points)) / 2.0)[:, :2]


def parse_av2_map(raw: Dict[str, Any], source: str = "map") -> Tuple[MapElements, int]:
    """Turn a parsed AV2 map JSON into :class:`MapElements`.

    Lanes without a ``centerline`` key get the centerline av2 derives from their boundaries
    (:func:`centerline_from_boundaries`). Successor / predecessor / neighbour ids that name no lane of
    this (cropped) map are dropped (the documented repair, :meth:`MapElements.drop_dangling_references`).
    AV2 pedestrian crossings (two edges ``edge1``, ``edge2``) become the polygon ``edge1 + reversed(edge2)``.

    Returns:
        ``(map, num_dropped_references)``.
    """
    if not isinstance(raw, dict) or "lane_segments" not in raw:
        raise ScenarioReadError(f"{source}: not an AV2 map (no 'lane_segments' key)")
    lanes = []
    for key, seg in raw["lane_segments"].items():
        try:
            lane_id = int(seg.get("id", key))
            left = _xy(seg["left_lane_boundary"], f"{source}: lane {lane_id} left_lane_boundary")
            right = _xy(seg["right_lane_boundary"], f"{source}: lane {lane_id} right_lane_boundary")
            if "centerline" in seg:
                center = _xy(seg["centerline"], f"{source}: lane {lane_id} centerline")
            else:
                if len(left) == 0 or len(right) == 0:
                    raise ScenarioReadError(f"{source}: lane {lane_id} has no centerline and an empty boundary")
                center = centerline_from_boundaries(
                    _xy(seg["left_lane_boundary"], f"{source}: lane {lane_id}", z=True),
                    _xy(seg["right_lane_boundary"], f"{source}: lane {lane_id}", z=True),
                )
            lanes.append(
                Lane(
                    id=lane_id,
                    centerline=center,
                    left_boundary=left if len(left) else None,
                    right_boundary=right if len(right) else None,
                    successors=list(seg.get("successors") or []),
                    predecessors=list(seg.get("predecessors") or []),
                    left_neighbor=seg.get("left_neighbor_id"),
                    right_neighbor=seg.get("right_neighbor_id"),
                    lane_type=str(seg.get("lane_type", "VEHICLE")),
                    left_mark=str(seg.get("left_lane_mark_type", "NONE")),
                    right_mark=str(seg.get("right_lane_mark_type", "NONE")),
                    is_intersection=bool(seg.get("is_intersection", False)),
                )
            )
        except KeyError as e:
            raise ScenarioReadError(f"{source}: lane segment {key} misses key {e}") from e
    crosswalks = []
    for key, pc in (raw.get("pedestrian_crossings") or {}).items():
        try:
            e1 = _xy(pc["edge1"], f"{source}: crosswalk {key} edge1")
            e2 = _xy(pc["edge2"], f"{source}: crosswalk {key} edge2")
        except KeyError as e:
            raise ScenarioReadError(f"{source}: pedestrian crossing {key} misses key {e}") from e
        crosswalks.append(Crosswalk(id=int(pc.get("id", key)), polygon=np.concatenate([e1, e2[::-1]])))
    m, dropped = MapElements(lanes=lanes, crosswalks=crosswalks).drop_dangling_references()
    return m, dropped


def _unique_keys(pairs: List[Tuple[str, Any]]) -> Dict[str, Any]:
    """``object_pairs_hook`` of :func:`json.load` that refuses a key given twice in one object (plain
    :mod:`json` would keep the last silently, e.g. one of two lane segments with the same id)."""
    out: Dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"the key {key!r} appears twice in one JSON object")
        out[key] = value
    return out


def read_av2_map(path: str) -> MapElements:
    """Read an AV2 ``log_map_archive_*.json`` into :class:`MapElements` (see :func:`parse_av2_map`).

    Raises:
        ScenarioReadError: the file is missing, empty, truncated, not JSON, has a key twice in one object,
            or is not an AV2 map.
    """
    try:
        with open(path, "r") as f:
            raw = json.load(f, object_pairs_hook=_unique_keys)
    except (OSError, ValueError) as e:
        raise ScenarioReadError(f"could not read AV2 map '{path}': {e}") from e
    return parse_av2_map(raw, source=path)[0]


# --- tracks --------------------------------------------------------------------------------------
def read_av2_tracks(
    path: str, num_history: int = AV2_NUM_HISTORY, num_future: int = AV2_NUM_FUTURE
) -> Tuple[AgentTracks, Dict[str, Any]]:
    """Read an AV2 ``scenario_*.parquet`` into :class:`AgentTracks`.

    Timesteps ``0 .. num_history-1`` are the history (the last is t = 0), the next ``num_future`` the
    future (absent in the test split: then ``future_position`` is :obj:`None`). A track's step is observed
    where the file has a row for it. ``predict`` = focal or scored track; box sizes are the per-type
    defaults of :obj:`pyg_gorela.data.DEFAULT_BOX_SIZE` (AV2 ships none). Tracks keep file order.

    Returns:
        ``(tracks, info)`` with ``info`` = ``{"scenario_id", "city", "focal_track_id"}``.

    Raises:
        ScenarioReadError: the file is missing, truncated, lacks AV2's columns, or has two rows of one
            ``(track_id, timestep)``.
    """
    pq = _require_pyarrow()
    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises ArrowInvalid / OSError on truncated files
        raise ScenarioReadError(f"could not read AV2 scenario parquet '{path}': {e}") from e
    missing = [c for c in _COLUMNS if c not in table.column_names]
    if missing:
        raise ScenarioReadError(f"'{path}' is not an AV2 scenario: missing columns {missing}")
    col = {c: table.column(c).to_numpy(zero_copy_only=False) for c in _COLUMNS}
    meta = {}
    for c in ("scenario_id", "city", "focal_track_id"):
        if c in table.column_names and table.num_rows:
            meta[c] = str(table.column(c)[0].as_py())
    if table.num_rows == 0:
        raise ScenarioReadError(f"'{path}' has no rows")
    ids, first, inv = np.unique(col["track_id"].astype(str), return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # file order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    a = rank[inv]
    t = col["timestep"].astype(np.int64)
    total = num_history + num_future
    keep = (t >= 0) & (t < total)
    a, t = a[keep], t[keep]
    num_agents = len(ids)
    # one row per track and step: a second row would silently replace the first's state
    key = a * total + t
    by_key = np.argsort(key, kind="stable")
    repeated = by_key[1:][key[by_key[1:]] == key[by_key[:-1]]]  # rows repeating an earlier row's key
    if len(repeated):
        row = int(repeated.min())  # the first in file order
        raise ScenarioReadError(
            f"'{path}' has {len(repeated)} duplicate (track_id, timestep) rows: track '{ids[order][a[row]]}' has "
            f"{int((key == key[row]).sum())} rows at timestep {int(t[row])} (a scenario has one row per track "
            f"and timestep)"
        )
    pos = np.zeros((num_agents, total, 2))
    yaw = np.zeros((num_agents, total))
    vel = np.zeros((num_agents, total, 2))
    seen = np.zeros((num_agents, total), dtype=bool)
    pos[a, t, 0], pos[a, t, 1] = col["position_x"][keep], col["position_y"][keep]
    yaw[a, t] = col["heading"][keep]
    vel[a, t, 0], vel[a, t, 1] = col["velocity_x"][keep], col["velocity_y"][keep]
    seen[a, t] = True
    otype = np.full(num_agents, OBJECT_TYPES.index("unknown"), dtype=np.int64)
    lookup = {name: i for i, name in enumerate(OBJECT_TYPES)}
    first_row = first[order]
    otype[:] = [lookup.get(str(o), lookup["unknown"]) for o in col["object_type"][first_row]]
    category = col["object_category"][first_row].astype(np.int64)
    track_ids = [str(i) for i in ids[order]]
    focal = np.array([tid == meta.get("focal_track_id") for tid in track_ids]) | (category == FOCAL_TRACK)
    has_future = bool(seen[:, num_history:].any())
    tracks = AgentTracks(
        track_ids=track_ids,
        object_type=otype,
        history_position=pos[:, :num_history],
        history_yaw=yaw[:, :num_history],
        history_velocity=vel[:, :num_history],
        history_observed=seen[:, :num_history],
        size=default_box_size(otype),
        predict=focal | (category == SCORED_TRACK),
        history_dt=AV2_DT,
        future_position=pos[:, num_history:] if has_future else None,
        future_valid=seen[:, num_history:] if has_future else None,
        future_dt=AV2_DT,
        focal=focal,
    )
    return tracks, meta


def scenario_paths(scenario_dir: str) -> Tuple[str, str]:
    """``(parquet, map json)`` paths of an AV2 scenario folder ``<dir>/<id>/``."""
    sid = osp.basename(osp.normpath(scenario_dir))
    return (osp.join(scenario_dir, f"scenario_{sid}.parquet"), osp.join(scenario_dir, f"log_map_archive_{sid}.json"))


def read_av2_scenario(
    scenario_dir: str, num_history: int = AV2_NUM_HISTORY, num_future: int = AV2_NUM_FUTURE
) -> Tuple[MapElements, AgentTracks, Dict[str, Any]]:
    """Read an AV2 scenario folder (``scenario_<id>.parquet`` + ``log_map_archive_<id>.json``).

    Returns:
        ``(map, tracks, info)``; ``info`` holds ``scenario_id``, ``city`` and ``focal_track_id``.
    """
    parquet, map_json = scenario_paths(scenario_dir)
    for p in (parquet, map_json):
        if not osp.isfile(p):
            raise ScenarioReadError(f"AV2 scenario folder '{scenario_dir}' has no file '{osp.basename(p)}'")
    tracks, info = read_av2_tracks(parquet, num_history, num_future)
    info.setdefault("scenario_id", osp.basename(osp.normpath(scenario_dir)))
    return read_av2_map(map_json), tracks, info


def build_av2_scene(
    scenario_dir: str, spacing: float = 3.0, require_future: bool = False, **scene_kwargs: Any
) -> HeteroData:
    """Read an AV2 scenario folder and build its scene graph (lane graph + agents, scene frame).

    With ``require_future=True`` (train and val scenarios) a scenario whose parquet has no future row for
    any focal or scored agent raises :class:`ScenarioReadError` instead of giving a scene without ``y``.
    Agents other than the focal one that are not observed at the current step are dropped (counted in
    ``data.num_dropped_agents``).

    Raises:
        ScenarioReadError: a file is missing or unreadable, the map or the tracks fail their checks
            (:meth:`MapElements.validate`, :meth:`AgentTracks.validate`; the message names the file), there
            is no focal or scored track, the focal track is not observed at the current step, or (with
            ``require_future``) there is no future.
    """
    from pyg_gorela.data.lane_graph import build_lane_graph
    from pyg_gorela.data.scene_graph import build_scene_graph

    m, tracks, info = read_av2_scenario(scenario_dir)
    parquet, map_json = scenario_paths(scenario_dir)
    name = osp.basename(osp.normpath(scenario_dir))
    try:
        m.validate()
    except ValueError as e:
        raise ScenarioReadError(f"AV2 map '{map_json}': {e}") from e
    try:
        tracks.validate()
    except ValueError as e:
        raise ScenarioReadError(f"AV2 scenario parquet '{parquet}': {e}") from e
    if not tracks.predict.any():
        raise ScenarioReadError(
            f"AV2 scenario '{name}' has no focal or scored track (object_category 2 or 3 "
            f"and focal_track_id): there is nothing to forecast"
        )
    unseen = tracks.focal & ~tracks.history_observed[:, -1]
    if unseen.any():
        raise ScenarioReadError(
            f"AV2 scenario '{name}': the focal track "
            f"{tracks.track_ids[int(unseen.argmax())]!r} is not observed at the current step "
            f"(timestep {tracks.num_history - 1})"
        )
    if require_future and (tracks.future_position is None or not tracks.future_valid[tracks.predict].any()):
        raise ScenarioReadError(
            f"AV2 scenario '{name}' has no future rows for its focal or "
            f"scored agents (the parquet ends at the current step): a train or val "
            f"scenario needs them (only the test split is kept without 'y')"
        )
    scene_kwargs.setdefault("validate", False)  # validated above, with the file names
    data = build_scene_graph(
        build_lane_graph(m, spacing=spacing, validate=False), tracks, scenario_id=info["scenario_id"], **scene_kwargs
    )
    data.city = info.get("city", "")
    return data


# --- dataset -------------------------------------------------------------------------------------
def _build_scenario(args: Tuple[str, float, Dict[str, Any], bool]) -> List[Tuple[List[HeteroData], Dict[str, Any]]]:
    """Worker job of :class:`Argoverse2`: one scenario's scene (a bad file raises, and is skipped)."""
    scenario_dir, spacing, scene_kwargs, require_future = args
    return [([build_av2_scene(scenario_dir, spacing=spacing, require_future=require_future, **scene_kwargs)], {})]


class Argoverse2(ProcessedDataset):
    r"""The `Argoverse 2 motion forecasting <https://www.argoverse.org/av2.html>`_ dataset as scene
    graphs (:func:`pyg_gorela.data.build_scene_graph`), one processed file per scenario.

    Expects AV2's layout: ``root/<split>/<scenario_id>/{scenario_<id>.parquet, log_map_archive_<id>.json}``.
    Processed files go to ``root/processed/<split>_<hash of the settings>/<scenario_id>.pt``, so that other
    settings (``spacing``, ``scene_kwargs``, ``require_future``, ``pre_transform``, ``pre_filter``) never
    serve these scenes. Processing runs in ``num_workers`` worker processes with a progress bar; scenarios
    already processed are kept, so an interrupted run resumes. Each time the dataset is opened, the files of
    every processed scenario are checked: an edited or replaced scenario is processed again
    (:attr:`redone`), a removed one dropped (:attr:`dropped`). A scenario that cannot be read or built is
    skipped and listed, with the reason and a fingerprint of its files, in ``processed_dir/report.json``
    (:attr:`skipped`); every other scenario is processed, and a skipped one is tried again once its files
    change. A failure of the processing itself (a worker killed, for example by the out-of-memory killer, or
    Ctrl-C) raises and records nothing as skipped: run again to resume. A script that creates the dataset
    outside ``if __name__ == "__main__":`` is processed in the calling process (with a warning), since
    spawned workers would re-run the script. See :class:`~pyg_gorela.datasets.processing.ProcessedDataset`.

    Args:
        root (str): Folder holding the split folders.
        split (str): ``"train"``, ``"val"``, ``"test"`` or any sub-folder name. (default: ``"train"``)
        spacing (float, optional): Lane node spacing in metres. (default: :obj:`3.0`)
        scene_kwargs (dict, optional): More arguments of :func:`~pyg_gorela.data.build_scene_graph`.
        require_future (bool, optional): Skip (and report) scenarios without future rows for their focal
            or scored agents. (default: :obj:`True`, except for splits whose name starts with ``"test"``,
            which keep scenes without ``y``)
        **kwargs: The arguments of :class:`~pyg_gorela.datasets.processing.ProcessedDataset`:
            ``transform``, ``pre_transform``, ``pre_filter`` (as in :class:`torch_geometric.data.Dataset`;
            picklable when ``num_workers > 0``), ``log``, ``force_reload``, ``processed_root``,
            ``processed_dir``, ``num_workers`` (default: ``min(8, os.cpu_count())``).

    Raises:
        ~pyg_gorela.datasets.processing.ProcessingError: a worker process died or a job could not be sent
            to one; the message names the cause and the remedy.
    """

    item_name = "scenarios"
    raw_entry_name = "scenario folder"
    raw_hint = (
        "Download AV2 motion forecasting (https://www.argoverse.org/av2.html) and pass the folder holding "
        "'{split}/<scenario_id>/' as 'root'."
    )

    def __init__(
        self,
        root: str,
        split: str = "train",
        spacing: float = 3.0,
        scene_kwargs: Optional[Dict[str, Any]] = None,
        require_future: Optional[bool] = None,
        **kwargs: Any,
    ) -> None:
        _require_pyarrow()
        self.spacing = check_positive("spacing", spacing)
        # validated here (build_av2_scene validates the map and tracks itself, naming the files)
        self.scene_kwargs = {"validate": False, **dict(scene_kwargs or {})}
        self._graph_settings = scene_graph_settings({"spacing": self.spacing, "validate": False}, self.scene_kwargs)
        self.require_future = (
            not osp.basename(osp.normpath(split)).startswith("test") if require_future is None else bool(require_future)
        )
        super().__init__(root, split, **kwargs)

    def settings(self) -> Dict[str, Any]:
        return dict(require_future=self.require_future, **self._graph_settings)

    def is_raw_item(self, folder: str, entry: str) -> bool:
        return osp.isdir(osp.join(folder, entry))

    def item_paths(self, key: str) -> str:
        return osp.join(self.raw_dir, key)  # the scenario folder: its parquet and its map

    def item_job(self, key: str) -> Tuple[Callable, Any]:
        return _build_scenario, (osp.join(self.raw_dir, key), self.spacing, self.scene_kwargs, self.require_future)

    @property
    def scenario_ids(self) -> List[str]:
        """Ids of the scenarios this dataset serves, in index order."""
        return [key for key, record in self._records.items() if record["scenes"]]
