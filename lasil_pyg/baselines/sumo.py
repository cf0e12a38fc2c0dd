"""The SUMO baseline: calibrated IDM vehicle types driven by SUMO (libsumo) on the same net.

:func:`run_sumo` replays one recording period in SUMO: the same network, the same vehicles
(type, entry step, entry position and speed), routes (each vehicle's recorded route, as the
unique consecutive edges of its route polyline), and light programs (by default the
period's :class:`~lasil_pyg.roads.schedule.LightSchedule` written into every SUMO traffic
light, so that SUMO and the learned simulator see the same lights; ``lights='network'``
keeps the net's own programs). Car following is IDM with the per-type parameters of
:mod:`lasil_pyg.baselines.idm`, lane changing SUMO's standard ``LC2013``.

Vehicles recorded at the start step start from their recorded state (position, lane, speed);
later ones are inserted at their first recorded position and speed at their first recorded
step (SUMO may delay an insertion while the place is blocked). A vehicle arrives at the lane
position of its final recorded point. The output is a :class:`SumoRollout` with the fields of
:class:`lasil_pyg.sim.simulator.Rollout` used by the metrics (vehicle centre positions,
converted from SUMO's front-bumper positions), so both are scored by the same code.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lasil_pyg.baselines.idm import DEFAULTS, IDMCalibration
from lasil_pyg.features import VEHICLE_LENGTH_M, VEHICLE_TYPES, VEHICLE_WIDTH_M

SUMO_VCLASS = ("passenger", "taxi", "motorcycle", "bus", "delivery", "truck")
"""SUMO vehicle class of each entry of ``features.VEHICLE_TYPES``."""


@dataclass
class SumoConfig:
    """Options of a SUMO baseline run.

    Attributes:
        lane_change_model: SUMO lane-change model (standard: ``LC2013``).
        speed_dev: deviation of the per-vehicle speed factor (0: every vehicle drives at
            its type's desired speed); with ``seed`` the only randomness of a run.
        seed: SUMO random seed.
        lights: ``'schedule'`` (the period's light schedule) or ``'network'``.
        time_to_teleport: SUMO ``--time-to-teleport`` (s; -1 disables teleports).
        centre: convert SUMO front-bumper positions to vehicle centres (cache convention).
        insertion_checks: SUMO ``--insertion-checks``; ``'none'`` inserts every vehicle at
            exactly its recorded position and speed, as the learned simulator does (SUMO's
            checks would delay or drop recorded states closer than its safe gaps).
    """

    lane_change_model: str = "LC2013"
    speed_dev: float = 0.1
    seed: int = 0
    lights: str = "schedule"
    time_to_teleport: float = 300.0
    centre: bool = True
    insertion_checks: str = "none"


@dataclass
class SumoRollout:
    """A SUMO run on the step grid of the cache, same field names as ``sim.Rollout``."""

    start_step: int
    steps: np.ndarray       # [T] int64
    agents: np.ndarray      # [V_w] int64 period vehicle indices
    pos: np.ndarray         # [T, V_w, 2] float32 centre positions, NaN where absent
    active: np.ndarray      # [T, V_w] bool
    removal_step: np.ndarray  # [V_w] int64, arrival step or -1
    removal_reason: list = field(default_factory=list)  # 'goal' | 'not_removed' | 'rejected'
    counters: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    dt: float = 0.4

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    def recorded(self, period) -> np.ndarray:
        """[T, V_w, 2] logged positions on the same grid (NaN where not recorded)."""
        idx, valid = period.point_index(self.agents, self.steps)
        xy = np.asarray(period.pos)[idx].astype(np.float32)
        xy[~valid] = np.nan
        return xy.transpose(1, 0, 2)


# ------------------------------------------------------------------ routes / geometry
def route_edges(period, v: int, from_prog: int = 0) -> np.ndarray:
    """Edge indices of vehicle ``v``'s route from route point ``from_prog`` on: the unique
    consecutive values of ``route_edge`` (unknown ``-1`` points dropped)."""
    a, b = int(period.route_offset[v]), int(period.route_offset[v + 1])
    e = np.asarray(period.route_edge[a + min(int(from_prog), b - a - 1):b], dtype=np.int64)
    e = e[e >= 0]
    if len(e) == 0:
        return e
    keep = np.ones(len(e), dtype=bool)
    keep[1:] = e[1:] != e[:-1]
    return e[keep]


def _project_on_polyline(p: np.ndarray, shape: np.ndarray) -> tuple[float, float]:
    """Point [2] on polyline [k, 2] -> (arc length of the nearest point, distance)."""
    a, b = shape[:-1], shape[1:]
    ab = b - a
    L2 = np.maximum((ab ** 2).sum(1), 1e-12)
    u = np.clip(((p - a) * ab).sum(1) / L2, 0.0, 1.0)
    q = a + u[:, None] * ab
    d = np.linalg.norm(q - p, axis=1)
    k = int(np.argmin(d))
    seg = np.sqrt(L2)
    return float(seg[:k].sum() + u[k] * seg[k]), float(d[k])


def lane_position(net, edge: int, p: np.ndarray) -> tuple[int, float, float]:
    """Nearest lane of ``edge`` to point ``p`` -> (lane index on the edge, SUMO lane pos m,
    distance of ``p`` to that lane's centre line m)."""
    lanes = np.flatnonzero(np.asarray(net.lane_edge) == edge)
    best = (0, 0.0, np.inf)
    for ln in lanes:  # a handful of lanes, setup time only
        shape = np.asarray(net.lane_shape[ln], dtype=np.float64)
        s, d = _project_on_polyline(p, shape)
        geo = float(np.linalg.norm(np.diff(shape, axis=0), axis=1).sum())
        s *= float(net.lane_length[ln]) / max(geo, 1e-6)  # SUMO positions use lane length
        if d < best[2]:
            best = (int(net.lane_index[ln]), s, d)
    return best


# ------------------------------------------------------------------ SUMO setup
def write_vtypes(calibration: IDMCalibration | None, path: Path, cfg: SumoConfig) -> None:
    """An additional file with one IDM ``vType`` per vehicle type (calibrated values)."""
    fits = calibration.by_type() if calibration is not None else {}
    lines = ["<additional>"]
    for k, name in enumerate(VEHICLE_TYPES):
        p = fits[name].params if name in fits else DEFAULTS
        lines.append(
            f'  <vType id="{name}" vClass="{SUMO_VCLASS[k]}" carFollowModel="IDM" '
            f'laneChangeModel="{cfg.lane_change_model}" length="{VEHICLE_LENGTH_M[k]}" '
            f'width="{VEHICLE_WIDTH_M[k]}" maxSpeed="{p["v0"]:.3f}" accel="{p["a_max"]:.3f}" '
            f'decel="{p["b"]:.3f}" emergencyDecel="{max(9.0, p["b"]):.3f}" '
            f'minGap="{p["s0"]:.3f}" tau="{p["T"]:.3f}" delta="4" speedFactor="1" '
            f'speedDev="{cfg.speed_dev}"/>')
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n")


def _apply_schedule(libsumo, net, schedule, t0: float) -> int:
    """Write the period's light schedule into every SUMO traffic light; returns how many."""
    n = 0
    for tls in libsumo.trafficlight.getIDList():
        links = libsumo.trafficlight.getControlledLinks(tls)
        edges = []
        for link in links:
            lane = link[0][0] if link else ""
            eid = lane.rsplit("_", 1)[0] if lane else ""
            edges.append(net.edge_index.get(eid, -1))
        edges = np.asarray(edges, dtype=np.int64)
        known = edges >= 0
        cyc = np.where(known, schedule.cycle[np.maximum(edges, 0)], 0.0)
        if not (cyc > 0).any():
            continue
        C = float(cyc.max())
        gs = np.where(cyc > 0, schedule.green_start[np.maximum(edges, 0)], 0.0)
        gd = np.where(cyc > 0, schedule.green_duration[np.maximum(edges, 0)], 0.0)
        br = np.unique(np.round(np.concatenate([[0.0], np.mod(gs, C), np.mod(gs + gd, C)]), 2))
        br = br[br < C]
        ends = np.append(br[1:], C)
        mids = (br + ends) / 2
        phase = np.mod(mids[:, None] - gs[None], np.where(cyc > 0, cyc, 1.0)[None])
        green = (phase < gd[None]) | (cyc[None] <= 0)
        phases = [libsumo.trafficlight.Phase(float(e - b), "".join("G" if g else "r" for g in row))
                  for b, e, row in zip(br, ends, green) if e - b > 1e-3]
        libsumo.trafficlight.setProgramLogic(
            tls, libsumo.trafficlight.Logic("lasil_schedule", 0, 0, phases))
        libsumo.trafficlight.setProgram(tls, "lasil_schedule")
        # phase at t0 and its remaining duration
        ph = math.fmod(t0, C)
        starts = np.cumsum([0.0] + [p.duration for p in phases[:-1]])
        i = int(np.searchsorted(starts, ph, side="right") - 1)
        libsumo.trafficlight.setPhase(tls, i)
        libsumo.trafficlight.setPhaseDuration(tls, float(starts[i] + phases[i].duration - ph))
        n += 1
    return n


def run_sumo(period, net, net_path: str | Path, calibration: IDMCalibration | None,
             start_step: int, n_steps: int, cfg: SumoConfig | None = None) -> SumoRollout:
    """Simulate ``n_steps`` steps of ``period`` in SUMO from period step ``start_step``.

    Args:
        period: :class:`~lasil_pyg.data.cache.PeriodData`.
        net: the :class:`~lasil_pyg.roads.network.RoadNetwork` of ``net_path`` (edge ids,
            lane shapes for the insertion positions).
        calibration: fitted IDM types (None: :data:`idm.DEFAULTS` for all).

    Returns:
        :class:`SumoRollout` with ``T = n_steps + 1`` states (the start state included).
    """
    import libsumo

    cfg = cfg or SumoConfig()
    dt = float(period.dt)
    end = start_step + n_steps
    first = np.asarray(period.first_step, dtype=np.int64)
    last = first + np.asarray(period.n_steps, dtype=np.int64) - 1
    agents = np.flatnonzero((first <= end) & (last >= start_step))
    slot = {int(v): k for k, v in enumerate(agents)}
    T = n_steps + 1
    pos = np.full((T, len(agents), 2), np.nan, dtype=np.float32)
    counters = {"inserted": 0, "rejected": 0, "route_repaired": 0, "teleports": 0,
                "start_previous_edge": 0, "depart_speed_capped": 0,
                "collisions": 0, "lights_set": 0, "agent_steps": 0}
    timings = {"setup": 0.0, "simulate": 0.0, "readout": 0.0}
    errors: list[str] = []
    removal_step = np.full(len(agents), -1, dtype=np.int64)
    reason = ["not_removed"] * len(agents)
    t_setup = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        add = Path(tmp) / "vtypes.add.xml"
        write_vtypes(calibration, add, cfg)
        libsumo.start(["sumo", "-n", str(net_path), "-a", str(add), "--step-length", str(dt),
                       "--begin", f"{start_step * dt:.3f}", "--seed", str(int(cfg.seed)),
                       "--no-step-log", "true", "--no-warnings", "true",
                       "--time-to-teleport", str(cfg.time_to_teleport),
                       "--collision.action", "warn", "--default.speeddev", str(cfg.speed_dev),
                       "--insertion-checks", cfg.insertion_checks])
        try:
            if cfg.lights == "schedule":
                counters["lights_set"] = _apply_schedule(libsumo, net, period.lights,
                                                         start_step * dt)
            elif cfg.lights != "network":
                raise ValueError(f"SumoConfig.lights must be 'schedule' or 'network', "
                                 f"got {cfg.lights!r}")
            fits = calibration.by_type() if calibration is not None else {}
            v0 = [fits[n].params["v0"] if n in fits else DEFAULTS["v0"] for n in VEHICLE_TYPES]
            for v in agents:  # setup only: one route + one insertion per vehicle
                v = int(v)
                s0 = max(int(first[v]), start_step)
                pi = int(period.offset[v]) + s0 - int(first[v])
                prog = int(period.prog[pi])
                edges = route_edges(period, v, prog)
                if len(edges) == 0:
                    reason[slot[v]] = "rejected"
                    counters["rejected"] += 1
                    continue
                ids = [net.edge_ids[e] for e in edges]
                p0 = np.asarray(period.pos[pi], dtype=np.float64)
                k = int(period.vtype[v])
                lane, lpos, dist = lane_position(net, int(edges[0]), p0)
                full = route_edges(period, v)
                if dist > 1.5 and len(full) > len(edges):
                    # inside a junction (route points there belong to the edge entered):
                    # SUMO cannot insert on internal lanes; the end of the previous edge may
                    # be nearer than the start of the next one
                    prev = int(full[len(full) - len(edges) - 1])
                    lane2, lpos2, dist2 = lane_position(net, prev, p0)
                    if dist2 < dist:
                        edges = np.concatenate([[prev], edges])
                        ids = [net.edge_ids[prev]] + ids
                        lane, lpos = lane2, lpos2
                        counters["start_previous_edge"] += 1
                if cfg.centre:
                    lpos += VEHICLE_LENGTH_M[k] / 2
                lane_len = float(libsumo.lane.getLength(f"{ids[0]}_{lane}"))
                lpos = min(max(lpos, 0.1), lane_len)
                pd = np.asarray(period.pos[int(period.offset[v]) + int(period.n_steps[v]) - 1],
                                dtype=np.float64)
                _, apos, _ = lane_position(net, int(edges[-1]), pd)
                apos = apos + (VEHICLE_LENGTH_M[k] / 2 if cfg.centre else 0.0)
                if len(ids) == 1:
                    apos = max(apos, lpos + 0.1)
                # SUMO refuses a departure faster than the type's maximum (= IDM v0)
                v_dep = max(0.0, float(period.speed[pi]))
                if v_dep > v0[k] - 0.01:
                    v_dep = v0[k] - 0.01
                    counters["depart_speed_capped"] += 1
                try:
                    libsumo.route.add(f"r{v}", ids)
                    libsumo.vehicle.add(
                        f"v{v}", f"r{v}", typeID=VEHICLE_TYPES[k], depart=f"{s0 * dt:.3f}",
                        departLane=str(lane), departPos=f"{lpos:.2f}",
                        departSpeed=f"{v_dep:.2f}",
                        arrivalPos=f"{apos:.2f}")
                except libsumo.TraCIException as err:
                    errors.append(f"v{v}: {err}")
                    # a recorded route SUMO cannot drive (e.g. a missing connection): ask
                    # SUMO for a route between the same first and last edges
                    try:
                        r = libsumo.simulation.findRoute(ids[0], ids[-1], VEHICLE_TYPES[k])
                        if not r.edges:
                            raise libsumo.TraCIException("no route")
                        libsumo.route.add(f"r{v}b", list(r.edges))
                        libsumo.vehicle.add(
                            f"v{v}", f"r{v}b", typeID=VEHICLE_TYPES[k], depart=f"{s0 * dt:.3f}",
                            departLane="best", departPos=f"{lpos:.2f}",
                            departSpeed=f"{v_dep:.2f}")
                        counters["route_repaired"] += 1
                    except libsumo.TraCIException as err:
                        errors.append(f"v{v} (repair): {err}")
                        reason[slot[v]] = "rejected"
                        counters["rejected"] += 1
            timings["setup"] = time.perf_counter() - t_setup
            var = (libsumo.constants.VAR_POSITION, libsumo.constants.VAR_ANGLE)
            half = np.asarray(VEHICLE_LENGTH_M)[np.asarray(period.vtype)] / 2
            for k in range(T):
                t0 = time.perf_counter()
                # the k-th step call processes (inserts at) period step start_step + k
                libsumo.simulationStep()
                t1 = time.perf_counter()
                for vid in libsumo.simulation.getDepartedIDList():
                    libsumo.vehicle.subscribe(vid, var)
                    counters["inserted"] += 1
                for vid in libsumo.simulation.getArrivedIDList():
                    j = slot[int(vid[1:])]
                    removal_step[j] = start_step + k
                    reason[j] = "goal"
                counters["teleports"] += libsumo.simulation.getStartingTeleportNumber()
                counters["collisions"] += libsumo.simulation.getCollidingVehiclesNumber()
                res = libsumo.vehicle.getAllSubscriptionResults()
                if res:
                    veh = np.fromiter((int(i[1:]) for i in res), dtype=np.int64, count=len(res))
                    vals = np.array([(r[var[0]][0], r[var[0]][1], r[var[1]])
                                     for r in res.values()], dtype=np.float64)
                    xy = vals[:, :2]
                    if cfg.centre:  # SUMO angle: degrees clockwise from north
                        a = np.radians(vals[:, 2])
                        xy = xy - half[veh, None] * np.stack([np.sin(a), np.cos(a)], axis=1)
                    cols = np.fromiter((slot[int(v)] for v in veh), dtype=np.int64,
                                       count=len(veh))
                    pos[k, cols] = xy
                    counters["agent_steps"] += len(res)
                timings["simulate"] += t1 - t0
                timings["readout"] += time.perf_counter() - t1
        finally:
            libsumo.close()
    active = np.isfinite(pos).all(-1)
    counters["errors"] = errors[:20]  # the first insertion errors, for the report
    return SumoRollout(start_step=int(start_step),
                       steps=np.arange(start_step, start_step + T, dtype=np.int64),
                       agents=agents.astype(np.int64), pos=pos, active=active,
                       removal_step=removal_step, removal_reason=reason, counters=counters,
                       timings=timings, dt=dt)
