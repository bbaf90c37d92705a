"""From simulated traffic to forecasting scenes: the recording protocol and :class:`AgentTracks` extraction."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

from pyg_gorela.data.tracks import AgentTracks
from pyg_gorela.sim.highway_map import HighwayMap
from pyg_gorela.sim.random import uniform
from pyg_gorela.sim.traffic import Recording, TrafficConfig, TrafficSimulator

# event kinds logged by the simulator
LANE_CHANGE, MANDATORY_CHANGE, MERGE = 10, 11, 12
EXIT, BRANCH = 22, 23


@dataclass
class SceneProtocol:
    r"""When scenes are cut from a simulation run. The paper's HighwaySim protocol is the default: 0.5 s of
    history at 10 Hz, 6 s of future at 2 Hz.

    Args:
        history_seconds (float): Length of the history; ``round(history_seconds / history_dt)`` steps, the
            last one at t = 0. (default: ``0.5``)
        history_dt (float): Seconds between history steps, a multiple of the simulation step. (default: ``0.1``)
        future_seconds (float): Length of the future. (default: ``6.0``)
        future_dt (float): Seconds between future steps, a multiple of the simulation step. (default: ``0.5``)
        warmup_seconds (float): Simulated time before the first scene's t = 0, so that traffic has settled;
            must cover the history. (default: ``20.0``)
        scenes_per_map (int): Scenes cut from one run on one map. (default: ``4``)
        scene_interval (float): Seconds between the t = 0 of consecutive scenes of one map.
            (default: ``6.5``)
        scene_radius (float, optional): A scene holds the vehicles within this distance (m) of its focal
            agent at t = 0, as a recording sees a stretch of road around a vehicle; ``None`` keeps every
            vehicle on the map. (default: ``150.0``)
    """

    history_seconds: float = 0.5
    history_dt: float = 0.1
    future_seconds: float = 6.0
    future_dt: float = 0.5
    warmup_seconds: float = 20.0
    scenes_per_map: int = 4
    scene_interval: float = 6.5
    scene_radius: Optional[float] = 150.0

    def steps(self, sim_dt: float) -> Dict[str, int]:
        """Integer step counts at simulation step ``sim_dt``; raises :class:`ValueError` naming the parameter."""

        def ratio(name: str, value: float, of: float, what: str) -> int:
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"'{name}' must be a finite number > 0, got {value!r}")
            r = value / of
            if abs(r - round(r)) > 1e-6 or round(r) < 1:
                raise ValueError(f"'{name}' ({value}) must be a positive multiple of {what} ({of})")
            return int(round(r))

        hs = ratio("history_dt", self.history_dt, sim_dt, "the simulation step 'dt'")
        fs = ratio("future_dt", self.future_dt, sim_dt, "the simulation step 'dt'")
        th = ratio("history_seconds", self.history_seconds, self.history_dt, "'history_dt'")
        tf = ratio("future_seconds", self.future_seconds, self.future_dt, "'future_dt'")
        if not (math.isfinite(self.warmup_seconds) and self.warmup_seconds >= 0):
            raise ValueError(f"'warmup_seconds' must be finite and >= 0, got {self.warmup_seconds}")
        if self.history_seconds > self.warmup_seconds + 1e-9:
            raise ValueError(
                f"'history_seconds' ({self.history_seconds}) must not exceed the simulated warm-up "
                f"'warmup_seconds' ({self.warmup_seconds})"
            )
        if not (isinstance(self.scenes_per_map, (int, np.integer)) and self.scenes_per_map >= 1):
            raise ValueError(f"'scenes_per_map' must be an integer >= 1, got {self.scenes_per_map!r}")
        iv = ratio("scene_interval", self.scene_interval, sim_dt, "the simulation step 'dt'")
        r = self.scene_radius
        if r is not None and not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise ValueError(f"'scene_radius' must be a finite number > 0 or None, got {r!r}")
        return dict(
            history_stride=hs,
            future_stride=fs,
            num_history=th,
            num_future=tf,
            warmup=int(round(self.warmup_seconds / sim_dt)),
            interval=iv,
        )


@dataclass
class SimScene:
    """One scene: the map index in the batch, the scene's index on that map, its tracks and statistics."""

    map_index: int
    scene_index: int
    tracks: AgentTracks
    stats: Dict[str, float]


def simulate_scenes(
    maps: Sequence[HighwayMap],
    keys: Sequence[int],
    protocol: Optional[SceneProtocol] = None,
    traffic: Optional[TrafficConfig] = None,
    num_scenes: Optional[Sequence[int]] = None,
) -> List[SimScene]:
    r"""Simulate traffic on ``maps`` (all at once) and cut ``protocol.scenes_per_map`` scenes from each.

    Every vehicle on the map at a scene's t = 0 is an agent and is predicted. The focal agent (one per scene,
    for AV2-style metrics) is drawn among agents whose whole future is on the map.

    Args:
        maps (list[HighwayMap]): Maps.
        keys (list[int]): Traffic key of each map (its random seed).
        protocol (SceneProtocol, optional): History / future / warm-up. (default: :obj:`SceneProtocol()`)
        traffic (TrafficConfig, optional): Traffic model. (default: :obj:`TrafficConfig()`)
        num_scenes (list[int], optional): Scenes to keep per map (at most ``scenes_per_map``).
    """
    protocol = protocol or SceneProtocol()
    traffic = traffic or TrafficConfig()
    traffic.validate()
    st = protocol.steps(traffic.dt)
    spm = protocol.scenes_per_map
    current = st["warmup"] + st["interval"] * np.arange(spm)
    last = int(current[-1]) + st["num_future"] * st["future_stride"]
    # only the steps scenes read: their history and future samples
    hist_off = -(st["num_history"] - 1 - np.arange(st["num_history"])) * st["history_stride"]
    fut_off = (np.arange(st["num_future"]) + 1) * st["future_stride"]
    needed = np.unique((current[:, None] + np.concatenate([hist_off, fut_off])[None, :]).reshape(-1))
    sim = TrafficSimulator(maps, keys, traffic)
    rec = sim.run(last, record_steps=needed)
    return extract_scenes(rec, sim, current, st, num_scenes, radius=protocol.scene_radius)


