"""A tiny analytic scenario (straight two-edge road) built in memory, for tests and examples.

No SUMO needed: vehicles drive along ``y = lane offset`` from x = 0 to x = ``length`` at
individually sampled, slowly varying speeds. The road surface is the band
``|y| <= width / 2``, ``0 <= x <= length`` (see :class:`StraightRoad`).
"""

from __future__ import annotations

import numpy as np

from lasil_pyg.constants import STEP_DT, VEHICLE_TYPES
from lasil_pyg.data.cache import PeriodData
from lasil_pyg.roads.schedule import LightSchedule


class StraightRoad:
    """Analytic :class:`~lasil_pyg.roads.surface.RoadSurface`: a band along the x-axis."""

    def __init__(self, length: float = 400.0, width: float = 7.0):
        self.length = float(length)
        self.width = float(width)

    def project_to_road(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        out = np.empty_like(p)
        out[:, 0] = np.clip(p[:, 0], 0.0, self.length)
        out[:, 1] = np.clip(p[:, 1], -self.width / 2, self.width / 2)
        return out.astype(np.asarray(points).dtype)

    def distance_to_road(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        return np.linalg.norm(p - self.project_to_road(p).astype(np.float64), axis=1)


def make_toy_period(
    n_vehicles: int = 40,
    n_total_steps: int = 300,
    length: float = 400.0,
    seed: int = 0,
    period_id: str = "toy",
) -> tuple[PeriodData, StraightRoad]:
    """Build a :class:`PeriodData` of vehicles on a straight road and its surface.

    Edge 0 covers x < length/2 and has a 60 s light (30 s green); edge 1 the rest, unlit.
    """
    rng = np.random.default_rng(seed)
    road = StraightRoad(length=length)
    ds = 1.0
    route_x = np.arange(0.0, length + ds / 2, ds)
    lane_y = np.array([-1.75, 1.75])

    track, vtype, first, nsteps, offset = [], [], [], [], []
    pos, speed, edge, prog = [], [], [], []
    route_xy, route_w, route_e, route_off = [], [], [], [0]
    p_count = 0
    for v in range(n_vehicles):
        start = int(rng.integers(0, max(1, n_total_steps - 40)))
        y = lane_y[rng.integers(0, 2)] + rng.normal(0, 0.2)
        v0 = rng.uniform(6.0, 14.0)
        k = np.arange(n_total_steps - start)
        vel = np.clip(v0 + np.cumsum(rng.normal(0, 0.15, len(k))), 1.0, 18.0)
        x = np.concatenate([[0.0], np.cumsum(vel[:-1] * STEP_DT)])
        inside = x <= length
        n = int(inside.sum())
        if n < 2:
            continue
        xs = x[:n]
        track.append(v + 1)
        vtype.append(int(rng.integers(0, len(VEHICLE_TYPES))))
        first.append(start)
        nsteps.append(n)
        offset.append(p_count)
        p_count += n
        pos.append(np.stack([xs, np.full(n, y)], axis=1))
        speed.append(vel[:n])
        edge.append((xs >= length / 2).astype(np.int32))
        prog.append(np.rint(xs / ds).astype(np.int32))
        route_xy.append(np.stack([route_x, np.zeros_like(route_x)], axis=1))
        route_w.append(np.full(len(route_x), road.width))
        route_e.append((route_x >= length / 2).astype(np.int32))
        route_off.append(route_off[-1] + len(route_x))
    lights = LightSchedule(cycle=[60.0, 0.0], green_start=[0.0, 0.0], green_duration=[30.0, 0.0])
    period = PeriodData(
        period_id=period_id,
        n_total_steps=n_total_steps,
        track_id=np.array(track, dtype=np.int64),
        vtype=np.array(vtype, dtype=np.int8),
        first_step=np.array(first, dtype=np.int32),
        n_steps=np.array(nsteps, dtype=np.int32),
        offset=np.array(offset, dtype=np.int64),
        pos=np.concatenate(pos).astype(np.float32),
        speed=np.concatenate(speed).astype(np.float32),
        edge=np.concatenate(edge).astype(np.int32),
        prog=np.concatenate(prog).astype(np.int32),
        route_offset=np.array(route_off, dtype=np.int64),
        route_xy=np.concatenate(route_xy).astype(np.float32),
        route_width=np.concatenate(route_w).astype(np.float32),
        route_edge=np.concatenate(route_e).astype(np.int32),
        lights=lights,
        route_ds=ds,
    )
    period.validate()
    return period, road
