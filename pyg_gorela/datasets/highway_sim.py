"""HighwaySim: the built-in dataset of simulated reactive highway traffic (see ``docs/highway_sim.md``)."""

from __future__ import annotations

import os
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
from torch_geometric.data import HeteroData

from pyg_gorela.data.lane_graph import build_lane_graph
from pyg_gorela.data.scene_graph import build_scene_graph
from pyg_gorela.datasets.processing import ProcessedDataset, check_positive, scene_graph_settings
from pyg_gorela.sim.highway_map import HighwayMapConfig, generate_highway_map
from pyg_gorela.sim.scenes import SceneProtocol, simulate_scenes
from pyg_gorela.sim.traffic import TrafficConfig

#: Split names and the seed-sequence branch each one draws from: no two splits share a seed or a map.
SPLITS: Dict[str, int] = {"train": 0, "val": 1, "test": 2}

#: A worker process costs seconds to start (a fresh interpreter importing torch): by default each worker
#: gets at least this many scenes, and fewer scenes are generated in the calling process.
SCENES_PER_WORKER: int = 1024
#: The simulator is vectorised over all vehicles of a batch: its per-step cost is mostly numpy call
#: overhead up to about this many maps, so batches are made this large unless workers need more batches.
MAX_MAPS_PER_BATCH: int = 128


def map_seeds(seed: int, split: str, num_maps: int) -> np.ndarray:
    """``[num_maps, 2]`` uint64: (map seed, traffic key) of each map of ``split``, from
    ``numpy.random.SeedSequence(seed, spawn_key=(split, map))``."""
    code = SPLITS[split]
    return (
        np.stack(
            [
                np.random.SeedSequence(int(seed), spawn_key=(code, i)).generate_state(2, np.uint64)
                for i in range(num_maps)
            ]
        )
        if num_maps
        else np.zeros((0, 2), np.uint64)
    )


def _check_int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"'{name}' must be an integer >= {low}, got {value!r}")
    return int(value)


#: Version of the simulator's traffic (see docs/highway_sim.md); part of the settings of the processed folder.
SIMULATOR_VERSION = 4


