r"""Vectorised reactive highway traffic: IDM car following and MOBIL lane changes on :class:`HighwayMap` s.

Every vehicle lives in the curvilinear frame of its road: arc length ``s`` along the road's reference,
lateral offset ``d``, speed ``v`` along its path. One step (``dt = 0.1`` s) for all vehicles of all maps:

1. *Leaders.* Each vehicle is an entry ``(lane slot, s)``; a vehicle changing lanes is an entry in both
   lanes, and vehicles near a road's ends are copied into the predecessor / successor lane slot, shifted by
   the road length. One sort of all entries by ``lane * K + s`` then answers every "who is ahead / behind
   me in lane l" query with :func:`numpy.searchsorted`.
2. *IDM* (Treiber et al. 2000) with per-driver desired speed, time headway, minimum gap, acceleration and
   comfortable deceleration. Slots that end (acceleration lanes) act as a standing obstacle at their end.
   Cooperative drivers also follow a merging vehicle in the acceleration lane beside them, gently.
3. *MOBIL* (Kesting et al. 2007) with politeness, threshold and a keep-right bias, evaluated for left
   changes on even steps and right changes on odd steps (two vehicles never claim one gap from both sides).
   Lane changes are *mandatory* when the current slot does not lead where the driver's route goes (the
   ramp or branch it chose, or the end of an acceleration lane): then only the safety criterion applies.
   A started change is a smooth quintic lateral motion over the driver's 2.5-6 s (slower when crawling).
4. Ballistic integration, road transitions (a slot has at most one successor), removal at the map's exits,
   and Poisson arrivals at every entry slot when there is room.

All random numbers are counter-based (:mod:`pyg_gorela.sim.random`), keyed by the map's key, the vehicle
and the step, so a map's traffic does not depend on which other maps it is simulated with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from pyg_gorela.data.tracks import OBJECT_TYPES
from pyg_gorela.sim.highway_map import HighwayMap
from pyg_gorela.sim.random import normal, uniform

_KEY = 1.0e5  # lane stride of the sort key; |s| of any entry stays far below it
_KOFF = 2.0e4  # s offset so that copies with negative s keep their lane's key range
_FREE = 1.0e4  # gap used when nobody is ahead
#: Metres a vehicle drives on past a congested map's through exit, in the downstream jam, before it leaves.
EXIT_RUN = 150.0

VEHICLE = OBJECT_TYPES.index("vehicle")
BUS = OBJECT_TYPES.index("bus")
MOTORCYCLIST = OBJECT_TYPES.index("motorcyclist")

# Random streams: one integer per purpose so no two draws coincide.
_S_TYPE, _S_PARAM, _S_ROUTE, _S_LC, _S_SPAWN, _S_INIT, _S_COOL, _S_WAVE, _S_WANDER, _S_NOISE = range(1, 11)


@dataclass
class TrafficConfig:
    r"""Parameters of the traffic model. Ranges ``(low, high)`` are sampled per map or per driver.

    Args:
        dt (float): Simulation step in seconds. (default: ``0.1``)
        flow (tuple[float, float]): Arrivals per second and entry lane of the main road, per map.
            (default: ``(0.12, 0.35)``)
        ramp_flow (tuple[float, float]): Arrivals per second on an on-ramp, per map. (default: ``(0.08, 0.25)``)
        exit_probability (tuple[float, float]): Chance that a driver takes a given off-ramp, per map.
            (default: ``(0.15, 0.45)``)
        fork_probability (tuple[float, float]): Chance that a driver takes a fork's right branch, per map.
            (default: ``(0.3, 0.7)``)
        type_mix (tuple[float, float, float]): Fractions of trucks/buses, motorcycles and vans among
            arrivals; the rest are cars. (default: ``(0.1, 0.05, 0.1)``)
        lane_change_rate (float): Per-evaluation chance (evaluations every 0.2 s per direction) of starting
            a beneficial discretionary change: the timing of lane changes is random. (default: ``1.0``)
        max_speed (float): Physical speed cap in m/s. (default: ``45.0``)
        max_decel (float): Physical braking cap in m/s^2. (default: ``8.0``)
        congestion_share (float): Share of maps whose traffic leaves into congestion: the road beyond
            the map's downstream ends is jammed, a phantom leader at each end drives at the downstream
            speed, and the queue behind it (with its stop-and-go waves) fills the map. The other maps are
            free flow. (default: ``0.9``)
        downstream_speed (tuple[float, float]): Mean speed (m/s) of the downstream traffic of a
            congested map. (default: ``(9.0, 17.0)``)
        downstream_wave (tuple[float, float]): Amplitude of the downstream speed's oscillation, as a
            fraction of its mean (a stop-and-go wave when above 1: the phantom leader stops).
            (default: ``(0.05, 0.3)``)
        wave_period (tuple[float, float]): Period (s) of that oscillation. (default: ``(40.0, 120.0)``)
        congested_flow (tuple[float, float]): Arrivals per second and entry lane of a congested map's
            main road (more than the jam lets through, so the queue holds). (default: ``(0.5, 0.8)``)
        lateral_bias (float): Largest offset (m) of a driver's preferred path from the lane centre, drawn
            per driver. (default: ``0.5``)
        lateral_wander (tuple[float, float]): Amplitude (m) of a driver's slow weave around that path,
            a sinusoid over the distance driven. Bias and weave are scaled down so that the vehicle's box
            stays inside its lane. (default: ``(0.1, 0.6)``)
        wander_wavelength (tuple[float, float]): Distance (m) driven per period of the weave.
            (default: ``(150.0, 600.0)``)
        position_noise (tuple[float, float]): Standard deviation (m) of the white noise on each recorded
            position, drawn per driver: the observation noise of a recording, not the vehicle's motion.
            (default: ``(0.0, 0.01)``)
        heading_noise (tuple[float, float]): The same for the recorded heading (rad; the recorded velocity
            turns with it), drawn skewed toward
            its low end (``low + (high - low) * u^3``): most tracks are steady, a few are jittery.
            (default: ``(0.0, 0.02)``)

    :meth:`free_flow` gives the traffic without congestion and lateral wander: every driver on its lane
    centre, every map in free flow, no observation noise.
    """

    dt: float = 0.1
    flow: Tuple[float, float] = (0.12, 0.35)
    ramp_flow: Tuple[float, float] = (0.08, 0.25)
    exit_probability: Tuple[float, float] = (0.15, 0.45)
    fork_probability: Tuple[float, float] = (0.3, 0.7)
    type_mix: Tuple[float, float, float] = (0.1, 0.05, 0.1)
    lane_change_rate: float = 1.0
    max_speed: float = 45.0
    max_decel: float = 8.0
    congestion_share: float = 0.9
    downstream_speed: Tuple[float, float] = (9.0, 17.0)
    downstream_wave: Tuple[float, float] = (0.05, 0.3)
    wave_period: Tuple[float, float] = (40.0, 120.0)
    congested_flow: Tuple[float, float] = (0.5, 0.8)
    lateral_bias: float = 0.5
    lateral_wander: Tuple[float, float] = (0.1, 0.6)
    wander_wavelength: Tuple[float, float] = (150.0, 600.0)
    position_noise: Tuple[float, float] = (0.0, 0.01)
    heading_noise: Tuple[float, float] = (0.0, 0.02)

    @classmethod
    def free_flow(cls, **overrides) -> "TrafficConfig":
        """Free-flow traffic on the lane centres: no congested map, no lateral bias or wander (the traffic
        of HighwaySim 1)."""
        base = dict(
            congestion_share=0.0,
            lateral_bias=0.0,
            lateral_wander=(0.0, 0.0),
            position_noise=(0.0, 0.0),
            heading_noise=(0.0, 0.0),
        )
        base.update(overrides)
        return cls(**base)

    def validate(self) -> None:
        """Raise :class:`ValueError` naming the first invalid parameter."""
        if not (math.isfinite(self.dt) and 0 < self.dt <= 0.5):
            raise ValueError(f"'dt' must be in (0, 0.5] seconds, got {self.dt}")
        for name in ("flow", "ramp_flow", "exit_probability", "fork_probability"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi) or (name.endswith("probability") and hi > 1):
                raise ValueError(
                    f"'{name}' must be a range 0 <= low <= high"
                    f"{' <= 1' if name.endswith('probability') else ''}, got {getattr(self, name)}"
                )
        if len(self.type_mix) != 3 or min(self.type_mix) < 0 or sum(self.type_mix) > 1:
            raise ValueError(f"'type_mix' must be 3 fractions >= 0 summing to <= 1, got {self.type_mix}")
        if not 0 < self.lane_change_rate <= 1:
            raise ValueError(f"'lane_change_rate' must be in (0, 1], got {self.lane_change_rate}")
        for name in ("max_speed", "max_decel"):
            if not getattr(self, name) > 0:
                raise ValueError(f"'{name}' must be > 0, got {getattr(self, name)}")
        if not 0 <= self.congestion_share <= 1:
            raise ValueError(f"'congestion_share' must be in [0, 1], got {self.congestion_share}")
        if not (math.isfinite(self.lateral_bias) and self.lateral_bias >= 0):
            raise ValueError(f"'lateral_bias' must be >= 0 metres, got {self.lateral_bias}")
        for name, positive in (
            ("downstream_speed", False),
            ("downstream_wave", False),
            ("wave_period", True),
            ("congested_flow", False),
            ("lateral_wander", False),
            ("wander_wavelength", True),
            ("position_noise", False),
            ("heading_noise", False),
        ):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi) or (positive and lo <= 0):
                raise ValueError(
                    f"'{name}' must be a range {'0 < ' if positive else '0 <= '}low <= high, got {getattr(self, name)}"
                )


def _quintic(t: np.ndarray) -> np.ndarray:
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def _quintic_rate(t: np.ndarray) -> np.ndarray:
    return 30.0 * t * t * (1.0 - t) ** 2


class Network:
    r"""The roads and lane slots of several maps compiled into flat arrays (global ids)."""

    def __init__(self, maps: Sequence[HighwayMap]):
        road_rows, ls_rows = [], []
        xy, heading, kappa = [], [], []
        sample_off = 0
        self.map_road_base = []
        self.map_ls_base = []
        for m, hmap in enumerate(maps):
            road_base = len(road_rows)
            self.map_road_base.append(road_base)
            self.map_ls_base.append(len(ls_rows))
            slot_base = {}
            n = len(ls_rows)
            for road in hmap.roads:
                slot_base[road.id] = n
                n += road.num_slots
            kind_code = {"main": 0, "on_ramp": 1, "off_ramp": 2, "branch": 3}
            for road in hmap.roads:
                g = road_base + road.id
                road_rows.append(
                    (
                        m,
                        road.length,
                        road.width,
                        road.speed_limit,
                        kind_code[road.kind],
                        sample_off,
                        len(road.ref.xy),
                        road.ref.ds,
                        road.id,
                    )
                )
                xy.append(road.ref.xy)
                heading.append(road.ref.heading)
                kappa.append(road.ref.curvature)
                sample_off += len(road.ref.xy)
                for k in range(road.num_slots):
                    succ = -1
                    if road.succ_road[k] >= 0:
                        succ = slot_base[int(road.succ_road[k])] + int(road.succ_slot[k])
                    ls_rows.append(
                        (
                            g,
                            k,
                            float(road.slot_center(k)),
                            road.slot_start[k],
                            road.slot_end[k],
                            succ,
                            slot_base[road.id] + k - 1 if k > 0 else -1,
                            slot_base[road.id] + k + 1 if k + 1 < road.num_slots else -1,
                        )
                    )
        r = np.array(road_rows, dtype=np.float64)
        self.road_map = r[:, 0].astype(np.int64)
        self.road_len = r[:, 1]
        self.road_width = r[:, 2]
        self.road_vlim = r[:, 3]
        self.road_kind = r[:, 4].astype(np.int64)
        self.road_off = r[:, 5].astype(np.int64)
        self.road_nsamp = r[:, 6].astype(np.int64)
        self.road_ds = r[:, 7]
        self.road_local = r[:, 8].astype(np.int64)
        self.ref_xy = np.concatenate(xy)
        self.ref_heading = np.concatenate(heading)
        self.ref_kappa = np.concatenate(kappa)
        ls = np.array(ls_rows, dtype=np.float64)
        self.ls_road = ls[:, 0].astype(np.int64)
        self.ls_k = ls[:, 1].astype(np.int64)
        self.ls_center = ls[:, 2]
        self.ls_start = ls[:, 3]
        self.ls_end = ls[:, 4]
        self.ls_succ = ls[:, 5].astype(np.int64)
        self.ls_left = ls[:, 6].astype(np.int64)
        self.ls_right = ls[:, 7].astype(np.int64)
        L = len(self.ls_road)
        self.ls_pred = np.full(L, -1, dtype=np.int64)
        has = self.ls_succ >= 0
        self.ls_pred[self.ls_succ[has]] = np.nonzero(has)[0]
        road_end = self.road_len[self.ls_road]
        self.ls_dead_end = self.ls_end < road_end - 1e-6
        self.ls_terminal = (~self.ls_dead_end) & (self.ls_succ < 0)
        self.ls_succ_road = np.where(has, self.ls_road[np.maximum(self.ls_succ, 0)], -1)
        # Diverging roads: two distinct successor roads. Option 1 is the ramp / right branch.
        R = len(self.road_len)
        self.road_opt = np.full((R, 2), -1, dtype=np.int64)
        for g in range(R):
            succ = np.unique(self.ls_succ_road[(self.ls_road == g) & has & ~self.ls_dead_end])
            if len(succ) == 2:
                kinds = self.road_kind[succ]
                # the off-ramp, or the branch taking the higher slots, is option 1
                hi_slot = [self.ls_k[(self.ls_road == g) & (self.ls_succ_road == s_)].max() for s_ in succ]
                order = np.argsort(np.where(kinds == 2, 10, 0) + np.array(hi_slot))
                self.road_opt[g] = succ[order]
        # ok[l, c]: slot l leads where choice c (0: stay, 1: ramp/right branch) goes.
        opt = self.road_opt[self.ls_road]
        diverging = opt[:, 0] >= 0
        self.ls_ok = np.zeros((L, 2), dtype=bool)
        for c in range(2):
            self.ls_ok[:, c] = ~self.ls_dead_end & (~diverging | (self.ls_succ_road == opt[:, c]))
        # Mandatory direction: toward the nearest ok slot of the same road (-1 left, +1 right, 0 ok).
        self.ls_mand = np.zeros((L, 2), dtype=np.int64)
        for l in range(L):
            same = np.nonzero(self.ls_road == self.ls_road[l])[0]
            for c in range(2):
                if self.ls_ok[l, c]:
                    continue
                good = same[self.ls_ok[same, c]]
                if len(good):
                    dk = self.ls_k[good] - self.ls_k[l]
                    self.ls_mand[l, c] = int(np.sign(dk[np.argmin(np.abs(dk) + 0.1 * (dk < 0))]))
        # Where a change between l and its left/right neighbour must be finished by.
        self.ls_lc_end = np.zeros((L, 2))
        for side, nb in enumerate((self.ls_left, self.ls_right)):
            ok = nb >= 0
            other = np.maximum(nb, 0)
            end = np.minimum(self.ls_end, self.ls_end[other])
            both_through = (~self.ls_dead_end) & (~self.ls_dead_end[other])
            same_next = self.ls_succ_road == self.ls_succ_road[other]
            end = np.where(both_through & same_next, np.inf, end)
            self.ls_lc_end[:, side] = np.where(ok, end, -np.inf)
        self.entries = np.nonzero(
            (self.ls_pred < 0)
            & (self.ls_start <= 0)
            & np.isin(self.road_kind[self.ls_road], (0, 1))
            & (self.road_local[self.ls_road] == self._first_main_or_ramp())
        )[0]

    def _first_main_or_ramp(self) -> np.ndarray:
        """Local road id per lane slot of roads vehicles may enter on: the first main road (local id 0)
        and every on-ramp (its own id)."""
        road = self.ls_road
        return np.where(self.road_kind[road] == 1, self.road_local[road], 0)

    def heading(self, road: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Reference heading ``[V]`` at ``(road, s)``, linear between samples (exact on arcs), extrapolated
        past the road's end along its last heading."""
        t = np.clip(s / self.road_ds[road], 0.0, self.road_nsamp[road] - 1.0)
        i = np.minimum(t.astype(np.int64), self.road_nsamp[road] - 2)
        f = t - i
        j = self.road_off[road] + i
        return self.ref_heading[j] * (1 - f) + self.ref_heading[j + 1] * f

    def sample(self, road: np.ndarray, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reference point ``[V, 2]``, heading ``[V]``, curvature ``[V]`` and sample index at ``(road, s)``."""
        t = np.clip(s / self.road_ds[road], 0.0, self.road_nsamp[road] - 1.0)
        i = np.minimum(t.astype(np.int64), self.road_nsamp[road] - 2)
        f = t - i
        j = self.road_off[road] + i
        p = self.ref_xy[j] * (1 - f)[:, None] + self.ref_xy[j + 1] * f[:, None]
        th = self.ref_heading[j] * (1 - f) + self.ref_heading[j + 1] * f
        return p, th, self.ref_kappa[j], j


_REORDER_EVERY = 10  # steps between re-sorts of the vehicle storage (see TrafficSimulator._sort_vehicles)
_STATE = (
    "map",
    "uid",
    "type",
    "length",
    "width",
    "road",
    "ls",
    "s",
    "d",
    "v",
    "a",
    "v0",
    "T",
    "s0",
    "amax",
    "b",
    "p",
    "dath",
    "bias",
    "lc_T",
    "coop",
    "changing",
    "lc_to",
    "lc_tau",
    "d0",
    "d1",
    "cool",
    "mand_lc",
    "spawn_step",
    "odo",
    "w_bias",
    "w_amp",
    "w_k",
    "w_phase",
    "n_xy",
    "n_yaw",
)


class TrafficSimulator:
    r"""Simulates the traffic of several maps at once, vectorised over all their vehicles.

    Args:
        maps (list[HighwayMap]): The maps.
        keys (list[int]): One integer key per map (its traffic's random seed).
        config (TrafficConfig, optional): Model parameters. (default: :obj:`TrafficConfig()`)
    """

    def __init__(self, maps: Sequence[HighwayMap], keys: Sequence[int], config: Optional[TrafficConfig] = None):
        if len(maps) != len(keys):
            raise ValueError(f"'keys' must have one key per map, got {len(keys)} keys for {len(maps)} maps")
        self.cfg = config or TrafficConfig()
        self.cfg.validate()
        self.maps = list(maps)
        self.net = Network(self.maps)
        self.keys = np.array([int(k) % (2**63) for k in keys], dtype=np.int64)
        self.step_index = 0
        net, cfg = self.net, self.cfg
        # Congested maps: the traffic beyond the downstream ends drives at v_c (1 + A sin(2 pi t / P + phi)).
        wave = uniform(self.keys[:, None], np.arange(6)[None, :], _S_WAVE)
        self.congested = wave[:, 0] < cfg.congestion_share
        lo, hi = cfg.downstream_speed
        self.down_speed = lo + (hi - lo) * wave[:, 1]
        lo, hi = cfg.downstream_wave
        self.down_amp = lo + (hi - lo) * wave[:, 2]
        lo, hi = cfg.wave_period
        self.down_omega = 2.0 * np.pi / (lo + (hi - lo) * wave[:, 3])
        self.down_phase = 2.0 * np.pi * wave[:, 4]
        # ... and the traffic that arrives from upstream is in the jam too: it enters no faster than this.
        self.up_speed = np.where(self.congested, self.down_speed * (1.0 + 0.3 * wave[:, 5]), np.inf)
        # Through exits of congested maps lead into the jam: vehicles are kept for EXIT_RUN metres past the
        # end, driving at the downstream speed, so that the traffic behind them queues (not recorded there).
        self.exit_jam = net.ls_terminal & (net.road_kind[net.ls_road] != 2) & self.congested[net.road_map[net.ls_road]]
        # Lanes of one jam move at different speeds (+-20 %), which gives drivers a reason to change lanes.
        slot_local = np.arange(len(net.ls_road)) - np.asarray(net.map_ls_base)[net.road_map[net.ls_road]]
        self.exit_lane_factor = 0.8 + 0.4 * uniform(self.keys[net.road_map[net.ls_road]], slot_local, 7, _S_WAVE)
        lo, hi = cfg.flow
        u = uniform(self.keys, 0, _S_SPAWN)
        map_flow = np.where(
            self.congested,
            cfg.congested_flow[0] + (cfg.congested_flow[1] - cfg.congested_flow[0]) * u,
            lo + (hi - lo) * u,
        )
        lo, hi = cfg.ramp_flow
        map_ramp_flow = lo + (hi - lo) * uniform(self.keys, 1, _S_SPAWN)
        ent_map = net.road_map[net.ls_road[net.entries]]
        self.entry_rate = np.where(
            net.road_kind[net.ls_road[net.entries]] == 1, map_ramp_flow[ent_map], map_flow[ent_map]
        )
        self.entry_local = net.entries - np.asarray(net.map_ls_base)[ent_map]
        self.pending = np.zeros(len(net.entries), np.int64)
        # Route probabilities per diverging road.
        lo, hi = cfg.exit_probability
        p_exit = lo + (hi - lo) * uniform(self.keys[net.road_map], net.road_local, 2, _S_ROUTE)
        lo, hi = cfg.fork_probability
        p_fork = lo + (hi - lo) * uniform(self.keys[net.road_map], net.road_local, 3, _S_ROUTE)
        opt1 = np.maximum(net.road_opt[:, 1], 0)
        self.road_p = np.where(net.road_opt[:, 1] < 0, 0.0, np.where(net.road_kind[opt1] == 2, p_exit, p_fork))
        self.events: List[Tuple[int, int, int, int, int]] = []  # (step, map, uid, kind, value)
        self._init_vehicles(map_flow, map_ramp_flow)

    # ------------------------------------------------------------------------------------ drivers
    def _new_drivers(self, map_idx: np.ndarray, uid: np.ndarray, vlim: np.ndarray) -> Dict[str, np.ndarray]:
        cfg = self.cfg
        # all 14 draws of a driver in one call: column i is draw i
        draws = uniform(self.keys[map_idx][:, None], uid[:, None], np.arange(14)[None, :], _S_PARAM)

        def u(i: int) -> np.ndarray:
            return draws[:, i]

        ut = u(0)
        f_truck, f_moto, f_van = cfg.type_mix
        truck = ut < f_truck
        moto = (ut >= f_truck) & (ut < f_truck + f_moto)
        van = (ut >= f_truck + f_moto) & (ut < f_truck + f_moto + f_van)
        typ = np.where(truck, BUS, np.where(moto, MOTORCYCLIST, VEHICLE))
        length = np.where(
            truck,
            10.0 + 6.0 * u(1),
            np.where(moto, 2.0 + 0.3 * u(1), np.where(van, 5.0 + 0.6 * u(1), 4.2 + 0.7 * u(1))),
        )
        width = np.where(
            truck,
            2.5 + 0.1 * u(2),
            np.where(moto, 0.8 + 0.1 * u(2), np.where(van, 2.0 + 0.1 * u(2), 1.75 + 0.25 * u(2))),
        )
        vfac = 0.85 + 0.35 * u(3)
        v0 = np.where(truck, np.minimum(vlim * vfac, 23.0 + 3.0 * u(4)), vlim * np.where(moto, vfac + 0.1, vfac))
        return dict(
            type=typ,
            length=length,
            width=width,
            v0=v0,
            T=np.where(truck, 1.2 + 0.6 * u(5), np.where(moto, 0.7 + 0.6 * u(5), 0.8 + 0.8 * u(5))),
            s0=np.where(truck, 2.5 + 1.0 * u(6), 1.5 + 1.5 * u(6)),
            amax=np.where(truck, 0.7 + 0.5 * u(7), np.where(moto, 2.0 + 1.0 * u(7), 1.0 + 1.0 * u(7))),
            b=np.where(truck, 1.5 + 0.5 * u(8), 1.5 + 1.0 * u(8)),
            p=np.where(truck, 0.3 + 0.5 * u(9), 0.6 * u(9)),
            dath=0.02 + 0.15 * u(10),
            bias=np.where(truck, 0.3 + 0.3 * u(11), 0.05 + 0.3 * u(11)),
            lc_T=np.where(truck, 4.5 + 1.5 * u(12), np.where(moto, 3.0 + 1.0 * u(12), 3.0 + 2.0 * u(12))),
            coop=u(13) < 0.6,
            **self._new_wander(map_idx, uid),
        )

    def _new_wander(self, map_idx: np.ndarray, uid: np.ndarray) -> Dict[str, np.ndarray]:
        """A driver's preferred lateral offset and slow weave (a stream of its own, so that the other
        draws of a driver are those of the traffic without wander)."""
        cfg = self.cfg
        w = uniform(self.keys[map_idx][:, None], uid[:, None], np.arange(6)[None, :], _S_WANDER)
        lo, hi = cfg.lateral_wander
        wl_lo, wl_hi = cfg.wander_wavelength
        return dict(
            w_bias=cfg.lateral_bias * (2.0 * w[:, 0] - 1.0),
            w_amp=lo + (hi - lo) * w[:, 1],
            w_k=2.0 * np.pi / (wl_lo + (wl_hi - wl_lo) * w[:, 2]),
            w_phase=2.0 * np.pi * w[:, 3],
            n_xy=cfg.position_noise[0] + (cfg.position_noise[1] - cfg.position_noise[0]) * w[:, 4],
            n_yaw=cfg.heading_noise[0] + (cfg.heading_noise[1] - cfg.heading_noise[0]) * w[:, 5] ** 3,
        )

    def _add(self, cols: Dict[str, np.ndarray]) -> None:
        n = len(cols["uid"])
        full = dict(
            a=np.zeros(n),
            changing=np.zeros(n, bool),
            lc_to=np.full(n, -1, np.int64),
            lc_tau=np.zeros(n),
            d0=cols["d"].copy(),
            d1=cols["d"].copy(),
            cool=np.zeros(n),
            mand_lc=np.zeros(n, bool),
            spawn_step=np.full(n, self.step_index, np.int64),
            odo=np.zeros(n),
        )
        full.update(cols)
        if not hasattr(self, "uid"):
            for k in _STATE:
                setattr(self, k, np.asarray(full[k]))
        else:
            for k in _STATE:
                setattr(self, k, np.concatenate([getattr(self, k), np.asarray(full[k]).astype(getattr(self, k).dtype)]))

    def _keep(self, mask: np.ndarray) -> None:
        self._take(np.flatnonzero(mask))  # one nonzero for all the state arrays

    def _take(self, index: np.ndarray) -> None:
        for k in _STATE:
            setattr(self, k, getattr(self, k)[index])

    def _sort_vehicles(self) -> None:
        """Store vehicles in (lane slot, s) order. Nothing depends on the storage order (every draw is
        keyed by map, uid and step); it only keeps the per-step sort of :meth:`_build_entries` on nearly
        sorted keys, which a stable sort (timsort) finishes in a fraction of the time."""
        self._take(np.argsort(self.ls * _KEY + (self.s + _KOFF), kind="stable"))

    def _init_vehicles(self, map_flow: np.ndarray, map_ramp_flow: np.ndarray) -> None:
        """Poisson-spaced vehicles on every slot, at 90 % of the speed limit, ids ``0..`` per map."""
        net = self.net
        # every eligible slot at once; draws j of slot l are the same pure function of (map, slot, j)
        l = np.flatnonzero((net.road_kind[net.ls_road] != 2) & ~net.ls_dead_end)
        g = net.ls_road[l]
        m = net.road_map[g]
        v = 0.9 * net.road_vlim[g]
        q = np.where(net.road_kind[g] == 1, map_ramp_flow[m], map_flow[m])
        mean_gap = v / np.maximum(0.8 * q, 1e-3)  # spawning loses ~20 % of arrivals to the room check
        min_gap = 15.0 + 1.2 * v
        # Congested maps start in their jam: at the downstream speed, spaced (centre to centre) about a car
        # length plus the equilibrium gap of a typical driver, s0 + v T.
        jam = self.congested[m] & (net.road_kind[g] != 1)
        v = np.where(jam, np.minimum(v, self.down_speed[m] + 1.0), v)
        min_gap = np.where(jam, 6.5 + 1.2 * v, min_gap)
        extra = np.where(jam, 3.0, np.maximum(mean_gap - min_gap, 10.0))
        count = (net.ls_end[l] / np.where(jam, 6.0, 20.0)).astype(np.int64) + 1
        local = l - np.asarray(net.map_ls_base)[m]  # per-map slot index: draws must not depend on the batch
        j = np.arange(int(count.max()) if len(l) else 0)
        gaps = (
            min_gap[:, None]
            - np.log1p(-uniform(self.keys[m][:, None], local[:, None], j[None, :], _S_INIT)) * extra[:, None]
        )
        # row-wise cumsum: the same sequential sums per slot as one slot at a time (padding comes after)
        s = (
            net.ls_start[l][:, None]
            + 10.0
            + np.cumsum(gaps, axis=1)
            - (gaps[:, 0] * uniform(self.keys[m], local, -1, _S_INIT))[:, None]
        )
        ok = (j[None, :] < count[:, None]) & (s < (net.ls_end[l] - 20.0)[:, None])
        slot, _ = np.nonzero(ok)
        m, l, s, v = m[slot].astype(np.int64), l[slot].astype(np.int64), s[ok], v[slot]
        # ids 0.. within each map, in slot order
        order = np.lexsort((s, l, m))
        m, l, s, v = m[order], l[order], s[order], v[order]
        first = np.searchsorted(m, m)
        uid = np.arange(len(m)) - first
        g = net.ls_road[l]
        drv = self._new_drivers(m, uid, net.road_vlim[g])
        v = np.minimum(v, drv["v0"])
        self._add(dict(map=m, uid=uid.astype(np.int64), road=g, ls=l, s=s, d=net.ls_center[l], v=v, **drv))
        # Pull back initial vehicles that would overlap with their predecessor (long trucks).
        self._fix_initial_overlaps()

    def _fix_initial_overlaps(self) -> None:
        for _ in range(20):
            key = self.ls * _KEY + self.s + _KOFF
            order = np.argsort(key, kind="stable")
            ls, s, L = self.ls[order], self.s[order], self.length[order]
            same = ls[1:] == ls[:-1]
            gap = s[1:] - s[:-1] - 0.5 * (L[1:] + L[:-1])
            bad = same & (gap < 2.0)
            if not bad.any():
                return
            drop = np.ones(len(order), bool)
            drop[order[:-1][bad]] = False
            self._keep(drop)

    # ------------------------------------------------------------------------------------ physics
    def _idm(self, i: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, v: Optional[np.ndarray] = None) -> np.ndarray:
        """IDM acceleration of drivers ``i`` (at speed ``v``, default their own) behind a leader at ``gap``."""
        v = self.v[i] if v is None else v
        v0 = np.maximum(np.minimum(self.v0[i], self._v0_cap[i]), 0.1)
        amax, b = self.amax[i], self.b[i]
        free = np.maximum(amax * (1.0 - (v / v0) ** 4), -b)
        s_star = self.s0[i] + np.maximum(0.0, v * self.T[i] + v * (v - v_lead) / (2.0 * np.sqrt(amax * b)))
        inter = amax * (s_star / np.maximum(gap, 0.1)) ** 2
        return np.where(gap >= _FREE * 0.5, free, free - inter)

    def _build_entries(self) -> None:
        net = self.net
        V = len(self.uid)
        idx = np.arange(V)
        ent_v = [idx, idx[self.changing]]
        ent_l = [self.ls, self.lc_to[self.changing]]
        ent_s = [self.s, self.s[self.changing]]
        base_v, base_l, base_s = np.concatenate(ent_v), np.concatenate(ent_l), np.concatenate(ent_s)
        road_len = net.road_len[net.ls_road[base_l]]
        pred = net.ls_pred[base_l]
        cp = (pred >= 0) & (base_s < 250.0)
        succ = net.ls_succ[base_l]
        cs = (succ >= 0) & (base_s > road_len - 150.0)
        pl = pred[cp]
        self.e_v = np.concatenate([base_v, base_v[cp], base_v[cs]])
        self.e_l = np.concatenate([base_l, pl, succ[cs]])
        self.e_s = np.concatenate([base_s, base_s[cp] + net.road_len[net.ls_road[pl]], base_s[cs] - road_len[cs]])
        key = self.e_l * _KEY + (self.e_s + _KOFF)
        order = np.argsort(key, kind="stable")
        self.e_key = key[order]
        self.e_v, self.e_l, self.e_s = self.e_v[order], self.e_l[order], self.e_s[order]
        # sorted position of every entry: vehicle v's own entry is v, the target-lane entry of the
        # j-th vehicle changing lanes is V + j
        self.e_pos = np.empty(len(order), dtype=np.int64)
        self.e_pos[order] = np.arange(len(order))

    def _query(self, lane: np.ndarray, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Vehicle ahead and behind position ``s`` in ``lane``: (index or -1, its s in that lane) each.
        A vehicle's own entry at exactly ``(lane, s)`` is skipped."""
        n = len(self.e_key)
        if n == 0:
            z = np.full(len(lane), -1)
            return z, np.zeros(len(lane)), z, np.zeros(len(lane))
        key = lane * _KEY + (s + _KOFF)
        # one binary search: the left insertion point, then step over the entries equal to the key
        # (the querying vehicle's own entry), which is what a second, right-sided search would return
        lo = np.searchsorted(self.e_key, key, side="left")
        hi = self._past_equal(lo.copy(), key)
        return self._neighbours(lane, lo - 1, hi)

    def _query_entries(self, entry: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_query` at the lane and position of the given entries (see :meth:`_build_entries`),
        without a search: their sorted positions are known."""
        pos = self.e_pos[entry]
        key = self.e_key[pos]
        hi = self._past_equal(pos + 1, key)
        # the first of a run of equal keys (rare): where a left-sided search would land
        lo = pos.copy()
        eq = np.flatnonzero((lo > 0) & (self.e_key[np.maximum(lo - 1, 0)] == key))
        while len(eq):
            lo[eq] -= 1
            eq = eq[(lo[eq] > 0) & (self.e_key[np.maximum(lo[eq] - 1, 0)] == key[eq])]
        return self._neighbours(self.e_l[pos], lo - 1, hi)

    def _past_equal(self, hi: np.ndarray, key: np.ndarray) -> np.ndarray:
        """Step ``hi`` over the sorted entries equal to ``key``."""
        n = len(self.e_key)
        eq = np.flatnonzero(self.e_key[np.minimum(hi, n - 1)] == key)
        while len(eq):
            eq = eq[hi[eq] < n]
            hi[eq] += 1
            eq = eq[self.e_key[np.minimum(hi[eq], n - 1)] == key[eq]]
        return hi

    def _neighbours(
        self, lane: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n = len(self.e_key)
        hi_c, lo_c = np.minimum(hi, n - 1), np.maximum(lo, 0)
        e_l = self.e_l
        ok_hi = (hi < n) & (e_l[hi_c] == lane)
        ok_lo = (lo >= 0) & (e_l[lo_c] == lane)
        return (
            np.where(ok_hi, self.e_v[hi_c], -1),
            self.e_s[hi_c],
            np.where(ok_lo, self.e_v[lo_c], -1),
            self.e_s[lo_c],
        )

    def _gap_ahead(self, i: np.ndarray, j: np.ndarray, sj: np.ndarray, s_i: Optional[np.ndarray] = None):
        s_i = self.s[i] if s_i is None else s_i
        has = j >= 0
        jj = np.maximum(j, 0)
        gap = np.where(has, sj - s_i - 0.5 * (self.length[jj] + self.length[i]), _FREE)
        return gap, np.where(has, self.v[jj], 0.0)

    def _accel_in(
        self, i: np.ndarray, lane: np.ndarray, query: Tuple[np.ndarray, ...]
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """IDM acceleration of ``i`` if it were in ``lane`` (leader there and the slot's end, if it ends),
        given ``query`` = :meth:`_query` at ``(lane, s[i])``; also returns the leader index and its gap."""
        net = self.net
        s_i = self.s[i]
        j, sj, _, _ = query
        gap, vl = self._gap_ahead(i, j, sj, s_i)
        acc = self._idm(i, gap, vl)
        dead = net.ls_dead_end[lane]
        if dead.any():
            gap_end = net.ls_end[lane] - s_i - 0.5 * self.length[i]
            acc = np.where(dead, np.minimum(acc, self._idm(i, np.where(dead, gap_end, _FREE), 0.0)), acc)
        return acc, j, gap

    def step(self) -> None:
        """Advance every vehicle by ``dt``."""
        net, cfg = self.net, self.cfg
        V = len(self.uid)
        t = self.step_index * cfg.dt
        self._v_down = np.maximum(
            self.down_speed * (1.0 + self.down_amp * np.sin(self.down_omega * t + self.down_phase)), 0.0
        )
        if V:
            if self.step_index % _REORDER_EVERY == 0:
                self._sort_vehicles()
            past_end = self.exit_jam[self.ls] & (self.s > net.road_len[self.road])
            self._v0_cap = np.where(past_end, self._v_down[self.map] * self.exit_lane_factor[self.ls], np.inf)
            self._build_entries()
            # a slice, not arange(V): the per-driver parameters are then views, not gathered copies
            acc, lead, lead_gap = self._accel_in(slice(None), self.ls, self._query_entries(np.arange(V)))
            ch = np.nonzero(self.changing)[0]
            if len(ch):
                acc2, _, _ = self._accel_in(ch, self.lc_to[ch], self._query_entries(V + np.arange(len(ch))))
                acc[ch] = np.minimum(acc[ch], acc2)
            # Cooperative yielding: follow (gently) a moving merger in the ending slot to the right.
            right = net.ls_right[self.ls]
            coop = np.nonzero(self.coop & (right >= 0) & ~self.changing)[0]
            if len(coop):
                rl = right[coop]
                coop = coop[net.ls_dead_end[rl] & (net.ls_start[rl] <= self.s[coop])]
                if len(coop):
                    j, sj, _, _ = self._query(right[coop], self.s[coop])
                    gap, vl = self._gap_ahead(coop, j, sj)
                    yes = (j >= 0) & (gap > 3.0) & (gap < 60.0) & (vl > 3.0)
                    a_y = np.maximum(self._idm(coop, gap, vl), -2.0)
                    acc[coop] = np.where(yes, np.minimum(acc[coop], a_y), acc[coop])
            acc = np.clip(acc, -cfg.max_decel, None)
            self.a = acc
            self._lane_changes(acc, lead, lead_gap)
            self._integrate(acc)
        self._spawn()
        self.step_index += 1

    def _choice(self, i: np.ndarray) -> np.ndarray:
        """Route choice (0 stay, 1 ramp / right branch) of drivers ``i`` on their current road."""
        road = self.road[i]
        u = uniform(self.keys[self.map[i]], self.uid[i], self.net.road_local[road], _S_ROUTE)
        return (u < self.road_p[road]).astype(np.int64)

    def _lane_changes(self, acc: np.ndarray, lead: np.ndarray, lead_gap: np.ndarray) -> None:
        net, cfg = self.net, self.cfg
        direction = -1 if self.step_index % 2 == 0 else 1
        side = 0 if direction < 0 else 1
        nb = net.ls_left if direction < 0 else net.ls_right
        cand = np.nonzero(~self.changing & (self.cool <= 0.0) & (nb[self.ls] >= 0))[0]
        if len(cand) == 0:
            return
        tgt = nb[self.ls[cand]]
        s = self.s[cand]
        v = self.v[cand]
        need = s + np.maximum(v, 5.0) * self.lc_T[cand] * 1.1 + 10.0
        geo = (net.ls_start[tgt] <= s - 0.5 * self.length[cand]) & (need < net.ls_lc_end[self.ls[cand], side])
        cand, tgt, s, v = cand[geo], tgt[geo], s[geo], v[geo]
        if len(cand) == 0:
            return
        c = self._choice(cand)
        cur = self.ls[cand]
        ok_cur = net.ls_ok[cur, c]
        ok_tgt = net.ls_ok[tgt, c]
        mand = ~ok_cur & (net.ls_mand[cur, c] == direction)
        allowed = mand | (ok_cur & ok_tgt)
        cand, tgt, s, v, mand = cand[allowed], tgt[allowed], s[allowed], v[allowed], mand[allowed]
        if len(cand) == 0:
            return
        cur = self.ls[cand]
        in_tgt = self._query(tgt, s)
        a_new, nl, gap_nl = self._accel_in(cand, tgt, in_tgt)
        _, _, nf, s_nf = in_tgt
        has_nf = nf >= 0
        nff = np.maximum(nf, 0)
        gap_nf = np.where(has_nf, s - s_nf - 0.5 * (self.length[cand] + self.length[nff]), _FREE)
        a_nf_new = np.where(has_nf, self._idm(nff, gap_nf, v), 0.0)
        a_nf_cur = np.where(has_nf, acc[nff], 0.0)
        # old follower: behind me in my current lane; afterwards it follows my current leader
        _, _, of, s_of = self._query_entries(cand)
        has_of = of >= 0
        off = np.maximum(of, 0)
        my_lead = lead[cand]
        lg = lead_gap[cand]
        # its new gap: my leader minus its position, less the two half lengths
        gap_of_new = np.where(my_lead >= 0, lg + (s - s_of) + 0.5 * (self.length[cand] - self.length[off]), _FREE)
        a_of_new = np.where(
            has_of, self._idm(off, gap_of_new, np.where(my_lead >= 0, self.v[np.maximum(my_lead, 0)], 0.0)), 0.0
        )
        a_of_cur = np.where(has_of, acc[off], 0.0)
        # Safety: more daring the closer a mandatory change gets to the end of its chance.
        left = np.minimum(net.ls_lc_end[cur, side], net.road_len[self.road[cand]] + 400.0) - s
        urgency = np.clip(1.0 - left / 200.0, 0.0, 1.0) * mand
        b_safe = np.where(mand, 3.5 + 2.5 * urgency, 3.5)
        min_gap = np.where(mand, 1.5, 2.5)
        safe = (gap_nl > min_gap) & (gap_nf > min_gap) & (a_nf_new >= -b_safe) & (a_new >= -b_safe)
        bias = np.where(direction < 0, -self.bias[cand], self.bias[cand])
        incentive = (
            a_new - acc[cand] + self.p[cand] * (a_nf_new - a_nf_cur + a_of_new - a_of_cur) - self.dath[cand] + bias
        )
        u = uniform(self.keys[self.map[cand]], self.uid[cand], self.step_index, _S_LC)
        rate = np.where(mand, 0.7, cfg.lane_change_rate)
        start = safe & (mand | (incentive > 0)) & (u < rate)
        i = cand[start]
        if len(i) == 0:
            return
        self.changing[i] = True
        self.lc_to[i] = tgt[start]
        self.lc_tau[i] = 0.0
        self.d0[i] = self.d[i]
        self.d1[i] = net.ls_center[tgt[start]]
        self.mand_lc[i] = mand[start]
        kind = np.where(net.ls_dead_end[self.ls[i]], 2, np.where(mand[start], 1, 0))  # 2 merge, 1 mandatory
        for row in zip(self.map[i], self.uid[i], kind, np.full(len(i), direction)):
            self.events.append((self.step_index, int(row[0]), int(row[1]), 10 + int(row[2]), int(row[3])))

    def _integrate(self, acc: np.ndarray) -> None:
        net, cfg = self.net, self.cfg
        dt = cfg.dt
        v_new = np.clip(self.v + acc * dt, 0.0, cfg.max_speed)
        stopped = (self.v + acc * dt) < 0
        ds = np.where(stopped, 0.5 * self.v**2 / np.maximum(-acc, 1e-6), 0.5 * (self.v + v_new) * dt)
        # Arc length of the lane at offset d is s - d * heading(s): solve s_new - d * heading(s_new) =
        # s - d * heading(s) + ds by fixed point (d * curvature << 1), exact across curvature changes.
        th0 = net.heading(self.road, self.s)
        s_new = self.s + ds
        for _ in range(2):
            s_new = self.s + ds + self.d * (net.heading(self.road, s_new) - th0)
        self.s = s_new
        self.v = v_new
        self.odo = self.odo + ds
        self.cool = self.cool - dt
        ch = self.changing
        if ch.any():
            rate = dt / self.lc_T[ch] * np.clip(self.v[ch] / 8.0, 0.15, 1.0)
            tau = np.minimum(self.lc_tau[ch] + rate, 1.0)
            self.lc_tau[ch] = tau
            self.d[ch] = self.d0[ch] + (self.d1[ch] - self.d0[ch]) * _quintic(tau)
            done = np.nonzero(ch)[0][tau >= 1.0]
            if len(done):
                self.ls[done] = self.lc_to[done]
                self.d[done] = self.d1[done]
                self.changing[done] = False
                self.lc_to[done] = -1
                self.cool[done] = 2.0 + 3.0 * uniform(
                    self.keys[self.map[done]], self.uid[done], self.step_index, _S_COOL
                )
        # Road transitions.
        over = np.nonzero(self.s >= net.road_len[self.road])[0]
        if len(over):
            succ = net.ls_succ[self.ls[over]]
            run_on = self.exit_jam[self.ls[over]] & (self.s[over] < net.road_len[self.road[over]] + EXIT_RUN)
            gone = over[(succ < 0) & ~run_on]
            move = over[succ >= 0]
            nxt = succ[succ >= 0]
            if len(move):
                shift = net.ls_center[nxt] - net.ls_center[self.ls[move]]
                # The overshoot past the end is lane arc length (the heading is constant there); re-solve it
                # on the next road at the new offset (see the arc-length note above).
                over = self.s[move] - net.road_len[self.road[move]]
                new_road = net.ls_road[nxt]
                d_new = self.d[move] + shift
                th0 = net.heading(new_road, np.zeros(len(move)))
                s_b = over.copy()
                for _ in range(2):
                    s_b = over + d_new * (net.heading(new_road, s_b) - th0)
                self.s[move] = s_b
                self.d[move] += shift
                self.d0[move] += shift
                self.d1[move] += shift
                chm = self.changing[move]
                self.lc_to[move] = np.where(chm, net.ls_succ[np.maximum(self.lc_to[move], 0)], -1)
                self.ls[move] = nxt
                self.road[move] = net.ls_road[nxt]
                kind = net.road_kind[self.road[move]]
                for m, u, k, r in zip(self.map[move], self.uid[move], kind, net.road_local[self.road[move]]):
                    if k in (2, 3):  # took an off-ramp / entered a fork branch
                        self.events.append((self.step_index, int(m), int(u), 20 + int(k), int(r)))
                    elif k == 0:
                        self.events.append((self.step_index, int(m), int(u), 20, int(r)))
            if len(gone):
                keep = np.ones(len(self.uid), bool)
                keep[gone] = False
                self._keep(keep)

    def _spawn(self) -> None:
        """Poisson arrivals at the entry slots, placed only where IDM leaves room behind the last vehicle."""
        net, cfg = self.net, self.cfg
        ent = net.entries
        if len(ent) == 0:
            return
        ent_map = net.road_map[net.ls_road[ent]]
        u = uniform(self.keys[ent_map], self.entry_local, self.step_index, _S_SPAWN)
        # Arrivals queue (up to 3) at their entry until there is room, so the inflow matches the flow.
        self.pending = np.minimum(self.pending + (u < self.entry_rate * cfg.dt), 3)
        want = np.nonzero(self.pending > 0)[0]
        if len(want) == 0:
            return
        lanes = ent[want]
        # The rearmost vehicle of each wanted entry slot (a vehicle changing lanes counts in both).
        slot_of = np.full(len(net.ls_road), -1)
        slot_of[lanes] = np.arange(len(lanes))
        near = self.s < 400.0
        occ_v = np.concatenate([np.nonzero(near)[0], np.nonzero(near & self.changing)[0]])
        occ_l = np.concatenate([self.ls[near], self.lc_to[near & self.changing]])
        hit = slot_of[occ_l] >= 0
        occ_v, occ_g = occ_v[hit], slot_of[occ_l[hit]]
        order = np.lexsort((self.s[occ_v], occ_g))
        occ_v, occ_g = occ_v[order], occ_g[order]
        first = np.ones(len(occ_g), bool)
        first[1:] = occ_g[1:] != occ_g[:-1]
        rear = np.full(len(lanes), -1)
        rear[occ_g[first]] = occ_v[first]
        m = ent_map[want]
        uid = 100000 + self.step_index * 64 + self.entry_local[want]
        g = net.ls_road[lanes]
        drv = self._new_drivers(m, uid, net.road_vlim[g])
        has = rear >= 0
        jj = np.maximum(rear, 0)
        safe_len = self.length[jj] if len(self.uid) else np.zeros(len(lanes))
        v_lead = np.where(has, self.v[jj] if len(self.uid) else 0.0, drv["v0"])
        s_new = 0.5 * drv["length"]
        s_lead = self.s[jj] if len(self.uid) else np.zeros(len(lanes))
        rear_gap = np.where(has, s_lead - 0.5 * safe_len, _FREE)
        # An arrival enters at the speed the gap ahead of it allows (queued traffic upstream of the map
        # arrives close behind, slowly), bumper to bumper at least 4 m plus 1.3 s.
        gap = rear_gap - drv["length"]
        v = np.minimum(np.minimum(drv["v0"] * 0.95, v_lead + 1.0), np.minimum((gap - 4.0) / 1.3, self.up_speed[m]))
        room = v > 0.5
        if not room.any():
            return
        sel = np.nonzero(room)[0]
        self.pending[want[sel]] -= 1
        cols = {k: val[sel] for k, val in drv.items()}
        cols.update(
            map=m[sel],
            uid=uid[sel].astype(np.int64),
            road=g[sel],
            ls=lanes[sel],
            s=s_new[sel],
            d=net.ls_center[lanes[sel]],
            v=v[sel],
        )
        self._add(cols)

    # ------------------------------------------------------------------------------------ output
    def poses(self) -> Dict[str, np.ndarray]:
        """Map-frame state of every vehicle now: ``xy [V, 2]``, ``yaw [V]``, ``velocity [V, 2]``."""
        net = self.net
        p, th, kappa, _ = net.sample(self.road, self.s)
        normal = np.stack([-np.sin(th), np.cos(th)], axis=1)
        w, w_dot = self.wander()
        xy = p + (self.d + w)[:, None] * normal
        tangent = np.stack([np.cos(th), np.sin(th)], axis=1)
        d_dot = w_dot.copy()
        ch = self.changing
        if ch.any():
            rate = 1.0 / self.lc_T[ch] * np.clip(self.v[ch] / 8.0, 0.15, 1.0)
            d_dot[ch] += (self.d1[ch] - self.d0[ch]) * _quintic_rate(self.lc_tau[ch]) * rate
        vel = self.v[:, None] * tangent + d_dot[:, None] * normal
        yaw = th + np.arctan2(d_dot, np.maximum(self.v, 0.5))
        return dict(xy=xy, yaw=np.arctan2(np.sin(yaw), np.cos(yaw)), velocity=vel)

    def wander(self) -> Tuple[np.ndarray, np.ndarray]:
        """Each driver's lateral offset from its planned path (the lane centre, or the lane change) and its
        rate, ``[V]`` each: bias plus a sinusoid over the distance driven, scaled so that the box keeps
        5 cm inside the lane. Only the recorded poses move; car following sees the planned path."""
        room = np.maximum(0.5 * (self.net.road_width[self.road] - self.width) - 0.05, 0.0)
        reach = np.abs(self.w_bias) + self.w_amp
        scale = np.where(reach > room, room / np.maximum(reach, 1e-9), 1.0)
        phase = self.w_k * self.odo + self.w_phase
        w = scale * (self.w_bias + self.w_amp * np.sin(phase))
        return w, scale * self.w_amp * self.w_k * self.v * np.cos(phase)

    def run(self, num_steps: int, record_from: int = 0, record_steps: Optional[Sequence[int]] = None) -> "Recording":
        """Step ``num_steps`` times; record every step ``>= record_from`` (counted from now), or only the
        steps in ``record_steps`` (counted from now, ``0..num_steps``) when given: scene cutting needs a
        few dozen of the steps, and recording is a good part of the cost of a step."""
        rec = Recording()
        if record_steps is None:
            wanted = np.arange(num_steps + 1) >= record_from
        else:
            wanted = np.zeros(num_steps + 1, bool)
            steps = np.asarray(record_steps, dtype=np.int64)
            if steps.size and (steps.min() < 0 or steps.max() > num_steps):
                raise ValueError(f"'record_steps' must lie in [0, num_steps={num_steps}]")
            wanted[steps] = True
        for k in range(num_steps):
            if wanted[k]:
                rec.add(self)
            self.step()
        if wanted[num_steps]:
            rec.add(self)
        rec.events = np.array(self.events, dtype=np.int64).reshape(-1, 5)
        return rec


class Recording:
    r"""Per-step vehicle states, concatenated: one row per (step, vehicle)."""

    _FIELDS = (
        "step",
        "map",
        "uid",
        "type",
        "length",
        "width",
        "road",
        "ls",
        "s",
        "d",
        "v",
        "a",
        "changing",
        "lc_to",
        "x",
        "y",
        "yaw",
        "vx",
        "vy",
    )

    def __init__(self):
        self._rows: Dict[str, List[np.ndarray]] = {k: [] for k in self._FIELDS}
        self.events = np.zeros((0, 5), np.int64)

    def add(self, sim: TrafficSimulator) -> None:
        # vehicles that drove on past the map's end into the downstream jam have left the map
        on_map = np.flatnonzero(sim.s <= sim.net.road_len[sim.road])
        pose = {k: v[on_map] for k, v in sim.poses().items()}
        # observation noise, a pure function of (map, vehicle, step) like every draw of the simulator
        key, uid = sim.keys[sim.map[on_map]], sim.uid[on_map]
        noise = normal(key[:, None], uid[:, None], sim.step_index, np.arange(3)[None, :], _S_NOISE)
        # the heading's error turns the recorded velocity with it, as a tracker's estimates of both do
        dyaw = sim.n_yaw[on_map] * noise[:, 2]
        yaw = pose["yaw"] + dyaw
        c, s = np.cos(dyaw), np.sin(dyaw)
        vel = pose["velocity"]
        vals = dict(
            step=np.full(len(on_map), sim.step_index),
            x=pose["xy"][:, 0] + sim.n_xy[on_map] * noise[:, 0],
            y=pose["xy"][:, 1] + sim.n_xy[on_map] * noise[:, 1],
            yaw=np.arctan2(np.sin(yaw), np.cos(yaw)),
            vx=c * vel[:, 0] - s * vel[:, 1],
            vy=s * vel[:, 0] + c * vel[:, 1],
        )
        for k in self._FIELDS:
            self._rows[k].append(vals[k] if k in vals else getattr(sim, k)[on_map])

    def table(self) -> Dict[str, np.ndarray]:
        """All rows as a dict of flat arrays."""
        return {k: np.concatenate(v) if v else np.zeros(0) for k, v in self._rows.items()}
