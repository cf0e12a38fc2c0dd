"""Closed-loop simulator: log replay, entries/exits, guards, switches, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lasil_pyg.data.toy import make_toy_period
from lasil_pyg.sim.policies import (
    ConstantVelocityPolicy,
    LearnedPolicy,
    LogReplayPolicy,
    Observation,
)
from lasil_pyg.sim.simulator import REASONS, Episode, SimConfig, Simulator


@pytest.fixture(scope="module")
def toy_mod():
    return make_toy_period(n_vehicles=30, n_total_steps=200, seed=3)


class NoisyCV(ConstantVelocityPolicy):
    """Constant velocity plus Gaussian noise from the simulator's generator."""

    def __init__(self, std=0.3, lateral=0.0):
        super().__init__()
        self.std, self.lateral = std, lateral

    def plan(self, obs: Observation) -> torch.Tensor:
        base = super().plan(obs)
        noise = torch.randn(base.shape, generator=obs.generator, device=base.device)
        base = base + self.std * noise
        base[..., 1] += self.lateral
        return base


class NaNPolicy(ConstantVelocityPolicy):
    """Returns NaN/inf plans for every other agent."""

    def plan(self, obs):
        out = super().plan(obs)
        out[::2, 3] = float("nan")
        out[1::4, 0, 0] = float("inf")
        return out


def _check_lifecycle(ro, period):
    """Active runs are contiguous: entry .. removal (or the end); nobody vanishes."""
    T = ro.n_steps
    entered = ro.entry_step >= 0
    assert entered.all()
    for j in range(len(ro.agents)):
        a = ro.active[:, j]
        ks = np.flatnonzero(a)
        assert len(ks) and ks[0] == ro.entry_step[j] - ro.start_step
        assert (np.diff(ks) == 1).all(), "active run must be contiguous"
        if ro.removal_code[j] == 0:
            assert a[-1], "a vehicle not active at the end must have a removal reason"
            assert ro.removal_step[j] == -1
        else:
            assert ks[-1] == ro.removal_step[j] - ro.start_step
            assert ks[-1] < T
    assert np.isfinite(ro.pos[ro.active]).all()
    assert np.isnan(ro.pos[~ro.active]).all()


def test_log_replay_reproduces_log_exactly(toy_mod):
    period, road = toy_mod
    sim = Simulator(period, road, LogReplayPolicy(period), SimConfig(goal_threshold=0.0))
    ro = sim.run(0, period.n_total_steps - 1)
    rec = ro.recorded(period)
    np.testing.assert_array_equal(ro.active, ~np.isnan(rec[..., 0]))
    assert np.array_equal(ro.pos[ro.active], rec[ro.active])  # exact, not approximate
    assert len(ro.agents) == period.n_vehicles
    _check_lifecycle(ro, period)
    # everyone whose record ends inside the window left at its last recorded step
    ended = period.last_step[ro.agents] < ro.steps[-1]
    assert (ro.removal_step[ended] == period.last_step[ro.agents][ended]).all()
    assert set(np.array(ro.removal_reason)[ended]) == {"end_of_log"}


def test_log_replay_from_mid_period(toy_mod):
    period, road = toy_mod
    ro = Simulator(period, road, LogReplayPolicy(period)).run(60, 50)
    rec = ro.recorded(period)
    assert np.array_equal(ro.active, ~np.isnan(rec[..., 0]))
    assert np.array_equal(ro.pos[ro.active], rec[ro.active])
    assert ro.counters["initial"] == len(period.active_at(60))


def test_entries_exits_constant_velocity(toy_mod):
    period, road = toy_mod
    ro = Simulator(period, road, ConstantVelocityPolicy()).run(0, 180)
    _check_lifecycle(ro, period)
    assert ro.counters["entries"] + ro.counters["initial"] == len(ro.agents)
    assert (ro.removal_code > 0).any()
    assert set(ro.removal_reason) <= set(REASONS)
    gone = ro.removal_code == REASONS.index("goal")
    # goal exits happen within the threshold of the destination
    last = ro.pos[ro.removal_step[gone] - ro.start_step, np.flatnonzero(gone)]
    assert (np.linalg.norm(last - period.destination[ro.agents[gone]], axis=1) <= 10.0).all()
    v = ro.velocity()
    both = ro.active[1:] & ro.active[:-1]
    assert np.isfinite(v[1:][both]).all()