class HighwaySim(ProcessedDataset):
    r"""Simulated reactive highway traffic on procedural highway maps, as GoRela scene graphs.

    The paper's second benchmark (HighwaySim, not public) reproduced in kind: maps of 2-5 lanes with curves,
    on-ramps, off-ramps and forks (:func:`~pyg_gorela.sim.generate_highway_map`); IDM/MOBIL traffic of cars,
    vans, trucks and motorcycles with stochastic drivers, lane changes, merges and route choice
    (:class:`~pyg_gorela.sim.TrafficSimulator`); every agent is predicted. Scenes have the schema of
    :class:`~pyg_gorela.datasets.Argoverse2` (:func:`~pyg_gorela.data.build_scene_graph`) on a lane graph at
    ``lane_spacing`` (10 m); the protocol is the paper's: 0.5 s of history at 10 Hz, 6 s of future at 2 Hz.

    Generation is deterministic: map ``i`` of a split takes its seeds from
    ``SeedSequence(seed, spawn_key=(split, i))``, and all randomness in the traffic is counter-based, so the
    same arguments give byte-identical scenes whatever ``num_workers`` is. Scenes are generated once, in
    ``num_workers`` processes, into ``root/processed/<split>_<hash of the configuration>/`` (one file per
    map holding its ``scenes_per_map`` scenes, which share the map's lane tensors) and loaded from there
    afterwards. The hash covers every argument below that changes the scenes, the map and traffic
    configurations field by field (their defaults included), the scene-graph builders' defaults and
    ``pre_transform``, so that a changed setting or default never serves old scenes. ``stats`` gives
    per-scene statistics (agents, speed, lane changes, merges, exits). See
    :class:`~pyg_gorela.datasets.processing.ProcessedDataset`.

    Args:
        root (str): Folder for the processed files.
        split (str): ``"train"``, ``"val"`` or ``"test"``. (default: ``"train"``)
        num_scenes (int): Number of scenes. (default: ``1000``)
        seed (int): Base seed of the whole dataset (all splits). (default: ``0``)
        history_seconds (float): Seconds of history (protocol, see
            :class:`~pyg_gorela.sim.SceneProtocol`). (default: ``0.5``)
        history_dt (float): Seconds between history steps. (default: ``0.1``)
        future_seconds (float): Seconds of future. (default: ``6.0``)
        future_dt (float): Seconds between future steps. (default: ``0.5``)
        warmup_seconds (float): Simulated seconds before the first recorded scene. (default: ``20.0``)
        scenes_per_map (int): Scenes cut from each simulated map. (default: ``4``)
        scene_interval (float): Seconds between consecutive scenes of a map. (default: ``6.5``)
        scene_radius (float, optional): Vehicles within this distance (m) of the scene's focal agent at
            t = 0 make the scene; ``None``: every vehicle on the map. (default: ``150.0``)
        lane_spacing (float): Lane graph node spacing in metres. (default: ``10.0``)
        map_config (HighwayMapConfig, optional): Map generator parameters.
        traffic_config (TrafficConfig, optional): Traffic model parameters.
        scene_kwargs (dict, optional): More arguments of :func:`~pyg_gorela.data.build_scene_graph`.
        maps_per_batch (int, optional): Maps simulated together in one vectorised run; it changes the
            speed, never the scenes. (default: as many as give each worker one batch, at most ``128``)
        num_workers (int, optional): Worker processes; ``0`` generates in this process. (default: one per
            :obj:`SCENES_PER_WORKER` (1024) scenes, at most one per CPU, and ``0`` instead of ``1``)
        cache_size (int): Map files kept in memory by :meth:`get`. (default: ``16``)
        transform (callable, optional): As in :class:`torch_geometric.data.Dataset`.
        pre_transform (callable, optional): As in :class:`torch_geometric.data.Dataset`; must be
            picklable when ``num_workers > 0``.
        log (bool): Show a progress bar while generating. (default: :obj:`True`)
        force_reload (bool): Generate every map again. (default: :obj:`False`)
    """

    item_name = "maps"
    action = "Generating"
    skip_failed = False  # a map that fails is a bug or a bad setting, not a bad file: raise

    def __init__(
        self,
        root: str,
        split: str = "train",
        num_scenes: int = 1000,
        seed: int = 0,
        history_seconds: float = 0.5,
        history_dt: float = 0.1,
        future_seconds: float = 6.0,
        future_dt: float = 0.5,
        warmup_seconds: float = 20.0,
        scenes_per_map: int = 4,
        scene_interval: float = 6.5,
        scene_radius: Optional[float] = 150.0,
        lane_spacing: float = 10.0,
        map_config: Optional[HighwayMapConfig] = None,
        traffic_config: Optional[TrafficConfig] = None,
        scene_kwargs: Optional[Dict[str, Any]] = None,
        maps_per_batch: Optional[int] = None,
        num_workers: Optional[int] = None,
        cache_size: int = 16,
        transform: Optional[Callable] = None,
        pre_transform: Optional[Callable] = None,
        log: bool = True,
        force_reload: bool = False,
    ) -> None:
        if split not in SPLITS:
            raise ValueError(f"'split' must be one of {sorted(SPLITS)}, got {split!r}")
        self.num_scenes = _check_int("num_scenes", num_scenes, 1)
        self.seed = _check_int("seed", seed, 0)
        self.protocol = SceneProtocol(
            history_seconds=history_seconds,
            history_dt=history_dt,
            future_seconds=future_seconds,
            future_dt=future_dt,
            warmup_seconds=warmup_seconds,
            scenes_per_map=_check_int("scenes_per_map", scenes_per_map, 1),
            scene_interval=scene_interval,
            scene_radius=scene_radius,
        )
        self.map_config = map_config or HighwayMapConfig()
        self.traffic_config = traffic_config or TrafficConfig()
        if not isinstance(self.map_config, HighwayMapConfig):
            raise TypeError(f"'map_config' must be a HighwayMapConfig, got {type(map_config).__name__}")
        if not isinstance(self.traffic_config, TrafficConfig):
            raise TypeError(f"'traffic_config' must be a TrafficConfig, got {type(traffic_config).__name__}")
        self.map_config.validate()
        self.traffic_config.validate()
        self.protocol.steps(self.traffic_config.dt)  # validates the protocol
        self.lane_spacing = check_positive("lane_spacing", lane_spacing)
        self.scene_kwargs = dict(scene_kwargs or {})
        self._graph_settings = scene_graph_settings({"spacing": self.lane_spacing}, self.scene_kwargs)
        if num_workers is None:
            num_workers = min(os.cpu_count() or 1, self.num_scenes // SCENES_PER_WORKER)
            num_workers = 0 if num_workers < 2 else num_workers
        num_workers = _check_int("num_workers", num_workers, 0)
        self.num_maps = -(-self.num_scenes // self.protocol.scenes_per_map)
        if maps_per_batch is None:
            maps_per_batch = max(1, min(MAX_MAPS_PER_BATCH, -(-self.num_maps // max(1, num_workers))))
        self.maps_per_batch = _check_int("maps_per_batch", maps_per_batch, 1)
        cache_size = _check_int("cache_size", cache_size, 0)
        super().__init__(
            root, split, transform, pre_transform, None, log, force_reload, None, None, num_workers, cache_size
        )

    # -------------------------------------------------------------------------------- configuration
    def settings(self) -> Dict[str, Any]:
        """Everything the generated scenes depend on (with :meth:`processed_settings`, its hash names the
        processed folder)."""
        return dict(
            # 3: calibrated traffic (congestion, lateral wander, observation noise) and scene_radius
            simulator_version=SIMULATOR_VERSION,
            num_scenes=self.num_scenes,
            seed=self.seed,
            protocol=self.protocol,
            map_config=self.map_config,
            traffic_config=self.traffic_config,
            **self._graph_settings,
        )

    @property
    def raw_file_names(self) -> List[str]:
        return []

    def raw_keys(self) -> List[str]:
        return [f"map_{i:06d}" for i in range(self.num_maps)]

    def item_paths(self, key: str) -> List[str]:
        return []  # generated: made from the settings alone

    def jobs(self, keys: List[str]) -> List[Tuple[Callable, Any, List[str]]]:
        """Batches of ``maps_per_batch`` maps, simulated together."""
        seeds = map_seeds(self.seed, self.split, self.num_maps)
        spm = self.protocol.scenes_per_map
        cfg = dict(
            protocol=self.protocol,
            map_config=self.map_config,
            traffic_config=self.traffic_config,
            lane_spacing=self.lane_spacing,
            scene_kwargs=self.scene_kwargs,
            split=self.split,
        )
        maps = [int(key[len("map_") :]) for key in keys]
        out = []
        for a in range(0, len(maps), self.maps_per_batch):
            batch = maps[a : a + self.maps_per_batch]
            counts = [min(spm, self.num_scenes - i * spm) for i in batch]
            args = (batch, [tuple(int(x) for x in seeds[i]) for i in batch], counts, cfg)
            out.append((_generate_batch, args, keys[a : a + self.maps_per_batch]))
        return out

    # -------------------------------------------------------------------------------- access
    @property
    def stats(self) -> List[Dict[str, float]]:
        """Per-scene statistics in index order: ``num_agents``, ``mean_speed`` (m/s), ``lane_changes``,
        ``merges``, ``exits``, ``branch_choices`` (events of the scene's agents within its window),
        ``agents_changing_lane_in_future``, ``agents_leaving_in_future``."""
        return [s for record in self._records.values() for s in record["stats"]]

    @property
    def seeds(self) -> np.ndarray:
        """``[num_maps, 2]`` uint64 (map seed, traffic key) of this split's maps."""
        return map_seeds(self.seed, self.split, self.num_maps)

    @classmethod
    def splits(
        cls, root: str, train: int = 1000, val: int = 200, test: int = 0, **kwargs: Any
    ) -> Tuple["HighwaySim", ...]:
        """Create the train / val (/ test) splits in one call: returns a tuple of the splits with a
        positive size, in that order. ``kwargs`` go to every split (same ``seed``: the splits still never
        share a map)."""
        sizes = dict(train=train, val=val, test=test)
        for name, n in sizes.items():
            _check_int(name, n, 0)
        if not any(sizes.values()):
            raise ValueError("'train', 'val' and 'test' are all 0: ask for at least one scene")
        return tuple(cls(root, split=name, num_scenes=n, **kwargs) for name, n in sizes.items() if n > 0)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({len(self)}, split={self.split!r}, seed={self.seed})"


def _generate_batch(
    args: Tuple[List[int], List[Tuple[int, int]], List[int], Dict[str, Any]],
) -> List[Tuple[List[HeteroData], Dict[str, Any]]]:
    """Worker job of :class:`HighwaySim`: simulate one batch of maps together; per map, its scenes and
    their statistics."""
    index, seeds, counts, cfg = args
    maps = [generate_highway_map(s, cfg["map_config"]) for s, _ in seeds]
    scenes = simulate_scenes(maps, [k for _, k in seeds], cfg["protocol"], cfg["traffic_config"], counts)
    by_map: Dict[int, list] = {m: [] for m in range(len(maps))}
    for sc in scenes:
        by_map[sc.map_index].append(sc)
    out = []
    for m, i in enumerate(index):
        if len(by_map[m]) != counts[m]:
            raise RuntimeError(
                f"HighwaySim: map {i} (seed {seeds[m][0]}) produced {len(by_map[m])} of "
                f"{counts[m]} scenes (a scene without vehicles); use a larger 'warmup_seconds' "
                f"or 'flow'"
            )
        lane_graph = build_lane_graph(maps[m].to_map_elements(), spacing=cfg["lane_spacing"])
        datas = []
        for sc in by_map[m]:
            data = build_scene_graph(
                lane_graph, sc.tracks, scenario_id=f"{cfg['split']}_{i:06d}_{sc.scene_index}", **cfg["scene_kwargs"]
            )
            data.map_index = i
            datas.append(data)
        out.append((datas, {"stats": [sc.stats for sc in by_map[m]]}))
    return out
