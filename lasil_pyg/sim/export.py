"""Export a :class:`~lasil_pyg.sim.simulator.Rollout` as raw pNEUMA CSV or SUMO FCD XML.

* pNEUMA: one line per vehicle (its active steps), lat/lon from the network's
  geo-reference, speed in km/h, longitudinal/lateral acceleration (m/s^2) along/across
  the direction of motion, time = period time (s). Readable by
  :func:`lasil_pyg.data.pneuma.read_pneuma_csv` and pNEUMA tools.
* FCD: SUMO's floating-car-data format (``<fcd-export><timestep time><vehicle id x y angle
  speed type [lane]/>``), the output of ``sumo --fcd-output``; sumolib, traceExporter and
  sumo-gui-side tools read it. Angles use SUMO's convention (degrees, 0 = north, clockwise).
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from lasil_pyg.data.cache import PeriodData
from lasil_pyg.features import VEHICLE_TYPES

SUMO_TYPE_NAMES: tuple[str, ...] = ("car", "taxi", "motorcycle", "bus", "MediumVehicle",
                                    "HeavyVehicle")
"""SUMO vType ids of ``VEHICLE_TYPES`` (those of the Athens ``vtypes.add.xml``)."""
assert len(SUMO_TYPE_NAMES) == len(VEHICLE_TYPES)


def _kinematics(rollout) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per [T, V_w]: speed (m/s), heading angle (rad, math convention), lon/lat acceleration.

    Velocity is the backward difference (forward at a vehicle's first step, 0 for a
    vehicle seen once); acceleration the difference of velocities, split along and across
    the direction of motion.
    """
    pos = rollout.pos.astype(np.float64)
    dt = float(rollout.dt)
    vel = np.full_like(pos, np.nan)
    vel[1:] = (pos[1:] - pos[:-1]) / dt
    fwd = np.full_like(pos, np.nan)
    fwd[:-1] = vel[1:]
    vel = np.where(np.isnan(vel), fwd, vel)
    vel = np.where(np.isnan(vel), 0.0, vel)
    speed = np.linalg.norm(vel, axis=-1)
    acc = np.zeros_like(vel)
    acc[1:] = (vel[1:] - vel[:-1]) / dt
    first = np.zeros(rollout.active.shape, dtype=bool)
    first[0] = rollout.active[0]
    first[1:] = rollout.active[1:] & ~rollout.active[:-1]
    acc[first] = 0.0
    # direction of motion; a standing vehicle keeps the last direction it moved in
    moving = speed > 1e-3
    ang = np.where(moving, np.arctan2(vel[..., 1], vel[..., 0]), np.nan)
    ang = _ffill(ang)
    ang = np.where(np.isnan(ang), 0.0, ang)
    c, s = np.cos(ang), np.sin(ang)
    lon_acc = acc[..., 0] * c + acc[..., 1] * s
    lat_acc = -acc[..., 0] * s + acc[..., 1] * c
    return speed, ang, lon_acc, lat_acc


def _ffill(a: np.ndarray) -> np.ndarray:
    """Forward-fill NaN along axis 0 (vectorised)."""
    t = np.arange(a.shape[0])[:, None] * np.ones(a.shape[1:], dtype=np.int64)
    idx = np.where(np.isnan(a), 0, t)
    np.maximum.accumulate(idx, axis=0, out=idx)
    out = np.take_along_axis(a, idx, axis=0)
    # positions before the first valid value stay NaN
    return out


def _geo(geo):
    if hasattr(geo, "xy_to_lonlat"):
        return geo
    if hasattr(geo, "require_geo"):
        return geo.require_geo()
    raise TypeError("rollout_to_pneuma_csv: geo must be a GeoReference or a RoadNetwork")


