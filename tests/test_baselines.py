"""IDM calibration (recovers known parameters) and the SUMO baseline on a tiny network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lasil_pyg.baselines import idm


def _synthetic_samples(true: dict[str, float], vtype: int, n: int = 4000, seed: int = 0):
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.0, 16.0, n)
    gap = np.where(rng.random(n) < 0.3, np.inf, rng.uniform(2.0, 60.0, n))
    dv = np.where(np.isfinite(gap), rng.normal(0.0, 2.0, n), 0.0)
    p = {k: torch.tensor(val, dtype=torch.float64) for k, val in true.items()}
    acc = idm.idm_acceleration(p, torch.tensor(v), torch.tensor(gap), torch.tensor(dv)).numpy()
    return idm.IDMSamples(np.full(n, vtype), v, acc, gap, dv)


def test_fit_recovers_known_parameters():
    true = {"v0": 12.0, "a_max": 1.2, "b": 2.5, "s0": 1.5, "T": 1.0}
    s = _synthetic_samples(true, vtype=0)
    fit = idm.fit_idm(s, 0, iters=1500, lr=0.05)
    assert fit.fitted and fit.mse < 0.01 * fit.mse_constant
    for k in ("v0", "a_max", "s0", "T"):
        assert fit.params[k] == pytest.approx(true[k], rel=0.15), k
    assert fit.at_bound == []


def test_bound_flag_and_unfitted_types():
    true = {"v0": 29.99, "a_max": 1.0, "b": 2.0, "s0": 2.0, "T": 1.0}
    s = _synthetic_samples(true, vtype=2)
    s.speed = s.speed * 0.3  # far below v0: v0 is unidentifiable, pushed by noise only
    s.accel = np.full_like(s.accel, 8.0)  # above the a_max bound: a_max must end on it
    s.gap[:] = np.inf
    fit = idm.fit_idm(s, 2, iters=800)
    assert "a_max" in fit.at_bound
    cal = idm.IDMCalibration([idm.fit_idm(s, k) for k in range(6)])
    assert sum(f.fitted for f in cal.fits) == 1
    assert "not fitted" in cal.table()


def test_samples_from_toy_period(toy):
    period, _ = toy
    s = idm.idm_samples(period)
    assert len(s.speed) > 1000
    assert np.isfinite(s.accel).all() and np.isfinite(s.speed).all()
    has = np.isfinite(s.gap)
    assert has.any() and (~has).any()
    assert (s.gap[has] > 0).all()
    cal = idm.calibrate([period], iters=200)
    assert len(cal.fits) == 6
    assert all(np.isfinite(f.mse) for f in cal.fits if f.fitted)


# ------------------------------------------------------------------ SUMO
def _grid_net(tmp_path):
    import subprocess

    from sumolib import checkBinary

    out = tmp_path / "grid.net.xml"
    subprocess.run([checkBinary("netgenerate"), "--grid", "--grid.number", "3",
                    "--grid.length", "150", "--default.lanenumber", "2", "--tls.guess", "true",
                    "--no-turnarounds", "true", "-o", str(out)],
                   check=True, capture_output=True)
    return out


def _period_on_net(net, n_vehicles=12, n_total_steps=200, seed=0):
    """Vehicles driving their route polylines at constant speed (a 'recorded' period)."""
    from lasil_pyg.data.cache import PeriodData
    from lasil_pyg.roads.schedule import LightSchedule

    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("track", "vtype", "first", "n", "off", "pos", "speed", "edge",
                            "prog", "rxy", "rw", "re")}
    roff, p = [0], 0
    for v in range(n_vehicles):
        # a random 3-edge route through the grid
        for _ in range(100):
            e = [int(rng.integers(net.n_edges))]
            while len(e) < 3:
                succ = net.successors(e[-1])
                if len(succ) == 0:
                    break
                e.append(int(rng.choice(succ)))
            if len(e) == 3:
                break
        xy, w, re, _ = net.route_polyline(e, ds=1.0)
        speed = rng.uniform(5.0, 10.0)
        idx = np.arange(0, len(xy) - 1, speed * 0.4).astype(np.int64)
        first = int(rng.integers(0, 60))
        n = min(len(idx), n_total_steps - first)
        idx = idx[:n]
        cols["track"].append(v + 1)
        cols["vtype"].append(int(rng.integers(0, 3)))
        cols["first"].append(first)
        cols["n"].append(n)
        cols["off"].append(p)
        p += n
        cols["pos"].append(xy[idx])
        cols["speed"].append(np.full(n, speed))
        cols["edge"].append(re[idx])
        cols["prog"].append(idx)
        cols["rxy"].append(xy)
        cols["rw"].append(w)
        cols["re"].append(re)
        roff.append(roff[-1] + len(xy))
    cat = {k: np.concatenate(v) for k, v in cols.items() if k in
           ("pos", "speed", "edge", "prog", "rxy", "rw", "re")}
    period = PeriodData(
        period_id="grid", n_total_steps=n_total_steps,
        track_id=np.array(cols["track"], dtype=np.int64),
        vtype=np.array(cols["vtype"], dtype=np.int8),
        first_step=np.array(cols["first"], dtype=np.int32),
        n_steps=np.array(cols["n"], dtype=np.int32),
        offset=np.array(cols["off"], dtype=np.int64),
        pos=cat["pos"].astype(np.float32), speed=cat["speed"].astype(np.float32),
        edge=cat["edge"].astype(np.int32), prog=cat["prog"].astype(np.int32),
        route_offset=np.array(roff, dtype=np.int64), route_xy=cat["rxy"].astype(np.float32),
        route_width=cat["rw"].astype(np.float32), route_edge=cat["re"].astype(np.int32),
        lights=LightSchedule.empty(net.n_edges))
    period.validate()
    return period


@pytest.fixture
def grid(tmp_path):
    from lasil_pyg.roads.network import RoadNetwork

    path = _grid_net(tmp_path)
    net = RoadNetwork.load(path, use_cache=False)
    return path, net, _period_on_net(net)


def test_route_edges_unique_consecutive(grid):
    _, net, period = grid
    from lasil_pyg.baselines.sumo import route_edges

    e = route_edges(period, 0)
    assert len(e) == 3 and (np.diff(e) != 0).all()
    for a, b in zip(e[:-1], e[1:]):
        assert net.is_connected(int(a), int(b))


def test_sumo_run_short_term_starts_from_record(grid):
    from lasil_pyg import metrics as M
    from lasil_pyg.baselines.sumo import SumoConfig, run_sumo

    path, net, period = grid
    start = 70
    ro = run_sumo(period, net, path, None, start, 50, SumoConfig(lights="network"))
    assert ro.pos.shape == (51, len(ro.agents), 2)
    rec = ro.recorded(period)
    at_start = M.present(rec[0])
    assert at_start.any()
    # the start state is the recorded one (up to the lane centre offset)
    d = np.linalg.norm(ro.pos[0, at_start] - rec[0, at_start], axis=-1)
    assert np.nanmax(d) < 2.5, d
    # SUMO vehicles stay on the road and the metrics run on the output
    assert M.offroad_rate(ro.pos.astype(np.float64), net) == 0.0
    assert np.isfinite(M.position_rmse(ro.pos, rec))
    assert ro.counters["rejected"] == 0
    assert "goal" in ro.removal_reason