def test_end_of_route_removal():
    period, road = make_toy_period(n_vehicles=6, n_total_steps=120, seed=1)
    # destinations far off the route: vehicles drive off its end instead of reaching the goal
    period.pos = period.pos.copy()
    last = period.offset + period.n_steps - 1
    period.pos[last, 1] += 50.0
    ro = Simulator(period, None, ConstantVelocityPolicy(), SimConfig(lqr=False)).run(0, 119)
    _check_lifecycle(ro, period)
    assert "end_of_route" in ro.removal_reason


def test_nan_guard(toy_mod):
    period, road = toy_mod
    ro = Simulator(period, road, NaNPolicy()).run(0, 60)
    assert ro.counters["nan_guard"] > 0
    assert np.isfinite(ro.pos[ro.active]).all()
    _check_lifecycle(ro, period)


def test_constant_velocity_long_rollout_finite_and_flat_memory():
    period, road = make_toy_period(n_vehicles=60, n_total_steps=800, seed=5)
    ro = Simulator(period, road, ConstantVelocityPolicy(), SimConfig(memory_every=100)).run(
        0, 799)
    assert np.isfinite(ro.pos[ro.active]).all()
    mem = [m for _, m in ro.memory_mb]
    assert max(mem[1:]) - mem[1] < 30.0, mem


def test_seeded_reproducibility(toy_mod):
    period, road = toy_mod
    runs = [Simulator(period, road, NoisyCV(), SimConfig(seed=s)).run(10, 40) for s in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0].pos, runs[1].pos)
    assert not np.array_equal(np.nan_to_num(runs[0].pos), np.nan_to_num(runs[2].pos))


@pytest.mark.parametrize("project", [True, False])
def test_projection_switch(toy_mod, project):
    period, road = toy_mod
    cfg = SimConfig(project=project, lqr=False)
    ro = Simulator(period, road, NoisyCV(std=0.5, lateral=3.0), cfg).run(0, 60)
    d = road.distance_to_road(ro.pos[ro.active].reshape(-1, 2))
    if project:
        assert d.max() <= 1e-5
        assert ro.counters["offroad"] == 0
    else:
        assert d.max() > 1.5
        assert ro.counters["offroad"] > 0


def test_run_tests_off_road_once_at_the_end_as_step_does_each_step(toy_mod):
    """`run` defers the off-road test to one pass over the recorded moves: its counts and
    flags equal those of stepping by hand (SimState.offroad each step), in any chunking."""
    period, road = toy_mod
    cfg, policy = SimConfig(project=False, lqr=False, seed=4), NoisyCV(std=0.5, lateral=3.0)
    ref = Simulator(period, road, policy, cfg).run(0, 60)
    sim = Simulator(period, road, policy, cfg)
    state = sim.reset(0, 60)
    off_any, n_off = torch.zeros_like(state.offroad), 0
    while not state.done:
        state = sim.step(state)
        off_any |= state.offroad
        n_off += int(state.offroad.sum())
    got = sim.rollout()
    np.testing.assert_array_equal(got.pos, ref.pos)
    assert ref.counters["offroad"] == got.counters["offroad"] == n_off > 0
    np.testing.assert_array_equal(ref.offroad, off_any.numpy())
    np.testing.assert_array_equal(ref.offroad, got.offroad)
    # the same test over the finished episode in chunks of a few positions
    sim._counters["offroad"] = [0]
    sim._off_any.zero_()
    sim._offroad_of_moves(points_per_call=7)
    assert sim._counters["offroad"] == [n_off]
    np.testing.assert_array_equal(sim._off_any.numpy(), ref.offroad)


