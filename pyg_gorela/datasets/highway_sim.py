"""HighwaySim: the built-in dataset of simulated reactive highway traffic (see ``docs/highway_sim.md``)."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import os.path as osp
from collections import OrderedDict
from contextlib import closing
from dataclasses import asdict
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
import torch
from torch_geometric.data import Dataset, HeteroData

from pyg_gorela.data.lane_graph import build_lane_graph
from pyg_gorela.data.scene_graph import build_scene_graph
from pyg_gorela.datasets.processing import progress as _progress, run_jobs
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


class HighwaySim(Dataset):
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
    afterwards. ``stats`` gives per-scene statistics (agents, speed, lane changes, merges, exits).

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
    """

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
    ) -> None:
        if split not in SPLITS:
            raise ValueError(f"'split' must be one of {sorted(SPLITS)}, got {split!r}")
        self.split = split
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
        if not (isinstance(lane_spacing, (int, float)) and math.isfinite(lane_spacing) and lane_spacing > 0):
            raise ValueError(f"'lane_spacing' must be a finite number > 0, got {lane_spacing!r}")
        self.lane_spacing = float(lane_spacing)
        self.scene_kwargs = dict(scene_kwargs or {})
        self.cache_size = _check_int("cache_size", cache_size, 0)
        if num_workers is None:
            num_workers = min(os.cpu_count() or 1, self.num_scenes // SCENES_PER_WORKER)
            num_workers = 0 if num_workers < 2 else num_workers
        self.num_workers = _check_int("num_workers", num_workers, 0)
        self.num_maps = -(-self.num_scenes // self.protocol.scenes_per_map)
        if maps_per_batch is None:
            maps_per_batch = max(1, min(MAX_MAPS_PER_BATCH, -(-self.num_maps // max(1, self.num_workers))))
        self.maps_per_batch = _check_int("maps_per_batch", maps_per_batch, 1)
        self._cache: "OrderedDict[int, List[HeteroData]]" = OrderedDict()
        super().__init__(osp.expanduser(root), transform, pre_transform, None, log=log)

    # -------------------------------------------------------------------------------- configuration
    def config(self) -> Dict[str, Any]:
        """Everything the generated scenes depend on (its hash names the processed folder)."""
        return dict(
            version=3,  # 3: calibrated traffic (congestion, lateral wander, observation noise), scene_radius
            split=self.split,
            num_scenes=self.num_scenes,
            seed=self.seed,
            protocol=asdict(self.protocol),
            lane_spacing=self.lane_spacing,
            map_config=asdict(self.map_config),
            traffic_config=asdict(self.traffic_config),
            scene_kwargs=self.scene_kwargs,
        )

    @property
    def processed_dir(self) -> str:
        digest = hashlib.sha1(json.dumps(self.config(), sort_keys=True, default=str).encode()).hexdigest()[:10]
        return osp.join(self.root, "processed", f"{self.split}_{digest}")

    @property
    def raw_file_names(self) -> List[str]:
        return []

    @property
    def processed_file_names(self) -> List[str]:
        return ["meta.json"] + [self._map_file(i) for i in range(self.num_maps)]

    def _map_file(self, i: int) -> str:
        return f"map_{i:06d}.pt"

    def download(self) -> None:
        pass

    def _scenes_on(self, i: int) -> int:
        spm = self.protocol.scenes_per_map
        return min(spm, self.num_scenes - i * spm)

    # -------------------------------------------------------------------------------- generation
    def process(self) -> None:
        os.makedirs(self.processed_dir, exist_ok=True)
        seeds = map_seeds(self.seed, self.split, self.num_maps)
        batches = [
            list(range(a, min(a + self.maps_per_batch, self.num_maps)))
            for a in range(0, self.num_maps, self.maps_per_batch)
        ]
        meta_stats: Dict[int, List[Dict[str, float]]] = {}
        jobs = [
            (
                b,
                [tuple(int(x) for x in seeds[i]) for i in b],
                [self._scenes_on(i) for i in b],
                [osp.join(self.processed_dir, self._map_file(i)) for i in b],
                self._job_config(),
            )
            for b in batches
        ]
        bar = _progress(self.num_scenes, f"Generating HighwaySim {self.split}", self.log)
        # Batches finished by an earlier, interrupted run are kept (resume).
        todo = []
        for job in jobs:
            stats_path = osp.join(self.processed_dir, f"stats_{job[0][0]:06d}.json")
            if osp.isfile(stats_path) and all(osp.isfile(p) for p in job[3]):
                with open(stats_path) as f:
                    meta_stats.update({int(k): v for k, v in json.load(f).items()})
                bar.update(sum(job[2]))
            else:
                todo.append(job)
        jobs = todo
        # A crashed or interrupted run keeps the batches it finished (each writes its files atomically).
        with closing(
            run_jobs(_generate_batch, [(str(job[0][0]), job) for job in jobs], self.num_workers, what="HighwaySim")
        ) as results:
            for _, stats, error in results:
                if error is not None:
                    raise error
                meta_stats.update(stats)
                bar.update(sum(len(v) for v in stats.values()))
        bar.close()
        meta = dict(
            config=self.config(),
            map_seeds=seeds.tolist(),
            stats=[s for i in range(self.num_maps) for s in meta_stats[i]],
        )
        tmp = osp.join(self.processed_dir, f"meta.json.tmp{os.getpid()}")
        with open(tmp, "w") as f:
            json.dump(meta, f, default=str)
        os.replace(tmp, osp.join(self.processed_dir, "meta.json"))

    def _job_config(self) -> Dict[str, Any]:
        return dict(
            protocol=self.protocol,
            map_config=self.map_config,
            traffic_config=self.traffic_config,
            lane_spacing=self.lane_spacing,
            scene_kwargs=self.scene_kwargs,
            split=self.split,
            pre_transform=self.pre_transform,
        )

    # -------------------------------------------------------------------------------- access
    def len(self) -> int:
        return self.num_scenes

    def get(self, idx: int) -> HeteroData:
        i, j = divmod(int(idx), self.protocol.scenes_per_map)
        scenes = self._cache.get(i)
        if scenes is None:
            scenes = torch.load(osp.join(self.processed_dir, self._map_file(i)), weights_only=False)
            if self.cache_size:
                self._cache[i] = scenes
                while len(self._cache) > self.cache_size:
                    self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(i)
        # A shallow copy: transforms that set attributes must not change the cached scene.
        return copy.copy(scenes[j])

    @property
    def stats(self) -> List[Dict[str, float]]:
        """Per-scene statistics in index order: ``num_agents``, ``mean_speed`` (m/s), ``lane_changes``,
        ``merges``, ``exits``, ``branch_choices`` (events of the scene's agents within its window),
        ``agents_changing_lane_in_future``, ``agents_leaving_in_future``."""
        with open(osp.join(self.processed_dir, "meta.json")) as f:
            return json.load(f)["stats"]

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
    job: Tuple[List[int], List[Tuple[int, int]], List[int], List[str], Dict[str, Any]],
) -> Dict[int, List[Dict[str, float]]]:
    """Worker: simulate one batch of maps together and write one file per map (atomically)."""
    # small tensors: intra-op threads only add overhead (restored for the caller when run in-process)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _generate(job)
    finally:
        torch.set_num_threads(threads)


def _generate(
    job: Tuple[List[int], List[Tuple[int, int]], List[int], List[str], Dict[str, Any]],
) -> Dict[int, List[Dict[str, float]]]:
    index, seeds, counts, paths, cfg = job
    maps = [generate_highway_map(s, cfg["map_config"]) for s, _ in seeds]
    scenes = simulate_scenes(maps, [k for _, k in seeds], cfg["protocol"], cfg["traffic_config"], counts)
    by_map: Dict[int, list] = {m: [] for m in range(len(maps))}
    for sc in scenes:
        by_map[sc.map_index].append(sc)
    stats: Dict[int, List[Dict[str, float]]] = {}
    for m, (i, path) in enumerate(zip(index, paths)):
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
            if cfg["pre_transform"] is not None:
                data = cfg["pre_transform"](data)
            datas.append(data)
        tmp = f"{path}.tmp{os.getpid()}"
        torch.save(datas, tmp)
        os.replace(tmp, path)
        stats[i] = [sc.stats for sc in by_map[m]]
    stats_path = osp.join(osp.dirname(paths[0]), f"stats_{index[0]:06d}.json")
    with open(f"{stats_path}.tmp{os.getpid()}", "w") as f:
        json.dump(stats, f)
    os.replace(f"{stats_path}.tmp{os.getpid()}", stats_path)
    return stats
