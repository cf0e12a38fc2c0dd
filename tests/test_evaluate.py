"""Evaluation protocols on a tiny on-disk cache (grid net): log replay scores exactly 0,
the SUMO baseline runs through the same code, tables show mean ± std over seeds."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from lasil_pyg import evaluate as ev


@pytest.fixture
def grid_cache(tmp_path):
    return _grid_cache(tmp_path, ("train", "test"))


def _grid_cache(tmp_path, splits: tuple[str, ...]):
    """A cache of periods on a small grid network, one per split in ``splits`` (lengths
    160, 150, 140, ... steps)."""
    from test_baselines import _grid_net, _period_on_net

    from lasil_pyg.data.cache import Cache, CacheManifest, PeriodInfo
    from lasil_pyg.roads.network import RoadNetwork

    net_path = _grid_net(tmp_path)
    net = RoadNetwork.load(net_path, use_cache=False)
    root = tmp_path / "cache"
    infos = []
    for k, split in enumerate(splits):
        p = _period_on_net(net, n_vehicles=10, n_total_steps=160 - 10 * k, seed=k)
        p.period_id = f"p{k}"
        p.save(root / "periods" / p.period_id)
        infos.append(PeriodInfo(p.period_id, "d0", split, f"p{k}.csv", p.n_vehicles,
                                p.n_total_steps))
    shutil.copy(net_path, root / "network.net.xml")
    CacheManifest(periods=infos, network="network.net.xml",
                  extra={"synthetic": True}).save(root / "manifest.json")
    cache = Cache(root)
    return cache, RoadNetwork.load(cache.network_path, use_cache=False)


def _replay(net):
    from lasil_pyg.sim.policies import LogReplayPolicy
    from lasil_pyg.sim.simulator import SimConfig, Simulator

    def rollout(period, start, n, seed):
        return Simulator(period, net, LogReplayPolicy(period), SimConfig(seed=seed)).run(start, n)

    return rollout


def test_log_replay_scores_zero_and_table(grid_cache, tmp_path):
    cache, net = grid_cache
    cfg = ev.EvalConfig(n_scenes=3, n_rollouts=2, short_s=8.0, long_s=40.0)
    results, details = ev.evaluate_methods(cache, {"log": _replay(net)}, net, "all", [0, 1],
                                           cfg, log=None)
    r = results["log"]
    assert r["short"]["pos_rmse"] == [0.0, 0.0]
    assert r["short"]["vel_rmse"] == [0.0, 0.0]
    assert r["short"]["min_ade"] == [0.0, 0.0]
    assert r["long"]["density_rmse"] == [0.0, 0.0]
    assert r["long"]["speed_rmse"] == [0.0, 0.0]
    assert r["long"]["offroad"] == [0.0, 0.0]
    table = ev.write_results(results, tmp_path / "out", "grid", synthetic=ev.is_synthetic(cache))
    assert "Synthetic" in table and "| log |" in table and "± 0" in table
    js = json.loads((tmp_path / "out" / "results.json").read_text())
    assert js["synthetic"] and js["results"]["log"]["long"]["density_rmse"]["mean"] == 0.0
    d = details["log"][0]
    assert d.maps["density"].shape == (net.n_edges,)
    np.testing.assert_allclose(d.maps["density"], d.rec_maps["density"])
    assert len(d.runtime) == 3 * 2 + 1


def test_sumo_through_the_same_protocol(grid_cache, tmp_path):
    from lasil_pyg.baselines.cli import calibrate_cache
    from lasil_pyg.figures import write_all

    cache, net = grid_cache
    cal = calibrate_cache(cache, tmp_path / "out", iters=100, log=None)
    assert (tmp_path / "out" / "idm_calibration.md").is_file()
    cfg = ev.EvalConfig(n_scenes=2, n_rollouts=2, short_s=8.0, long_s=40.0)
    methods = {"log": _replay(net), "SUMO": ev.sumo_method(net, cache.network_path, cal)}
    results, details = ev.evaluate_methods(cache, methods, net, "all", [0], cfg, log=None)
    s = results["SUMO"]
    for k in ("pos_rmse", "vel_rmse", "min_ade", "offroad"):
        assert np.isfinite(s["short"][k][0]), k
    assert s["short"]["pos_rmse"][0] > 0.0
    assert s["short"]["min_ade"][0] <= s["short"]["pos_rmse"][0] * 2
    for k in ("density_rmse", "speed_rmse", "offroad", "w1_speed", "collision"):
        assert np.isfinite(s["long"][k][0]), k
    paths = write_all(details, net, tmp_path / "out")
    assert all(p.is_file() and p.stat().st_size > 1000 for p in paths)


def test_whatif_reroute_on_same_net_is_identity(grid_cache):
    from lasil_pyg.whatif import mean_maps, reroute_period

    cache, net = grid_cache
    p = cache.period("p1")
    q, n = reroute_period(p, net, net)
    assert n == p.n_vehicles
    np.testing.assert_allclose(q.route_xy, p.route_xy, atol=1e-4)
    np.testing.assert_array_equal(q.route_edge, p.route_edge)
    np.testing.assert_array_equal(q.prog, p.prog)

    class _R:  # a rollout-like object: the record itself
        pos = None

    from lasil_pyg import metrics as M

    r = _R()
    r.pos = M.recorded_grid(p, np.arange(p.n_total_steps), np.arange(p.n_vehicles))
    maps = mean_maps(r, net)
    assert maps["density"].shape == (net.n_edges,) and (maps["density"] >= 0).all()
    assert np.nanmax(maps["speed"]) < 12.0


def test_baseline_sumo_command(grid_cache, tmp_path, capsys):
    from lasil_pyg.cli import main

    cache, _ = grid_cache
    out = tmp_path / "sumo"
    assert main(["baseline", "sumo", "--cache", str(cache.root), "--scenes", "1",
                 "--rollouts", "2", "--long-seconds", "20", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "IDM calibration" in text and "| SUMO |" in text
    res = json.loads((out / "results.json").read_text())["results"]["SUMO"]
    assert res["long"]["density_rmse"]["mean"] is not None
    assert (out / "idm_calibration.json").is_file()
    # --resume: the stored seed is taken back (same calibration, cache and settings)
    assert main(["baseline", "sumo", "--cache", str(cache.root), "--scenes", "1",
                 "--rollouts", "2", "--long-seconds", "20", "--out", str(out),
                 "--resume"]) == 0
    assert "[SUMO] seed 0: resumed from" in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["results"]["SUMO"] == res


def test_interrupted_evaluation_exits_130_and_points_at_resume(grid_cache, tmp_path, capsys):
    """The helper behind `evaluate` / `baseline sumo` (whose --resume the test above runs):
    an interrupt exits with status 130 and names the folder and --resume."""
    cache, net = grid_cache

    def interrupted(period, start, n, seed):
        raise KeyboardInterrupt

    interrupted.fingerprint = {"kind": "test"}
    cfg = ev.EvalConfig(n_scenes=1, n_rollouts=1, short_s=4.0, long_s=8.0)
    with pytest.raises(SystemExit) as exc:
        ev.evaluate_resumable(cache, {"m": interrupted}, net, "all", [0], cfg,
                              tmp_path / "out", resume=False, command="baseline sumo")
    assert exc.value.code == 130
    err = capsys.readouterr().err
    assert "baseline sumo: interrupted" in err and "--resume" in err
    assert str(tmp_path / "out" / "partial") in err


def test_batched_short_term_equals_one_rollout_at_a_time(grid_cache):
    """A learned method's short-term rollouts stepped together (the default) score exactly
    as when run one at a time (`--no-batched`)."""
    import torch

    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import SceneConfig
    from lasil_pyg.sim.policies import LearnedPolicy
    from lasil_pyg.sim.simulator import SimConfig

    cache, net = grid_cache
    torch.manual_seed(0)
    scene_cfg = SceneConfig(origin_noise_std=1.0)
    method = ev.policy_method(LearnedPolicy(GaussianPolicy(16), scene_cfg), net, SimConfig())
    cfg = ev.EvalConfig(n_scenes=2, n_rollouts=3, short_s=4.0, long_s=8.0)
    together = ev.evaluate_short(cache, method, cfg, 0, net, log=None)
    alone = ev.evaluate_short(cache, method, replace(cfg, batched=False), 0, net, log=None)
    assert together.keys() == alone.keys()
    for k in together:
        assert together[k] == pytest.approx(alone[k], rel=1e-4, abs=1e-4, nan_ok=True), k


def _same_scores(a: dict, b: dict) -> None:
    """Scores of rollouts equal up to floating-point summation order, which 100 closed-loop
    steps grow to ~1e-3 m in places (as tests/test_batched.py allows for positions); the
    binned distribution distances (JSD / W1 of acceleration and jerk, second and third
    differences of positions) feel that as a sample crossing a bin edge."""
    assert a.keys() == b.keys()
    for k, v in a.items():
        tol = 5e-3 if k.startswith(("jsd_", "w1_")) else 1e-3
        assert v == pytest.approx(b[k], rel=1e-3, abs=tol, nan_ok=True), k


def test_long_term_rollouts_step_together_and_score_as_one_at_a_time(tmp_path, monkeypatch):
    """A learned method's long-term rollouts of every test period and seed run as episodes
    of one simulator (one `episodes` call while they fit the memory budget), and every seed
    scores as its one-at-a-time rollouts do (`batched=False`), with one seed or several."""
    import torch

    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import SceneConfig
    from lasil_pyg.sim.policies import LearnedPolicy
    from lasil_pyg.sim.simulator import SimConfig

    cache, net = _grid_cache(tmp_path, ("train", "test", "test"))  # two test periods
    torch.manual_seed(0)
    scene_cfg = SceneConfig(origin_noise_std=1.0)
    method = ev.policy_method(LearnedPolicy(GaussianPolicy(16), scene_cfg), net, SimConfig())
    calls = []
    episodes = method.episodes

    def counted(jobs):
        calls.append([(p.period_id, x) for p, _, _, x in jobs])
        return episodes(jobs)

    method.episodes = counted
    cfg = ev.EvalConfig(n_scenes=1, n_rollouts=1, short_s=4.0, long_s=40.0)
    pids = cache.period_ids("test")
    assert len(pids) >= 2
    for seeds in ([0, 1, 2], [7]):
        calls.clear()
        together, det = ev.evaluate_methods(cache, {"m": method}, net, "long", seeds, cfg,
                                            log=None)
        assert calls == [[(pid, x) for pid in pids for x in seeds]]
        assert all(len(r.runtime) == len(pids) for r in det["m"])
        calls.clear()
        alone, _ = ev.evaluate_methods(cache, {"m": method}, net, "long", seeds,
                                       replace(cfg, batched=False), log=None)
        assert calls == []
        _same_scores(together["m"]["long"], alone["m"]["long"])
    three, _ = ev.evaluate_methods(cache, {"m": method}, net, "long", [0, 1, 2], cfg, log=None)
    assert three["m"]["long"]["density_rmse"][0] != three["m"]["long"]["density_rmse"][1]
    # a memory budget smaller than one rollout: one rollout per batch, the same scores
    monkeypatch.setattr(ev, "LONG_REPLICA_BUDGET_MB", 1e-6)
    calls.clear()
    small, _ = ev.evaluate_methods(cache, {"m": method}, net, "long", [0, 1, 2], cfg, log=None)
    assert calls == [[(pid, x)] for pid in pids for x in [0, 1, 2]]
    _same_scores(small["m"]["long"], three["m"]["long"])


def test_long_term_queries_each_position_set_once(grid_cache, monkeypatch):
    """The long-term protocol asks for the nearest edges, the leader gaps and the headings of
    the simulation and of the record once per test period (scores, maps, samples, leader
    search and collision proxy share them); a replay's maps and samples equal the record's."""
    cache, net = grid_cache
    calls = []
    nearest_edge = net.nearest_edge

    def counted(p):
        calls.append(len(p))
        return nearest_edge(p)

    monkeypatch.setattr(net, "nearest_edge", counted)
    gap_calls = []
    leader_gaps = ev.M.leader_gaps

    def counted_gaps(*a, **k):
        gap_calls.append(1)
        return leader_gaps(*a, **k)

    monkeypatch.setattr(ev.M, "leader_gaps", counted_gaps)
    heading_calls = []
    headings = ev.M.headings
    monkeypatch.setattr(ev.M, "headings", lambda *a, **k: (heading_calls.append(1),
                                                           headings(*a, **k))[1])
    cfg = ev.EvalConfig(n_scenes=1, n_rollouts=1, short_s=8.0, long_s=40.0)
    result = ev.MethodResult()
    scores = ev.evaluate_long(cache, _replay(net), cfg, 0, net, result, log=None)
    assert len(calls) == 2 * len(cache.period_ids("test"))
    assert len(gap_calls) == 2 * len(cache.period_ids("test"))
    # the simulation's headings once for its leader search and collision proxy, the record's
    # once for its leader search
    assert len(heading_calls) == 2 * len(cache.period_ids("test"))
    np.testing.assert_array_equal(result.samples["gap"], result.samples["rec_gap"])
    assert scores["density_rmse"] == 0.0
    for k in ("density", "speed"):
        np.testing.assert_array_equal(result.maps[k], result.rec_maps[k])
    assert np.nansum(result.rec_maps["density"]) > 0


def _cv(net):
    from lasil_pyg.sim.policies import ConstantVelocityPolicy
    from lasil_pyg.sim.simulator import SimConfig, Simulator

    def rollout(period, start, n, seed):
        return Simulator(period, net, ConstantVelocityPolicy(), SimConfig(seed=seed)).run(start, n)

    return rollout


def test_record_side_is_computed_once_per_window_for_all_methods_and_seeds(grid_cache,
                                                                           monkeypatch):
    """The record's grid, edges and leader gaps of a test-period window are computed once per
    evaluation and reused by every method and seed (same scores as recomputing them)."""
    cache, net = grid_cache
    n_periods = len(cache.period_ids("test"))
    calls = []
    nearest_edge = net.nearest_edge
    monkeypatch.setattr(net, "nearest_edge", lambda p: (calls.append(len(p)), nearest_edge(p))[1])
    cfg = ev.EvalConfig(n_scenes=1, n_rollouts=1, short_s=8.0, long_s=40.0, batched=False)
    methods = {"log": _replay(net), "cv": _cv(net)}
    shared, _ = ev.evaluate_methods(cache, methods, net, "long", [0, 1], cfg, log=None)
    # 2 methods x 2 seeds simulations per period + the record once per period
    assert len(calls) == (2 * 2 + 1) * n_periods
    calls.clear()
    monkeypatch.setattr(ev, "RECORD_CACHE_BUDGET_MB", 0.0)  # nothing kept: all recomputed
    alone, _ = ev.evaluate_methods(cache, methods, net, "long", [0, 1], cfg, log=None)
    assert len(calls) == 2 * 2 * 2 * n_periods
    assert json.dumps(shared, sort_keys=True) == json.dumps(alone, sort_keys=True)
    assert shared["log"]["long"]["density_rmse"] == [0.0, 0.0]
    assert shared["cv"]["long"]["density_rmse"][0] > 0


def test_record_side_entries_are_exact_and_read_only(grid_cache):
    cache, net = grid_cache
    pid = cache.period_ids("test")[0]
    period = cache.period(pid)
    steps, agents = np.arange(0, 30), np.arange(period.n_vehicles)
    vtype = np.asarray(period.vtype)
    record = ev.RecordSide()
    rec, edges, gaps = record.get(pid, period, steps, agents, net.nearest_edge, vtype, True)
    again = record.get(pid, period, steps, agents, net.nearest_edge, vtype, True)
    assert record.hits == 1 and all(a is b for a, b in zip(again, (rec, edges, gaps)))
    with pytest.raises(ValueError, match="read-only"):
        rec[0, 0, 0] = 1.0
    # another window's agents (same period, steps and count): recomputed, not reused
    other = record.get(pid, period, steps, agents[::-1], net.nearest_edge, vtype[::-1], True)
    assert record.hits == 1
    np.testing.assert_array_equal(other[0], rec[:, ::-1])
    # a budget too small for the window: computed each time, never kept
    small = ev.RecordSide(budget_mb=0.0)
    small.get(pid, period, steps, agents, net.nearest_edge, vtype, False)
    assert small.used == 0 and small.get(pid, period, steps, agents, net.nearest_edge,
                                         vtype, False)[2] is None and small.hits == 0