def test_lqr_switch_changes_motion(toy_mod):
    period, road = toy_mod
    a = Simulator(period, road, NoisyCV(std=1.0), SimConfig(lqr=True)).run(0, 40)
    b = Simulator(period, road, NoisyCV(std=1.0), SimConfig(lqr=False)).run(0, 40)
    # smoothing reduces the jerkiness of the noisy plans
    def acc(ro):
        v = ro.velocity()
        a_ = np.diff(v, axis=0)
        return np.nanmean(np.linalg.norm(a_, axis=-1))
    assert acc(a) < acc(b)


def test_waypoints_and_lights_are_the_route_gathers(toy_mod):
    period, road = toy_mod
    from lasil_pyg.scene import SceneConfig

    sim = Simulator(period, road, ConstantVelocityPolicy(), scene_cfg=SceneConfig())
    sim._setup([Episode(period, 20, 10)])
    idx = torch.arange(len(sim.veh_np))
    sim.prog = torch.randint(0, 300, (len(idx),), generator=torch.Generator().manual_seed(0))
    xy, w, e = sim.waypoints(idx)
    # reference: waypoint k is route point min(prog + 3 (k + 1), last) of the vehicle's route
    veh, prog = sim.veh_np, sim.prog.numpy()
    ahead = np.minimum(prog[:, None] + 3 * np.arange(1, 31), period.route_length[veh, None] - 1)
    ri = period.route_offset[veh, None] + ahead
    here = period.route_offset[veh] + np.minimum(prog, period.route_length[veh] - 1)
    np.testing.assert_array_equal(xy.numpy(), period.route_xy[ri])
    np.testing.assert_array_equal(w.numpy(), period.route_width[ri])
    np.testing.assert_array_equal(e.numpy(), period.route_edge[here])
    for t in (0.0, 13.2, 29.99, 30.0, 61.7):
        np.testing.assert_allclose(sim.light_state(e, t).numpy(),
                                   period.lights.state(period.route_edge[here], t), atol=1e-4)


class TinyGaussian(torch.nn.Module):
    """A GaussianPolicy stand-in: mean = waypoints ahead in the frame, small Cholesky."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(30, 20)

    def forward(self, data):
        from lasil_pyg.features import normalise_past

        n = data.past.shape[0]
        mean = self.lin(normalise_past(data.past, data.past_mask)).view(n, 10, 2)
        mean = mean + data.ctx[:, 6:36].view(n, 10, 3)[..., :2]
        tril = 0.2 * torch.eye(2).expand(n, 10, 2, 2)
        return mean, tril

    @staticmethod
    def sample(mean, scale_tril, k, generator=None):
        eps = torch.randn((k,) + mean.shape, generator=generator, device=mean.device)
        return mean + (scale_tril @ eps.unsqueeze(-1)).squeeze(-1)


def test_learned_policy_wrapper_scenes_and_reproducible(toy_mod):
    period, road = toy_mod
    from lasil_pyg.scene import SceneConfig

    torch.manual_seed(0)
    net = TinyGaussian()
    scfg = SceneConfig()
    cfg = SimConfig(record_scenes=True)
    ro = Simulator(period, road, LearnedPolicy(net, scfg), cfg, scfg).run(20, 15)
    assert len(ro.scenes) == 15
    assert np.isfinite(ro.pos[ro.active]).all()
    s0 = ro.scenes[0]
    assert s0.num_nodes == int(ro.active[0].sum()) - int(
        (ro.removal_step == ro.start_step).sum())
    # learner states are usable for training (not inference tensors), also when the caller
    # ran the simulator under torch.inference_mode
    out = net(s0)[0].sum()
    out.backward()
    with torch.inference_mode():
        ro_inf = Simulator(period, road, LearnedPolicy(net, scfg), cfg, scfg).run(20, 3)
    assert not ro_inf.scenes[0].past.is_inference()
    net(ro_inf.scenes[0])[0].sum().backward()
    assert ro.timings["policy"] > 0 and ro.timings["neighbours"] > 0
    # the thread's CPU time per stage, the neighbour search split out of the scene stage
    assert ro.cpu_timings.keys() == ro.timings.keys()
    assert ro.cpu_timings["policy"] > 0 and ro.cpu_timings["neighbours"] > 0
    ro2 = Simulator(period, road, LearnedPolicy(net, scfg), cfg, scfg).run(20, 15)
    np.testing.assert_array_equal(ro.pos, ro2.pos)
    mean = Simulator(period, road, LearnedPolicy(net, scfg), SimConfig(sample=False), scfg)
    assert not np.array_equal(np.nan_to_num(mean.run(20, 15).pos), np.nan_to_num(ro.pos))


def test_neighbour_stage_clock_is_per_thread():
    """The neighbour-stage clock counts the searches of its own thread only (the simulator's
    stage split must not pick up, or hide from, a simulator running in another thread), and
    an enclosing clock gets the inner one's seconds."""
    import threading

    from lasil_pyg.scene.graph import neighbour_graph, neighbour_search_clock

    pos = torch.rand(3000, 2, dtype=torch.float64) * 500
    started, done = threading.Event(), threading.Event()
    seen = {}

    def idle_clock():
        with neighbour_search_clock() as seconds:
            started.set()
            done.wait(60)
        seen["other"] = list(seconds)

    t = threading.Thread(target=idle_clock)
    t.start()
    started.wait(60)
    with neighbour_search_clock() as outer:
        with neighbour_search_clock() as inner:
            for _ in range(20):
                neighbour_graph(pos, 20.0, 6)
    done.set()
    t.join()
    assert seen["other"] == [0.0, 0.0]
    assert inner[0] > 0 and inner[1] > 0 and outer == inner