def extract_scenes(
    rec: Recording,
    sim: TrafficSimulator,
    current: np.ndarray,
    st: Dict[str, int],
    num_scenes: Optional[Sequence[int]] = None,
    radius: Optional[float] = None,
) -> List[SimScene]:
    """Cut scenes at steps ``current`` of every map out of a recording (see :func:`simulate_scenes`);
    ``radius``: keep the vehicles within it of the focal agent at t = 0 (every vehicle when ``None``)."""
    tab = rec.table()
    step0 = int(tab["step"].min())
    n_steps = int(tab["step"].max()) - step0 + 1
    vkey = tab["map"] * (1 << 40) + tab["uid"]
    vkeys, vid = np.unique(vkey, return_inverse=True)
    grid = np.full((len(vkeys), n_steps), -1, dtype=np.int64)
    grid[vid, tab["step"] - step0] = np.arange(len(vid))
    hist_off = -(st["num_history"] - 1 - np.arange(st["num_history"])) * st["history_stride"]
    fut_off = (np.arange(st["num_future"]) + 1) * st["future_stride"]
    ev = rec.events
    h_span = (st["num_history"] - 1) * st["history_stride"]
    f_span = st["num_future"] * st["future_stride"]
    out: List[SimScene] = []
    # rows of each cut step ordered by (map, uid), events by map: per scene a slice, not a scan
    at_step, at_step_map = {}, {}
    for c in current:
        rows = np.flatnonzero(tab["step"] == c)
        rows = rows[np.lexsort((tab["uid"][rows], tab["map"][rows]))]
        at_step[int(c)], at_step_map[int(c)] = rows, tab["map"][rows]
    ev = ev[np.argsort(ev[:, 1], kind="stable")]
    ev_bounds = np.searchsorted(ev[:, 1], np.arange(len(sim.maps) + 1))
    for m in range(len(sim.maps)):
        keep = len(current) if num_scenes is None else int(num_scenes[m])
        ev_m = ev[ev_bounds[m] : ev_bounds[m + 1]]
        for j, c in enumerate(current[:keep]):
            rows, row_map = at_step[int(c)], at_step_map[int(c)]
            rows = rows[np.searchsorted(row_map, m) : np.searchsorted(row_map, m, side="right")]
            if len(rows) == 0:
                continue
            v = vid[rows]
            h = grid[v][:, c - step0 + hist_off]
            f = grid[v][:, np.minimum(c - step0 + fut_off, n_steps - 1)]
            hv, fv = h >= 0, f >= 0
            hr, fr = np.maximum(h, 0), np.maximum(f, 0)
            hp = np.stack([tab["x"][hr], tab["y"][hr]], -1)
            hvel = np.stack([tab["vx"][hr], tab["vy"][hr]], -1)
            hyaw = tab["yaw"][hr]
            fp = np.stack([tab["x"][fr], tab["y"][fr]], -1)
            hp[~hv], hvel[~hv], hyaw[~hv], fp[~fv] = 0.0, 0.0, 0.0, 0.0
            full = fv.all(1)
            focal = np.zeros(len(rows), bool)
            pick = np.flatnonzero(full) if full.any() else np.arange(len(rows))
            focal[pick[int(uniform(sim.keys[m], j, 99) * len(pick))]] = True
            if radius is not None:
                near = np.hypot(*(hp[:, -1] - hp[focal][0, -1]).T) <= radius
                rows, hv, fv, hp, hvel, hyaw, fp, focal = (a[near] for a in (rows, hv, fv, hp, hvel, hyaw, fp, focal))
            uids = tab["uid"][rows]
            tracks = AgentTracks(
                track_ids=[str(u) for u in uids],
                object_type=tab["type"][rows].astype(np.int64),
                history_position=hp,
                history_yaw=hyaw,
                history_velocity=hvel,
                history_observed=hv,
                size=np.stack([tab["length"][rows], tab["width"][rows]], -1),
                predict=np.ones(len(rows), bool),
                history_dt=st["history_stride"] * sim.cfg.dt,
                future_position=fp,
                future_valid=fv,
                future_dt=st["future_stride"] * sim.cfg.dt,
                focal=focal,
            )
            # window statistics: events of this scene's agents between its first and last step
            sel = (ev_m[:, 0] >= c - h_span) & (ev_m[:, 0] < c + f_span) & np.isin(ev_m[:, 2], uids)
            e = ev_m[sel]
            fut = e[:, 0] >= c
            stats = dict(
                num_agents=int(len(rows)),
                mean_speed=float(tab["v"][rows].mean()),
                lane_changes=int(np.isin(e[:, 3], (LANE_CHANGE, MANDATORY_CHANGE, MERGE)).sum()),
                merges=int((e[:, 3] == MERGE).sum()),
                exits=int((e[:, 3] == EXIT).sum()),
                branch_choices=int((e[:, 3] == BRANCH).sum()),
                agents_changing_lane_in_future=int(
                    len(np.unique(e[fut & np.isin(e[:, 3], (LANE_CHANGE, MANDATORY_CHANGE, MERGE)), 2]))
                ),
                agents_leaving_in_future=int((~fv[:, -1]).sum()),
            )
            out.append(SimScene(map_index=m, scene_index=j, tracks=tracks, stats=stats))
    return out
