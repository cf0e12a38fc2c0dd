"""``lasil-pyg whatif``: the paper's road-shape change experiment.

The learned simulator is run for the long-term horizon on every test period twice: on the
cache's network and on a modified network (``--net``, e.g. a lane removed or a road
reshaped in netedit). On the modified network every vehicle keeps its recorded entry
(time, position, speed) and its route *edges*; the route polyline (waypoints, widths) is
rebuilt on the modified geometry (``RoadNetwork.route_polyline``), and the projection /
off-road surface is the modified one. Vehicles whose route uses an edge the modified net
lacks keep their original polyline. The output are maps of the change (modified -
original) of mean density (veh/km) and mean speed (m/s) per edge, on the edges both nets
share (by id), and a JSON with the numbers. A modified net that shares no edge id with the
cache's is refused before any rollout; ``flags`` in the JSON (also printed) lists what makes
the result suspect: few shared edges, no rebuilt route, the NaN guard, agents faster than
40 m/s, no vehicle entered.

``--seeds K`` runs K rollouts per net and period (seeds ``--seed .. --seed + K - 1``, as
replicas of one simulator state: :meth:`~lasil_pyg.sim.simulator.Simulator.run_replicas`).
Seed ``k`` on the modified net is compared with seed ``k`` on the base net (common random
numbers), the maps are the mean change over seeds, and the JSON adds the change per seed and
its spread, so a change smaller than the seed-to-seed spread is visible as such.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from lasil_pyg import metrics as M
from lasil_pyg import validation as V


def reroute_period(period, net_old, net_new):
    """A copy of ``period`` whose route polylines are rebuilt on ``net_new`` (see module doc).

    Returns ``(PeriodData, n_rerouted)``.
    """
    from scipy.spatial import cKDTree

    from lasil_pyg.baselines.sumo import route_edges

    xy_l, w_l, e_l, off = [], [], [], [0]
    prog = np.asarray(period.prog).copy()
    edge = np.full(len(period.edge), -1, dtype=np.int32)
    n_new = 0
    for v in range(period.n_vehicles):  # setup only: one polyline per vehicle
        ids = [net_old.edge_ids[e] for e in route_edges(period, v)]
        a, b = int(period.route_offset[v]), int(period.route_offset[v + 1])
        new = None
        if ids and all(i in net_new.edge_index for i in ids):
            try:
                new = net_new.route_polyline([net_new.edge_index[i] for i in ids],
                                             ds=period.route_ds)
            except ValueError:
                new = None
        if new is not None:
            xy, w, e = new[0], new[1], new[2]
            n_new += 1
        else:
            xy, w = np.asarray(period.route_xy[a:b]), np.asarray(period.route_width[a:b])
            old = np.asarray(period.route_edge[a:b])
            e = np.array([net_new.edge_index.get(net_old.edge_ids[k], -1) if k >= 0 else -1
                          for k in old], dtype=np.int32)
        o, n = int(period.offset[v]), int(period.n_steps[v])
        pts = np.asarray(period.pos[o:o + n], dtype=np.float64)
        prog[o:o + n] = cKDTree(np.asarray(xy, dtype=np.float64)).query(pts)[1]
        edge[o:o + n] = np.asarray(e)[prog[o:o + n]]
        xy_l.append(np.asarray(xy, dtype=np.float32))
        w_l.append(np.asarray(w, dtype=np.float32))
        e_l.append(np.asarray(e, dtype=np.int32))
        off.append(off[-1] + len(xy))
    # the light schedule is per edge index: carry it over by edge id
    idx = np.array([net_old.edge_index.get(i, -1) for i in net_new.edge_ids])
    lights = period.lights
    from lasil_pyg.roads.schedule import LightSchedule

    def pick(a):
        return np.where(idx >= 0, np.asarray(a)[np.maximum(idx, 0)], 0.0)

    new_lights = LightSchedule(pick(lights.cycle), pick(lights.green_start),
                               pick(lights.green_duration))
    out = replace(period, prog=prog.astype(np.int32), edge=edge,
                  route_offset=np.asarray(off, dtype=np.int64),
                  route_xy=np.concatenate(xy_l), route_width=np.concatenate(w_l),
                  route_edge=np.concatenate(e_l), lights=new_lights)
    out.validate()
    return out, n_new


def mean_maps(rollout, net) -> dict[str, np.ndarray]:
    """Per-edge mean (over steps) density (veh/km) and speed (m/s) of a rollout on ``net``."""
    pos = np.asarray(rollout.pos, dtype=np.float64)
    e = M.assign_edges(pos, lambda p: net.nearest_edge(p)[0])
    lane = np.asarray(net.edge_lane_length, dtype=np.float64)
    dens = M.edge_density(e, lane).mean(0)
    spd, _ = M.edge_mean_speed(e, M.speeds(pos), n_edges=net.n_edges)
    return {"density": dens, "speed": _nanmean_rows(spd)}


def rollout_flags(rollout, label: str) -> list[str]:
    """Why one what-if rollout is not a normal result: NaN guard, overspeed, nothing entered."""
    from lasil_pyg.evaluate import FLAG_OVERSPEED_SHARE

    pos = np.asarray(rollout.pos, dtype=np.float64)
    flags = []
    nan = int((getattr(rollout, "counters", {}) or {}).get("nan_guard", 0))
    if nan:
        flags.append(f"{label}: NaN guard fired {nan} times")
    share = M.overspeed_share(pos)
    if np.isfinite(share) and share > FLAG_OVERSPEED_SHARE:
        flags.append(f"{label}: {100 * share:.2g} % of agent-steps faster than "
                     f"{M.PHYSICAL_SPEED_MAX_MS:.0f} m/s (peak {M.peak_speed(pos):.0f} m/s)")
    if not M.present(pos).any():
        flags.append(f"{label}: no vehicle entered")
    return flags


def _rollouts(fn, period, start: int, n: int, seeds: list[int]) -> list:
    """One rollout per seed: as replicas of one simulator state when ``fn`` offers it."""
    if len(seeds) > 1 and hasattr(fn, "many"):
        return fn.many(period, start, n, seeds)
    return [fn(period, start, n, s) for s in seeds]


def _nanmean_rows(d: np.ndarray) -> np.ndarray:
    """[K, E] -> [E] mean over rows ignoring NaN (NaN where a column has no value)."""
    with np.errstate(invalid="ignore"):
        cnt = np.isfinite(d).sum(0)
        return np.where(cnt > 0, np.nansum(d, 0) / np.maximum(cnt, 1), np.nan)


def shared_edges(net_old, net_new, new_path: str | Path = "--net") -> np.ndarray:
    """[E_new] index into ``net_old`` of each edge of ``net_new`` (by id), -1 where new.

    Raises:
        ValueError: the nets share no edge id: ``net_new`` is not a modification of
            ``net_old`` and every change map would be empty.
    """
    idx = np.array([net_old.edge_index.get(i, -1) for i in net_new.edge_ids], dtype=np.int64)
    if not (idx >= 0).any():
        raise ValueError(f"{new_path}: shares no edge id with the cache's network "
                         f"({net_old.n_edges} edges, e.g. {list(net_old.edge_ids[:3])}): it is "
                         "not a modification of that network; edit a copy of the cache's "
                         "network.net.xml")
    return idx


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--net", required=True, help="the modified SUMO network (.net.xml)")
    parser.add_argument("--seconds", type=V.sim_seconds, default=800.0)
    parser.add_argument("--seed", type=V.seed, default=0)
    parser.add_argument("--seeds", type=V.positive_int, default=1,
                        help="rollouts per net and period (seeds --seed .. --seed + K - 1)")
    parser.add_argument("--out", default="results/whatif")
    parser.add_argument("--device", type=V.device, default="cpu")


def run(args: argparse.Namespace) -> int:
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.evaluate import learned_method
    from lasil_pyg.figures import change_maps
    from lasil_pyg.roads.network import RoadNetwork

    cache = Cache(args.cache)
    net_old = RoadNetwork.load(cache.network_path)
    net_new = RoadNetwork.load(args.net)
    idx = shared_edges(net_old, net_new, args.net)  # refused before any rollout
    shared = idx >= 0
    flags = []
    if shared.mean() < 0.5:
        flags.append(f"only {int(shared.sum())} of the modified net's {net_new.n_edges} edges "
                     "exist in the cache's network")
    old_fn = learned_method(args.ckpt, net_old, args.device)
    new_fn = learned_method(args.ckpt, net_new, args.device)
    horizon = int(round(args.seconds / 0.4))
    seeds = [int(args.seed) + k for k in range(int(args.seeds))]
    maps_old, maps_new = [], []  # [period][seed] -> maps
    for pid in cache.period_ids("test"):
        period = cache.period(pid)
        start = int(np.min(period.first_step))
        n = min(horizon, period.n_total_steps - start - 1)
        if n < 10:
            continue
        moved, n_rerouted = reroute_period(period, net_old, net_new)
        print(f"period {pid}: {n} steps; {n_rerouted}/{period.n_vehicles} routes rebuilt on "
              f"the modified net")
        if n_rerouted == 0 and period.n_vehicles:
            flags.append(f"period {pid}: no route could be rebuilt on the modified net")
        ros_old = _rollouts(old_fn, period, start, n, seeds)
        ros_new = _rollouts(new_fn, moved, start, n, seeds)
        for seed, ro_old, ro_new in zip(seeds, ros_old, ros_new):
            tag = f"period {pid}" + (f", seed {seed}" if len(seeds) > 1 else "")
            flags += rollout_flags(ro_old, f"{tag}, base net")
            flags += rollout_flags(ro_new, f"{tag}, modified net")
        maps_old.append([mean_maps(r, net_old) for r in ros_old])
        maps_new.append([mean_maps(r, net_new) for r in ros_new])
    if not maps_old:
        raise SystemExit(f"{cache.root}: no test period long enough")
    per_seed = {}  # key -> [K, E] change of seed k (mean over periods)
    with np.errstate(invalid="ignore"):
        for key in ("density", "speed"):
            d = np.full((len(seeds), net_new.n_edges), np.nan)
            for k in range(len(seeds)):
                old = _nanmean_rows(np.stack([m[k][key] for m in maps_old]))
                new = _nanmean_rows(np.stack([m[k][key] for m in maps_new]))
                d[k, shared] = new[shared] - old[idx[shared]]
            per_seed[key] = d
    delta = {key: _nanmean_rows(d) for key, d in per_seed.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png = change_maps(delta["density"], delta["speed"], net_new, out / "whatif_change.png",
                      f"{Path(args.net).name} vs {cache.network_path.name}")
    ids = net_new.edge_ids
    order = np.argsort(-np.nan_to_num(np.abs(delta["density"])))[:10]
    report = {"modified_net": str(args.net), "edges_shared": int(shared.sum()),
              "edges_only_in_modified": [ids[i] for i in np.flatnonzero(~shared)],
              "largest_density_changes": {ids[i]: float(delta["density"][i]) for i in order},
              "mean_abs_density_change": float(np.nanmean(np.abs(delta["density"]))),
              "mean_abs_speed_change": float(np.nanmean(np.abs(delta["speed"]))),
              "seeds": seeds,
              "mean_abs_density_change_per_seed": [
                  float(np.nanmean(np.abs(d))) for d in per_seed["density"]],
              "mean_abs_speed_change_per_seed": [
                  float(np.nanmean(np.abs(d))) for d in per_seed["speed"]],
              "flags": flags}
    if len(seeds) > 1:  # seed-to-seed spread of the change on the edges reported above
        spread = np.nanstd(per_seed["density"], axis=0, ddof=1)
        report["largest_density_changes_std"] = {ids[i]: float(spread[i]) for i in order}
    (out / "whatif.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    for flag in flags:
        print(f"FLAGGED: {flag}")
    print(f"wrote {png}")
    return 0