def test_bad_plan_shape_is_reported(toy_mod):
    period, road = toy_mod

    class Bad(ConstantVelocityPolicy):
        def plan(self, obs):
            return super().plan(obs)[:, :, :1]

    with pytest.raises(ValueError, match="plan must be"):
        Simulator(period, road, Bad()).run(60, 5)


def test_export_round_trip(toy_mod, tmp_path):
    period, road = toy_mod
    from lasil_pyg.data.pneuma import read_pneuma_csv
    from lasil_pyg.roads.geo import synthetic_georeference
    from lasil_pyg.sim.export import SUMO_TYPE_NAMES, rollout_to_fcd_xml, rollout_to_pneuma_csv

    ro = Simulator(period, road, ConstantVelocityPolicy()).run(40, 30)
    geo = synthetic_georeference((0.0, -10.0, 400.0, 10.0))
    path = rollout_to_pneuma_csv(ro, period, geo, tmp_path / "sim.csv")
    tracks = read_pneuma_csv(path)
    n_act = ro.active.sum(axis=0)
    assert len(tracks) == int((n_act > 0).sum())
    assert tracks.n_points == int(ro.active.sum())
    x, y = geo.lonlat_to_xy(tracks.lon, tracks.lat)
    v_idx, t_idx = np.nonzero(ro.active.T)
    ref = ro.pos[t_idx, v_idx]
    assert np.abs(np.stack([x, y], 1) - ref).max() < 0.2  # 6 decimals of a degree
    np.testing.assert_allclose(tracks.time, ro.steps[t_idx] * 0.4, atol=1e-6)
    np.testing.assert_array_equal(tracks.track_id, period.track_id[ro.agents[n_act > 0]])
    assert np.isfinite(tracks.speed).all() and (tracks.speed >= 0).all()
    # speeds are plausible against the positions (km/h)
    assert 10 < np.median(tracks.speed) < 80

    import sumolib

    fcd = rollout_to_fcd_xml(ro, period, tmp_path / "sim.fcd.xml")
    n = 0
    for k, ts in enumerate(sumolib.xml.parse(str(fcd), "timestep")):
        assert float(ts.time) == pytest.approx(ro.steps[k] * 0.4)
        vehicles = ts.vehicle if ts.hasChild("vehicle") else []
        assert len(vehicles) == int(ro.active[k].sum())
        for veh in vehicles:
            assert veh.type in SUMO_TYPE_NAMES
            assert 0.0 <= float(veh.angle) < 360.0
            n += 1
    assert n == int(ro.active.sum())
    # vehicles drive along +x: SUMO angle about 90 degrees
    angles = [float(v.angle) for ts in sumolib.xml.parse(str(fcd), "timestep")
              if ts.hasChild("vehicle") for v in ts.vehicle]
    assert abs(np.median(angles) - 90.0) < 5.0


