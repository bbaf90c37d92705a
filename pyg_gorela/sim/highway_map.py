"""Procedural highway maps for HighwaySim.

A map is a small network of *roads*. Each road is a reference polyline built from straight and circular
segments (its left edge) and a number of lane *slots* at fixed lateral offsets: slot ``k`` is centred
``-(k + 0.5) * width`` to the left-positive normal of the reference. A slot may exist on only part of a road
(acceleration lanes after an on-ramp, deceleration lanes before an off-ramp, the added lane before a fork).
At a road's end every slot has at most one successor ``(road, slot)``, so the route is decided by the lane a
vehicle is in, which is what makes lane changes before exits and forks mandatory for the traffic model.

The curvilinear frame ``(s, d)`` of a road (arc length along the reference, lateral offset, left positive) is
where the traffic simulator lives; :meth:`HighwayMap.to_map_elements` exports the lanes, split into lane
segments wherever a slot begins or ends, as a :class:`pyg_gorela.data.MapElements`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from pyg_gorela.data.map import Lane, MapElements

Range = Tuple[float, float]


# ------------------------------------------------------------------------------------------------ geometry
@dataclass
class ReferenceLine:
    r"""An arc-length parametrised planar curve sampled at a uniform spacing.

    Args:
        xy (np.ndarray): Sample points ``[M, 2]`` float64, ``M >= 2``, uniformly spaced in arc length.
        heading (np.ndarray): Tangent direction ``[M]`` (radians, unwrapped).
        curvature (np.ndarray): Signed curvature ``[M]`` (1/m, positive turns left).
        length (float): Arc length in metres.
    """

    xy: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    length: float

    @property
    def ds(self) -> float:
        return self.length / (len(self.xy) - 1)

    @classmethod
    def from_segments(
        cls, start: Sequence[float], segments: Sequence[Tuple[float, float]], step: float = 1.0
    ) -> "ReferenceLine":
        """Integrate ``segments`` = ``[(length, curvature), ...]`` from the pose ``start`` = ``(x, y, yaw)``
        exactly (clothoid-free: curvature is piecewise constant) and sample every ~``step`` metres."""
        lengths = np.array([seg[0] for seg in segments], dtype=np.float64)
        kappas = np.array([seg[1] for seg in segments], dtype=np.float64)
        if (lengths <= 0).any():
            raise ValueError("segment lengths must be > 0")
        total = float(lengths.sum())
        n = max(int(math.ceil(total / step)), 1) + 1
        s = np.linspace(0.0, total, n)
        bounds = np.concatenate([[0.0], np.cumsum(lengths)])
        idx = np.clip(np.searchsorted(bounds, s, side="right") - 1, 0, len(segments) - 1)
        # Pose at the start of each segment, then the closed-form arc/straight from there.
        x0, y0, th0 = float(start[0]), float(start[1]), float(start[2])
        seg_pose = []
        for length, kappa in zip(lengths, kappas):
            seg_pose.append((x0, y0, th0))
            x0, y0, th0 = _advance(x0, y0, th0, length, kappa)
        seg_pose = np.array(seg_pose)
        u = s - bounds[idx]
        k = kappas[idx]
        th_s = seg_pose[idx, 2]
        heading = th_s + k * u
        small = np.abs(k) < 1e-12
        k_safe = np.where(small, 1.0, k)
        dx = np.where(small, u * np.cos(th_s), (np.sin(heading) - np.sin(th_s)) / k_safe)
        dy = np.where(small, u * np.sin(th_s), (np.cos(th_s) - np.cos(heading)) / k_safe)
        xy = np.stack([seg_pose[idx, 0] + dx, seg_pose[idx, 1] + dy], axis=1)
        return cls(xy=xy, heading=heading, curvature=k, length=total)

    def reversed(self) -> "ReferenceLine":
        """The same curve traversed the other way."""
        return ReferenceLine(
            xy=self.xy[::-1].copy(),
            heading=self.heading[::-1] + math.pi,
            curvature=-self.curvature[::-1],
            length=self.length,
        )

    def transformed(self, yaw: float, translation: np.ndarray) -> "ReferenceLine":
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        return ReferenceLine(
            xy=self.xy @ rot.T + translation,
            heading=self.heading + yaw,
            curvature=self.curvature.copy(),
            length=self.length,
        )

    def end_pose(self) -> Tuple[float, float, float]:
        return float(self.xy[-1, 0]), float(self.xy[-1, 1]), float(self.heading[-1])

    def frenet_to_xy(self, s: np.ndarray, d: Union[np.ndarray, float]) -> np.ndarray:
        """Points ``[..., 2]`` at arc length ``s`` and lateral offset ``d`` (left positive)."""
        s = np.asarray(s, dtype=np.float64)
        t = np.clip(s / self.ds, 0.0, len(self.xy) - 1.0)
        i = np.minimum(t.astype(np.int64), len(self.xy) - 2)
        f = (t - i)[..., None]
        p = self.xy[i] * (1 - f) + self.xy[i + 1] * f
        th = self.heading[i] * (1 - f[..., 0]) + self.heading[i + 1] * f[..., 0]
        normal = np.stack([-np.sin(th), np.cos(th)], axis=-1)
        return p + np.asarray(d, dtype=np.float64)[..., None] * normal


def _advance(x: float, y: float, th: float, length: float, kappa: float) -> Tuple[float, float, float]:
    if abs(kappa) < 1e-12:
        return x + length * math.cos(th), y + length * math.sin(th), th
    th1 = th + kappa * length
    return x + (math.sin(th1) - math.sin(th)) / kappa, y + (math.cos(th) - math.cos(th1)) / kappa, th1


# ------------------------------------------------------------------------------------------------ map model
@dataclass
class Road:
    r"""One road of a :class:`HighwayMap`: a reference line (its left edge) and lane slots.

    Args:
        id (int): Index of the road in the map.
        ref (ReferenceLine): Reference line; the lanes lie to its right.
        width (float): Lane width in metres.
        speed_limit (float): Speed limit in m/s.
        slot_start (np.ndarray): ``[K]`` arc length where each slot begins.
        slot_end (np.ndarray): ``[K]`` arc length where each slot ends.
        succ_road (np.ndarray): ``[K]`` int64 successor road of each slot at the road's end (``-1``: none).
        succ_slot (np.ndarray): ``[K]`` int64 slot on ``succ_road``.
        kind (str): ``"main"``, ``"on_ramp"``, ``"off_ramp"`` or ``"branch"`` (a fork's branch).
    """

    id: int
    ref: ReferenceLine
    width: float
    speed_limit: float
    slot_start: np.ndarray
    slot_end: np.ndarray
    succ_road: np.ndarray
    succ_slot: np.ndarray
    kind: str = "main"

    @property
    def num_slots(self) -> int:
        return len(self.slot_start)

    @property
    def length(self) -> float:
        return self.ref.length

    def slot_center(self, slot: Union[int, np.ndarray]) -> Union[float, np.ndarray]:
        """Lateral offset of the centre of ``slot`` (negative: right of the reference)."""
        return -(np.asarray(slot) + 0.5) * self.width


@dataclass
class HighwayMap:
    r"""A generated highway: roads in curvilinear form plus the map-frame placement.

    Args:
        roads (list[Road]): Roads (already in the map frame).
        seed (int): The seed it was generated from.
        junctions (list[dict]): One record per junction: ``type`` (``"on"``, ``"off"``, ``"fork"``),
            ``road`` (the road ending at the junction) and the roads it connects.
        speed_limit_known (bool): Whether :meth:`to_map_elements` records the roads' speed limits (the
            traffic always obeys them). (default: :obj:`True`)
    """

    roads: List[Road]
    seed: int
    junctions: List[Dict] = field(default_factory=list)
    speed_limit_known: bool = True

    @property
    def num_lanes(self) -> int:
        """Number of through lanes of the main carriageway."""
        main = [r for r in self.roads if r.kind == "main"]
        return int(min(int(np.sum((r.slot_start <= 0) & (r.slot_end >= r.length))) for r in main))

    def road_length(self) -> float:
        """Total reference length of all roads (metres)."""
        return float(sum(r.length for r in self.roads))

    def slot_segments(self) -> List[Tuple[int, int, float, float]]:
        """``(road, slot, s0, s1)`` for every lane segment: roads are cut wherever any slot begins or ends."""
        out = []
        for road in self.roads:
            cuts = np.unique(np.concatenate([[0.0, road.length], road.slot_start, road.slot_end]))
            cuts = cuts[(cuts >= 0) & (cuts <= road.length)]
            for s0, s1 in zip(cuts[:-1], cuts[1:]):
                if s1 - s0 < 1e-6:
                    continue
                for k in range(road.num_slots):
                    if road.slot_start[k] <= s0 + 1e-9 and road.slot_end[k] >= s1 - 1e-9:
                        out.append((road.id, k, float(s0), float(s1)))
        return out

    def to_map_elements(self, point_spacing: float = 5.0) -> MapElements:
        """Export the lanes as lane segments (ids ``0..``), with boundaries, marks (dashed between lanes,
        solid at the edges), neighbours, successors/predecessors, width and speed limit (``None`` unless
        :attr:`speed_limit_known`)."""
        segs = self.slot_segments()
        index = {(r, k, round(s0, 6)): i for i, (r, k, s0, _) in enumerate(segs)}
        lanes = []
        for i, (r, k, s0, s1) in enumerate(segs):
            road = self.roads[r]
            n = max(int(math.ceil((s1 - s0) / point_spacing)), 1) + 1
            s = np.linspace(s0, s1, n)
            c = road.slot_center(k)
            succ = []
            nxt = index.get((r, k, round(s1, 6)))
            if nxt is not None:
                succ.append(nxt)
            elif abs(s1 - road.length) < 1e-6 and road.succ_road[k] >= 0:
                succ.append(index[(int(road.succ_road[k]), int(road.succ_slot[k]), 0.0)])
            left = index.get((r, k - 1, round(s0, 6))) if k > 0 else None
            if left is not None and segs[left][3] != s1:
                left = None
            right = index.get((r, k + 1, round(s0, 6)))
            if right is not None and segs[right][3] != s1:
                right = None
            lanes.append(
                Lane(
                    id=i,
                    centerline=road.ref.frenet_to_xy(s, c),
                    left_boundary=road.ref.frenet_to_xy(s, c + 0.5 * road.width),
                    right_boundary=road.ref.frenet_to_xy(s, c - 0.5 * road.width),
                    successors=succ,
                    left_neighbor=left,
                    right_neighbor=right,
                    left_mark="DASHED_WHITE" if left is not None else "SOLID_YELLOW",
                    right_mark="DASHED_WHITE" if right is not None else "SOLID_WHITE",
                    speed_limit=road.speed_limit if self.speed_limit_known else None,
                    width=road.width,
                )
            )
        for lane in lanes:
            for j in lane.successors:
                lanes[j].predecessors.append(lane.id)
        return MapElements(lanes=lanes)


# ------------------------------------------------------------------------------------------------ generator
@dataclass
class HighwayMapConfig:
    r"""Parameters of the procedural map generator. Ranges are ``(low, high)`` sampled uniformly per map.

    Args:
        num_lanes (tuple[int, int]): Through lanes of the main carriageway, inclusive range, ``>= 1``.
            The paper's maps have 2 to 5. (default: ``(2, 5)``)
        lane_width (tuple[float, float]): Lane width in metres. (default: ``(3.5, 3.8)``)
        speed_limit (tuple[float, float]): Main-road speed limit in m/s. (default: ``(25.0, 33.3)``)
        ramp_speed_factor (tuple[float, float]): Ramp speed limit as a fraction of the main road's.
            (default: ``(0.6, 0.8)``)
        lane_km (float): Target total length of main-carriageway lanes in km: the main road is
            ``lane_km / num_lanes`` km long (clipped to ``main_length``), so that maps with many lanes are
            shorter and the agent count stays moderate. (default: ``2.4``)
        main_length (tuple[float, float]): Bounds of the main road length in metres. (default: ``(600, 1200)``)
        num_junctions (tuple[int, int]): Junctions (on-ramps, off-ramps, forks) per map, inclusive.
            (default: ``(1, 3)``)
        junction_weights (tuple[float, float, float]): Relative odds of on-ramp, off-ramp and fork.
            (default: ``(0.4, 0.4, 0.2)``)
        min_radius (float): Smallest main-road curve radius in metres. (default: ``600.0``)
        max_heading_change (float): Bound of the main road's total heading change (radians); below pi/2
            it cannot loop onto itself. (default: ``1.2``)
        max_offset (float): The map is translated uniformly within ``[-max_offset, max_offset]^2`` metres
            and rotated uniformly, so that models cannot rely on the frame. (default: ``3000.0``)
        speed_limit_known_share (float): Probability that a map records its speed limits in its lanes
            (:attr:`HighwayMap.speed_limit_known`). Many recorded maps carry none (Argoverse 2, the NGSIM
            freeways in CommonRoad), and a model that has always seen one treats a map without it as
            unknown input; half the maps without one teach it to forecast from the traffic instead.
            (default: ``0.5``)
    """

    num_lanes: Tuple[int, int] = (2, 5)
    lane_width: Range = (3.5, 3.8)
    speed_limit: Range = (25.0, 33.3)
    ramp_speed_factor: Range = (0.6, 0.8)
    lane_km: float = 2.4
    main_length: Range = (600.0, 1200.0)
    num_junctions: Tuple[int, int] = (1, 3)
    junction_weights: Tuple[float, float, float] = (0.4, 0.4, 0.2)
    min_radius: float = 600.0
    max_heading_change: float = 1.2
    max_offset: float = 3000.0
    speed_limit_known_share: float = 0.5

    def validate(self) -> None:
        """Raise :class:`ValueError` naming the first invalid parameter."""
        lo, hi = self.num_lanes
        if int(lo) != lo or int(hi) != hi or lo < 1 or hi < lo:
            raise ValueError(f"'num_lanes' must be integers 1 <= low <= high, got {self.num_lanes}")
        lo, hi = self.num_junctions
        if int(lo) != lo or int(hi) != hi or lo < 0 or hi < lo:
            raise ValueError(f"'num_junctions' must be integers 0 <= low <= high, got {self.num_junctions}")
        for name in ("lane_width", "speed_limit", "ramp_speed_factor", "main_length"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise ValueError(f"'{name}' must be a range 0 < low <= high, got {getattr(self, name)}")
        if self.main_length[0] < 300:
            raise ValueError(f"'main_length' must be >= 300 m (room for one junction), got {self.main_length}")
        w = self.junction_weights
        if len(w) != 3 or min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"'junction_weights' must be 3 non-negative numbers with a positive sum, got {w}")
        for name in ("lane_km", "min_radius", "max_heading_change"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"'{name}' must be finite and > 0, got {v}")
        if not (math.isfinite(self.max_offset) and self.max_offset >= 0):
            raise ValueError(f"'max_offset' must be finite and >= 0, got {self.max_offset}")
        if not (math.isfinite(self.speed_limit_known_share) and 0.0 <= self.speed_limit_known_share <= 1.0):
            raise ValueError(f"'speed_limit_known_share' must be in [0, 1], got {self.speed_limit_known_share}")


def _random_segments(
    rng: np.random.Generator,
    length: float,
    cfg: HighwayMapConfig,
    heading: List[float],
    first_kappa: Optional[float] = None,
) -> List[Tuple[float, float]]:
    """Straights and arcs (both directions) covering ``length``; ``heading[0]`` is the running total heading
    change, kept within ``cfg.max_heading_change``."""
    segs: List[Tuple[float, float]] = []
    left = length
    while left > 1e-6:
        seg_len = min(float(rng.uniform(80.0, 300.0)), left)
        if left - seg_len < 40.0:
            seg_len = left
        if first_kappa is not None and not segs:
            kappa = first_kappa
        elif rng.random() < 0.35:
            kappa = 0.0
        else:
            kappa = float(rng.choice([-1.0, 1.0]) / rng.uniform(cfg.min_radius, 4.0 * cfg.min_radius))
        # Keep the accumulated turn bounded so the carriageway never curls back onto itself.
        if abs(heading[0] + kappa * seg_len) > cfg.max_heading_change:
            kappa = -kappa if abs(heading[0] - kappa * seg_len) <= cfg.max_heading_change else 0.0
        heading[0] += kappa * seg_len
        segs.append((seg_len, kappa))
        left -= seg_len
    return segs


def _shifted(pose: Tuple[float, float, float], d: float) -> Tuple[float, float, float]:
    x, y, th = pose
    return x - d * math.sin(th), y + d * math.cos(th), th


def generate_highway_map(seed: int, config: Optional[HighwayMapConfig] = None, max_tries: int = 50) -> HighwayMap:
    r"""Generate a highway map from ``seed``.

    The main carriageway is a chain of roads, one per junction. An on-ramp (1 lane) joins through an
    acceleration lane that ends; an off-ramp leaves from a deceleration lane; a fork splits the lanes (plus an
    added lane) into two branches that run to the end of the map. Ramps diverge on curves of 120-250 m radius
    relative to the main road. Layouts whose roads come closer than a lane width away from their junctions
    are rejected and redrawn, so lanes of different roads never overlap.

    Args:
        seed (int): Seed; the same seed gives the same map.
        config (HighwayMapConfig, optional): Generator parameters. (default: :obj:`HighwayMapConfig()`)
        max_tries (int): Redraws before giving up. (default: ``50``)
    """
    cfg = config or HighwayMapConfig()
    cfg.validate()
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    for _ in range(max_tries):
        hmap = _draw_map(rng, cfg, int(seed))
        if _layout_ok(hmap):
            yaw = float(rng.uniform(-math.pi, math.pi))
            t = rng.uniform(-cfg.max_offset, cfg.max_offset, size=2)
            for road in hmap.roads:
                road.ref = road.ref.transformed(yaw, t)
            # drawn last: the share changes no other draw of the map or of its traffic
            hmap.speed_limit_known = bool(rng.random() < cfg.speed_limit_known_share)
            return hmap
    raise RuntimeError(
        f"could not draw a valid highway layout for seed {seed} in {max_tries} tries; "
        "relax 'min_radius' or 'num_junctions'"
    )


def _draw_map(rng: np.random.Generator, cfg: HighwayMapConfig, seed: int) -> HighwayMap:
    n = int(rng.integers(cfg.num_lanes[0], cfg.num_lanes[1] + 1))
    width = float(rng.uniform(*cfg.lane_width))
    vmax = float(rng.uniform(*cfg.speed_limit))
    ramp_v = vmax * float(rng.uniform(*cfg.ramp_speed_factor))
    main_len = float(np.clip(1000.0 * cfg.lane_km / n, *cfg.main_length))
    n_junc = int(rng.integers(cfg.num_junctions[0], cfg.num_junctions[1] + 1))
    w = np.asarray(cfg.junction_weights, dtype=np.float64)
    types: List[str] = []
    for j in range(n_junc):
        p = w.copy()
        if j < n_junc - 1:
            p[2] = 0.0  # a fork ends the main carriageway: only the last junction may be one
        if p.sum() == 0:
            p = np.array([1.0, 1.0, 0.0])
        types.append(["on", "off", "fork"][int(rng.choice(3, p=p / p.sum()))])
    # Road lengths: junction j sits at the end of main road j. Each road gets a share of the main length.
    num_main = n_junc + (0 if types and types[-1] == "fork" else 1)
    shares = rng.uniform(0.7, 1.3, size=max(num_main, 1))
    main_lengths = main_len * shares / shares.sum()
    if types and types[-1] == "fork":
        main_lengths = main_lengths * 0.6  # the branches add the remaining 40 %
    aux_len: List[float] = []
    for t in types:
        aux_len.append(float(rng.uniform(150.0, 250.0)) if t == "on" else float(rng.uniform(120.0, 200.0)))
    # Each road must hold its acceleration/deceleration lane plus run-in; stretch it when needed.
    for i in range(num_main):
        need = 150.0
        if i > 0 and types[i - 1] == "on":
            need += aux_len[i - 1]
        if i < n_junc and types[i] in ("off", "fork"):
            need += aux_len[i] + 60.0 * n
        main_lengths[i] = max(main_lengths[i], need)

    roads: List[Road] = []
    heading = [0.0]
    pose = (0.0, 0.0, 0.0)
    main_ids: List[int] = []
    last_kappa = [0.0] * num_main
    for i in range(num_main):
        segs = _random_segments(rng, float(main_lengths[i]), cfg, heading)
        ref = ReferenceLine.from_segments(pose, segs)
        last_kappa[i] = segs[-1][1]
        has_aux_start = i > 0 and types[i - 1] == "on"
        has_aux_end = i < n_junc and types[i] in ("off", "fork")
        k = n + (1 if (has_aux_start or has_aux_end) else 0)
        start = np.zeros(k)
        end = np.full(k, ref.length)
        if k > n:
            start[n] = 0.0 if has_aux_start else ref.length - aux_len[i]
            end[n] = ref.length if has_aux_end else aux_len[i - 1]
        roads.append(
            Road(
                id=len(roads),
                ref=ref,
                width=width,
                speed_limit=vmax,
                slot_start=start,
                slot_end=end,
                succ_road=np.full(k, -1, dtype=np.int64),
                succ_slot=np.full(k, -1, dtype=np.int64),
                kind="main",
            )
        )
        main_ids.append(roads[-1].id)
        pose = ref.end_pose()

    junctions: List[Dict] = []
    for j, t in enumerate(types):
        a = roads[main_ids[j]]
        end_pose = a.ref.end_pose()
        kappa_end = last_kappa[j]
        if t in ("on", "off"):
            b = roads[main_ids[j + 1]]
            for k in range(n):
                a.succ_road[k], a.succ_slot[k] = b.id, k
            delta = 1.0 / float(rng.uniform(120.0, 250.0))
            ramp_len = float(rng.uniform(150.0, 250.0))
            l1 = min(ramp_len, float(rng.uniform(70.0, 120.0)))
            if t == "off":
                # Leaves from slot n of road a; curves to the right of the main road.
                ramp_ref = ReferenceLine.from_segments(
                    _shifted(end_pose, -n * width),
                    [(l1, kappa_end - delta)]
                    + ([(ramp_len - l1, -delta * float(rng.uniform(0.0, 0.7)))] if ramp_len - l1 > 1 else []),
                )
                ramp = Road(
                    id=len(roads),
                    ref=ramp_ref,
                    width=width,
                    speed_limit=ramp_v,
                    slot_start=np.zeros(1),
                    slot_end=np.full(1, ramp_ref.length),
                    succ_road=np.full(1, -1, dtype=np.int64),
                    succ_slot=np.full(1, -1, dtype=np.int64),
                    kind="off_ramp",
                )
                roads.append(ramp)
                a.succ_road[n], a.succ_slot[n] = ramp.id, 0
                junctions.append(dict(type="off", road=a.id, main=b.id, ramp=ramp.id))
            else:
                # Joins slot n (the acceleration lane) of road b; built backwards from the junction.
                back = (end_pose[0], end_pose[1], end_pose[2] + math.pi)
                back = _shifted(back, n * width)  # the right side of the main road is the left going back
                kappa_b = _first_kappa(b)
                rev = ReferenceLine.from_segments(
                    back,
                    [(l1, -kappa_b + delta)]
                    + ([(ramp_len - l1, delta * float(rng.uniform(0.0, 0.7)))] if ramp_len - l1 > 1 else []),
                )
                ramp_ref = rev.reversed()
                ramp = Road(
                    id=len(roads),
                    ref=ramp_ref,
                    width=width,
                    speed_limit=ramp_v,
                    slot_start=np.zeros(1),
                    slot_end=np.full(1, ramp_ref.length),
                    succ_road=np.array([b.id]),
                    succ_slot=np.array([n]),
                    kind="on_ramp",
                )
                roads.append(ramp)
                junctions.append(dict(type="on", road=a.id, main=b.id, ramp=ramp.id))
        else:
            total = a.num_slots
            n_left = int(rng.integers(1, total))
            rest = float(main_len * 0.4 + rng.uniform(0, 100.0))
            split = 1.0 / float(rng.uniform(700.0, 1500.0))
            branch_ids = []
            for side, (first, count, d) in enumerate(((0, n_left, 0.0), (n_left, total - n_left, -n_left * width))):
                h = [heading[0]]
                kappa0 = kappa_end + (split if side == 0 else -split)
                segs = [(min(200.0, rest), kappa0)]
                if rest > 200.0:
                    segs += _random_segments(rng, rest - 200.0, cfg, h)
                ref = ReferenceLine.from_segments(_shifted(end_pose, d), segs)
                br = Road(
                    id=len(roads),
                    ref=ref,
                    width=width,
                    speed_limit=vmax,
                    slot_start=np.zeros(count),
                    slot_end=np.full(count, ref.length),
                    succ_road=np.full(count, -1, dtype=np.int64),
                    succ_slot=np.full(count, -1, dtype=np.int64),
                    kind="branch",
                )
                roads.append(br)
                branch_ids.append(br.id)
                for k in range(count):
                    a.succ_road[first + k], a.succ_slot[first + k] = br.id, k
            junctions.append(dict(type="fork", road=a.id, left=branch_ids[0], right=branch_ids[1]))
    return HighwayMap(roads=roads, seed=seed, junctions=junctions)


def _first_kappa(road: Road) -> float:
    return float(road.ref.curvature[0])


def _layout_ok(hmap: HighwayMap, near: float = 150.0) -> bool:
    """No two roads come closer than 0.95 lane widths (centre to centre of their outer slots), except within
    ``near`` metres of a junction point the two roads share. Outer slots suffice: roads can only cross where
    their outer lanes do. Chunks of 40 m are pruned by bounding box first, so this costs about a millisecond."""
    width = min(r.width for r in hmap.roads)
    thr = 0.95 * width
    owner, pts = [], []
    for road in hmap.roads:
        s = np.linspace(0.0, road.length, max(int(road.length / 4.0), 1) + 1)
        for k in sorted({0, road.num_slots - 1}):
            p = road.ref.frenet_to_xy(s, road.slot_center(k))
            for j in range(0, len(p) - 1, 10):
                pts.append(p[j : j + 11])
                owner.append(road.id)
    owner_arr = np.array(owner)
    lo = np.stack([c.min(0) for c in pts]) - thr
    hi = np.stack([c.max(0) for c in pts]) + thr
    cand = (
        (lo[:, None] <= hi[None]).all(-1) & (lo[None] <= hi[:, None]).all(-1) & (owner_arr[:, None] < owner_arr[None])
    )
    ends = {r.id: (r.ref.xy[0], r.ref.xy[-1]) for r in hmap.roads}
    for a, b in np.argwhere(cand):
        d = np.linalg.norm(pts[a][:, None] - pts[b][None], axis=-1)
        ia, ib = np.nonzero(d < thr)
        if len(ia) == 0:
            continue
        ra, rb = int(owner_arr[a]), int(owner_arr[b])
        shared = [p for p in ends[ra] for q in ends[rb] if np.linalg.norm(p - q) < 12.0 * width]
        if not shared:
            return False
        dist = np.min([np.linalg.norm(pts[a][ia] - jp, axis=1) for jp in shared], axis=0)
        if (dist > near).any():
            return False
    return True