def rollout_to_pneuma_tracks(rollout, period: PeriodData, geo):
    """The rollout as :class:`~lasil_pyg.data.pneuma.PneumaTracks` (active points only)."""
    from lasil_pyg.data.pneuma import PneumaTracks

    geo = _geo(geo)
    speed, _, lon_acc, lat_acc = _kinematics(rollout)
    act = rollout.active.T  # [V_w, T], vehicle-major order of points
    v_idx, t_idx = np.nonzero(act)
    counts = act.sum(axis=1)
    keep = counts > 0
    offsets = np.concatenate([[0], np.cumsum(counts[keep])]).astype(np.int64)
    xy = rollout.pos[t_idx, v_idx].astype(np.float64)
    lon, lat = geo.xy_to_lonlat(xy[:, 0], xy[:, 1])
    sp = speed[t_idx, v_idx]
    # distance travelled: sum of step lengths within each vehicle's run
    step = np.zeros(len(t_idx))
    same = np.concatenate([[False], v_idx[1:] == v_idx[:-1]])
    step[same] = np.linalg.norm(xy[1:] - xy[:-1], axis=1)[same[1:]]
    owner = np.repeat(np.arange(int(keep.sum())), counts[keep])
    traveled = np.bincount(owner, weights=step, minlength=int(keep.sum()))
    avg_kmh = np.bincount(owner, weights=sp, minlength=int(keep.sum())) / np.maximum(
        counts[keep], 1) * 3.6
    agents = rollout.agents[keep]
    return PneumaTracks(
        track_id=np.asarray(period.track_id)[agents], vtype=np.asarray(period.vtype)[agents],
        traveled_d=traveled, avg_speed=avg_kmh, offsets=offsets, lat=lat, lon=lon,
        speed=sp * 3.6, lon_acc=lon_acc[t_idx, v_idx], lat_acc=lat_acc[t_idx, v_idx],
        time=rollout.steps[t_idx] * float(rollout.dt), source="lasil-pyg simulate")


def rollout_to_pneuma_csv(rollout, period: PeriodData, geo, path: str | Path,
                          decimals: dict | None = None) -> Path:
    """Write the rollout in the raw pNEUMA format (see the module docstring).

    Args:
        rollout: a simulator rollout.
        period: the period it was simulated on (track ids, types).
        geo: a ``GeoReference`` (or a ``RoadNetwork`` with one) for x/y -> lon/lat.
        path: output CSV.
        decimals: per-field decimals for :func:`write_pneuma_csv` (default: pNEUMA's).
    """
    from lasil_pyg.data.pneuma import DEFAULT_DECIMALS, write_pneuma_csv

    tracks = rollout_to_pneuma_tracks(rollout, period, geo)
    return write_pneuma_csv(path, tracks, DEFAULT_DECIMALS if decimals is None else decimals)


def rollout_to_fcd_xml(rollout, period: PeriodData, path: str | Path, network=None,
                       begin: float | None = None) -> Path:
    """Write the rollout as SUMO FCD XML (one ``<timestep>`` per rollout step).

    Args:
        rollout: a simulator rollout.
        period: its period (vehicle ids are the period's track ids, types SUMO vType ids).
        path: output ``.xml`` file.
        network: optional ``RoadNetwork``: adds each vehicle's nearest ``edge`` as the
            ``lane`` attribute (``<edge>_0``; the lane within the edge is not resolved).
        begin: only steps at or after this period time (s).
    """
    path = Path(path)
    speed, ang, _, _ = _kinematics(rollout)
    sumo_angle = np.mod(90.0 - np.degrees(ang), 360.0)
    ids = np.array([quoteattr(str(int(t))) for t in np.asarray(period.track_id)[rollout.agents]],
                   dtype=object)
    types = np.array([quoteattr(SUMO_TYPE_NAMES[int(c)])
                      for c in np.asarray(period.vtype)[rollout.agents]], dtype=object)
    lanes = None
    if network is not None:
        t_idx, v_idx = np.nonzero(rollout.active)
        edge, _ = network.nearest_edge(rollout.pos[t_idx, v_idx].astype(np.float64))
        lanes = np.full(rollout.active.shape, "", dtype=object)
        names = np.array([quoteattr(f"{e}_0") for e in network.edge_ids] + ['""'],
                         dtype=object)
        lanes[t_idx, v_idx] = names[np.where(edge >= 0, edge, len(network.edge_ids))]
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write('<?xml version="1.0" encoding="UTF-8"?>\n')
        fh.write('<fcd-export xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
                 'xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/fcd_file.xsd">\n')
        for k, step in enumerate(rollout.steps):
            t = float(step) * float(rollout.dt)
            if begin is not None and t < begin - 1e-9:
                continue
            j = np.flatnonzero(rollout.active[k])
            fh.write(f'    <timestep time="{t:.2f}">\n')
            xy = rollout.pos[k, j]
            rows = zip(ids[j], xy[:, 0].tolist(), xy[:, 1].tolist(), sumo_angle[k, j].tolist(),
                       types[j], speed[k, j].tolist(),
                       lanes[k, j] if lanes is not None else [None] * len(j))
            for vid, x, y, a, ty, sp, lane in rows:
                extra = f" lane={lane}" if lane else ""
                fh.write(f'        <vehicle id={vid} x="{x:.2f}" y="{y:.2f}" angle="{a:.2f}" '
                         f'type={ty} speed="{sp:.2f}"{extra}/>\n')
            fh.write("    </timestep>\n")
        fh.write("</fcd-export>\n")
    return path