def test_learned_gaussian_policy_rollout_finite_flat_memory(toy_mod):
    period, road = toy_mod
    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import SceneConfig

    torch.manual_seed(0)
    scfg = SceneConfig()
    pol = LearnedPolicy(GaussianPolicy(hidden=32), scfg)
    ro = Simulator(period, road, pol, SimConfig(memory_every=20), scfg).run(40, 100)
    assert np.isfinite(ro.pos[ro.active]).all()
    assert ro.counters["nan_guard"] == 0
    _check_lifecycle(ro, period)
    mem = [m for _, m in ro.memory_mb]
    assert max(mem[1:]) - mem[1] < 30.0, mem
    for stage in ("scene", "neighbours", "policy", "projection", "lqr", "bookkeeping"):
        assert ro.timings[stage] > 0


@pytest.mark.slow
def test_cli_simulate_smoke(tmp_path):
    """`lasil-pyg simulate` on a tiny cache (toy period + a netgenerate grid network)."""
    import json
    import subprocess

    import sumolib

    from lasil_pyg.cli import main
    from lasil_pyg.data.cache import CacheManifest, PeriodInfo

    period, _ = make_toy_period(n_vehicles=12, n_total_steps=120, seed=2)
    root = tmp_path / "cache"
    period.save(root / "periods" / "toy")
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", "2",
                    "--grid.length", "400", "-o", str(root / "net.net.xml")], check=True,
                   capture_output=True)
    CacheManifest([PeriodInfo("toy", "d0", "test", "toy.csv", period.n_vehicles, 120)],
                  network="net.net.xml").save(root / "manifest.json")
    out = tmp_path / "out"
    rc = main(["simulate", "--cache", str(root), "--period", "toy", "--start", "8",
               "--duration", "20", "--out", str(out), "--policy", "cv", "--export", "npz,fcd",
               "--no-progress"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_steps"] == 50 and summary["counters"]["nan_guard"] == 0
    with np.load(out / "rollout.npz") as f:
        assert f["pos"].shape == (51, summary["vehicles"], 2)
    assert (out / "simulated.fcd.xml").stat().st_size > 0


def test_reset_step_drive_the_simulator_like_run(toy):
    """`run` is `reset` + `step`: stepping by hand with the policy's own plans reproduces it,
    and a caller's plan (an RL agent's action) is what the vehicles execute."""
    from lasil_pyg.sim.simulator import SimConfig, Simulator

    period, road = toy
    policy = ConstantVelocityPolicy()
    ref = Simulator(period, road, policy, SimConfig(seed=3)).run(30, 25)
    sim = Simulator(period, road, policy, SimConfig(seed=3))
    state = sim.reset(30, 25)
    n_exit = 0
    positions = [state.position.clone()]
    off_any = torch.zeros_like(state.offroad)
    while not state.done:
        plan = policy.plan(state.obs) if state.obs is not None else None
        state = sim.step(state, plan)
        positions.append(state.position.clone())
        off_any |= state.offroad
        n_exit += int(state.exited.sum())
        assert state.obs is None or state.obs.n == state.slots.numel()
    got = sim.rollout()
    np.testing.assert_array_equal(got.pos, ref.pos)
    # SimState.position is the recorded position of every window vehicle at that step
    np.testing.assert_array_equal(torch.stack(positions).numpy(), got.pos)
    # SimState.offroad is the per-step off-road test the rollout accumulates
    np.testing.assert_array_equal(off_any.numpy(), got.offroad)
    np.testing.assert_array_equal(got.removal_code, ref.removal_code)
    assert n_exit == int((ref.removal_code > 0).sum())
    with pytest.raises(RuntimeError, match="episode is over"):
        sim.step(state)
    # an external plan: hold everyone in place (no post-processing moves a held vehicle)
    hold = Simulator(period, road, policy, SimConfig(lqr=False))
    s0 = hold.reset(30, 3)
    cur = s0.obs.current.clone()
    s1 = hold.step(s0, cur[:, None, :].expand(-1, 10, 2).contiguous())
    pos = hold.rollout().pos
    np.testing.assert_allclose(pos[1][s0.slots.numpy()], cur.numpy(), atol=1e-3)
    assert s1.step == 31


def _bits(t: torch.Tensor) -> np.ndarray:
    return t.contiguous().view(torch.int32).numpy()


@pytest.mark.parametrize("case", ["one", "replicas", "periods"])
def test_light_table_lookup_is_the_per_step_light_state_bit_for_bit(toy_mod, case):
    """The run's precomputed light states (Simulator._light_table) read back exactly what the
    per-step light_state call computes, sign of zero included, for every step of the run,
    edges with and without a light, unknown edges (-1, >= E), one episode, replicas and
    episodes of two periods with their own schedules, clocks and negative green starts."""
    from dataclasses import replace

    period, road = toy_mod
    gen = np.random.default_rng(7)
    n_e = len(period.lights.cycle)
    cycle = np.where(gen.random(n_e) < 0.5, gen.choice([45.0, 90.0], n_e), 0.0)
    lights = replace(period.lights, cycle=cycle, green_start=gen.uniform(-60, 60, n_e),
                     green_duration=gen.uniform(0, 40, n_e))  # unlit edges keep a duration
    period = replace(period, lights=lights)
    other = replace(period, period_id="other", lights=replace(
        lights, green_start=lights.green_start + 17.3, cycle=np.roll(cycle, 3)))
    sim = Simulator(period, road, ConstantVelocityPolicy())
    episodes = {"one": [Episode(period, 20, 40)],
                "replicas": [Episode(period, 20, 40, 0), Episode(period, 20, 40, 1)],
                "periods": [Episode(period, 20, 40), Episode(other, 33, 25),
                            Episode(period, 7, 31)]}[case]
    sim.reset_episodes(episodes)
    assert sim._light_lookup is not None
    idx = torch.arange(len(sim.agents))
    for k in range(0, 41):
        edge = torch.as_tensor(gen.integers(-3, n_e + 3, len(idx)))
        got = sim._light_of(idx, edge, 20 + k)
        lookup, sim._light_lookup = sim._light_lookup, None
        want = sim._light_of(idx, edge, 20 + k)
        sim._light_lookup = lookup
        np.testing.assert_array_equal(_bits(got), _bits(want))
    # a schedule the exactness argument does not cover gets no table (per-step calls)
    bad = replace(period, lights=replace(lights, green_duration=-lights.green_duration - 1))
    sim = Simulator(bad, road, ConstantVelocityPolicy())
    sim.reset(20, 5)
    assert sim._light_lookup is None


def test_light_table_respects_its_budget(toy_mod, monkeypatch):
    from lasil_pyg.sim import simulator as sim_mod

    period, road = toy_mod
    monkeypatch.setattr(sim_mod, "LIGHT_TABLE_BUDGET_MB", 0.0)
    a = Simulator(period, road, NoisyCV()).run(10, 30)
    assert Simulator(period, road, NoisyCV())._light_table([Episode(period, 10, 30)], 31) is None
    monkeypatch.undo()
    b = Simulator(period, road, NoisyCV()).run(10, 30)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.active, b.active)
