"""Metrics: exact self-scores on recorded data and hand-checked values on tiny arrays."""

from __future__ import annotations

import numpy as np
import pytest

from lasil_pyg import metrics as M


def _toy_grid(toy):
    period, road = toy
    steps = np.arange(period.n_total_steps)
    agents = np.arange(period.n_vehicles)
    return period, road, M.recorded_grid(period, steps, agents)


def _edge_fn(road):
    return lambda p: (p[:, 0] >= road.length / 2).astype(np.int64)


def test_recorded_grid_matches_period(toy):
    period, _, rec = _toy_grid(toy)
    v = 3
    s0, n = int(period.first_step[v]), int(period.n_steps[v])
    o = int(period.offset[v])
    np.testing.assert_allclose(rec[s0:s0 + n, v], period.pos[o:o + n])
    assert np.isnan(rec[:s0, v]).all() and np.isnan(rec[s0 + n:, v]).all()


def test_record_against_itself_is_exactly_zero(toy):
    period, road, rec = _toy_grid(toy)
    # push one vehicle 5 m off the road for 10 steps so the off-road rate is not trivially 0
    rec = rec.copy()
    v = int(np.argmax(period.n_steps))
    s0 = int(period.first_step[v])
    rec[s0:s0 + 10, v, 1] += 9.0
    n_off = 10
    expected_off = n_off / M.present(rec).sum()

    short = M.short_term_scores(np.stack([rec, rec]), rec, road)
    assert short["pos_rmse"] == 0.0
    assert short["vel_rmse"] == 0.0
    # minADE scores agents present at every step: on the whole period none is, so score the
    # window of the longest-lived vehicle
    w = slice(s0, s0 + int(period.n_steps[v]))
    assert M.min_ade(np.stack([rec[w], rec[w]]), rec[w]) == 0.0
    assert short["offroad"] == pytest.approx(expected_off, abs=0)
    assert M.offroad_rate(rec, road) == pytest.approx(expected_off, abs=0)

    lane_len = np.array([400.0, 400.0])
    long = M.long_term_scores(rec, rec, road, _edge_fn(road), lane_len,
                              vtype=period.vtype, destination=period.destination)
    assert long["density_rmse"] == 0.0
    assert long["speed_rmse"] == 0.0
    assert long["offroad"] == pytest.approx(expected_off, abs=0)
    for k in ("speed", "acceleration", "jerk", "gap"):
        assert long[f"w1_{k}"] == 0.0 and long[f"jsd_{k}"] == 0.0
    assert long["reached"] == 1.0


def test_position_velocity_rmse_values():
    T, A = 5, 3
    rec = np.zeros((T, A, 2))
    rec[..., 0] = np.arange(T)[:, None] * 4.0  # 10 m/s
    sim = rec.copy()
    sim[:, 0, 1] += 3.0  # agent 0 is 3 m off laterally
    sim[:, 1, 0] += 4.0  # agent 1 is 4 m ahead
    # per step sqrt((9 + 16 + 0) / 3)
    assert M.position_rmse(sim, rec) == pytest.approx(np.sqrt(25 / 3))
    assert M.velocity_rmse(sim, rec) == pytest.approx(0.0)
    # velocity: agent 2 twice as fast in sim -> 10 m/s error on 1 of 3 agents
    sim2 = rec.copy()
    sim2[:, 2, 0] *= 2
    assert M.velocity_rmse(sim2, rec) == pytest.approx(np.sqrt(100 / 3))
    # absent agents are skipped and steps with nobody are not averaged
    sim[:, 2] = np.nan
    assert M.position_rmse(sim, rec) == pytest.approx(np.sqrt(25 / 2))


def test_min_ade_is_a_minimum_per_agent():
    T, A = 4, 2
    rec = np.zeros((T, A, 2))
    sims = np.zeros((2, T, A, 2))
    sims[0, :, 0, 0] = 1.0  # rollout 0: agent 0 off by 1, agent 1 off by 5
    sims[0, :, 1, 0] = 5.0
    sims[1, :, 0, 0] = 3.0  # rollout 1: agent 0 off by 3, agent 1 off by 2
    sims[1, :, 1, 0] = 2.0
    assert M.min_ade(sims, rec) == pytest.approx((1.0 + 2.0) / 2)
    # the paper's rule: only agents present at every step of every rollout count
    sims[1, :, 1] = np.nan  # agent 1 absent in rollout 1: it is not scored at all
    assert M.min_ade(sims, rec) == pytest.approx(1.0)
    sims[1, :, 1] = 2.0
    sims[0, 3, 1] = np.nan  # missing at one step of one rollout is enough to drop it
    assert M.min_ade(sims, rec) == pytest.approx(1.0)
    sims[:, :, 0] = np.nan
    assert np.isnan(M.min_ade(sims, rec))


def test_position_rmse_is_pooled_over_agents_and_steps():
    """The paper's RMSE pools agent-steps; the old per-step mean of RMSEs differs here."""
    T, A = 2, 4
    rec = np.zeros((T, A, 2))
    sim = np.full((T, A, 2), np.nan)
    sim[0, 0] = (6.0, 0.0)  # step 0: one agent 6 m off
    sim[1] = 0.0  # step 1: four agents exact
    assert M.position_rmse(sim, rec) == pytest.approx(np.sqrt(36 / 5))  # not (6 + 0) / 2
    rec_v = np.zeros((3, 2, 2))
    rec_v[:, :, 0] = np.arange(3)[:, None] * 4.0  # 10 m/s
    sim_v = rec_v.copy()
    sim_v[2, 0, 0] += 4.0  # agent 0: 10 m/s too fast on the second difference only
    assert M.velocity_rmse(sim_v, rec_v) == pytest.approx(np.sqrt(100 / 4))


def test_long_term_counts_only_points_within_a_road_width():
    """A vehicle far off the road adds to no edge's density (it used to count on the
    nearest edge, which hid excursions), but it does count as off-road."""
    class _Road:
        def distance_to_road(self, p):
            return np.maximum(np.abs(p[:, 1]) - 2.0, 0.0)

    def edge_fn(p):  # two edges along x; distance = off the 4 m wide road
        return (p[:, 0] >= 100).astype(np.int64), np.maximum(np.abs(p[:, 1]) - 2.0, 0.0)

    T = 3
    rec = np.zeros((T, 2, 2))
    rec[:, 0, 0], rec[:, 1, 0] = 50.0, 150.0
    sim = rec.copy()
    sim[:, 1, 1] = 30.0  # agent 1 is 28 m off the road next to edge 1
    lane = np.array([100.0, 100.0])
    s = M.long_term_scores(sim, rec, _Road(), edge_fn, lane, extended=False)
    # edge 1: record 10 veh/km, simulation 0 (the off-road vehicle is on no edge)
    assert s["density_rmse"] == pytest.approx(np.sqrt((0 + 10.0 ** 2) / 2))
    assert s["offroad"] == pytest.approx(0.5)
    ids = M.assign_edges(sim, edge_fn, M.ON_EDGE_TOLERANCE_M)
    assert (ids[:, 1] == -1).all() and (ids[:, 0] == 0).all()
    assert (M.assign_edges(sim, edge_fn)[:, 1] == 1).all()  # nearest edge, however far


def test_long_term_scores_take_the_callers_edge_queries():
    """Passing the edge queries and leader gaps the caller already made gives the same
    scores without a single ``edge_fn`` call (evaluate_long reuses them for its maps and
    samples)."""
    rng = np.random.default_rng(0)
    T, A = 12, 5
    rec = np.cumsum(rng.normal(0.0, 1.0, (T, A, 2)), axis=0) + [120.0, 0.0]
    rec[:3, 0] = np.nan  # an agent entering late
    sim = rec + rng.normal(0.0, 2.0, rec.shape)
    sim[5:, 2, 1] += 30.0  # off the road from step 5
    calls = []

    def edge_fn(p):
        calls.append(len(p))
        return (p[:, 0] >= 120).astype(np.int64), np.maximum(np.abs(p[:, 1]) - 2.0, 0.0)

    class _Road:
        def distance_to_road(self, p):
            return np.maximum(np.abs(p[:, 1]) - 2.0, 0.0)

    lane = np.array([100.0, 100.0])
    ref = M.long_term_scores(sim, rec, _Road(), edge_fn, lane, vtype=np.zeros(A, np.int64))
    assert len(calls) == 2
    near = M.nearest_edges(sim, edge_fn)
    rec_edges = M.assign_edges(rec, edge_fn, M.ON_EDGE_TOLERANCE_M)
    calls.clear()
    vt = np.zeros(A, np.int64)
    got = M.long_term_scores(sim, rec, _Road(), edge_fn, lane, vtype=vt,
                             sim_nearest=near, rec_edges=rec_edges,
                             sim_gaps=M.leader_gaps(sim, vt), rec_gaps=M.leader_gaps(rec, vt))
    assert calls == []
    assert got.keys() == ref.keys()
    for k in ref:
        assert got[k] == ref[k] or (np.isnan(got[k]) and np.isnan(ref[k])), k
    assert ref["offroad"] > 0  # the off-road excursion is seen
    np.testing.assert_array_equal(M.on_road_edges(*near),
                                  M.assign_edges(sim, edge_fn, M.ON_EDGE_TOLERANCE_M))


def test_density_and_speed():
    # 3 agents, edge 0 (lane length 500 m) has 2 of them at step 0
    edge = np.array([[0, 0, 1], [0, 1, -1]])
    lane = np.array([500.0, 250.0])
    d = M.edge_density(edge, lane)
    np.testing.assert_allclose(d, [[4.0, 4.0], [2.0, 4.0]])
    d2 = d.copy()
    d2[0, 0] = 7.0
    assert M.density_rmse(d2, d) == pytest.approx((np.sqrt(9 / 2) + 0) / 2)
    assert M.density_rmse(d2, d, area=np.array([False, True])) == 0.0
    speed = np.array([[10.0, 20.0, 5.0], [1.0, 2.0, 3.0]])
    mean, cnt = M.edge_mean_speed(edge, speed, n_edges=2)
    np.testing.assert_allclose(mean, [[15.0, 5.0], [1.0, 2.0]])
    other = mean.copy()
    other[0, 1] = np.nan  # edge 1 empty in sim at step 0: not compared there
    other[1, 0] = 4.0
    assert M.speed_rmse(other, mean) == pytest.approx((0.0 + np.sqrt(9 / 2)) / 2)


def test_speeds_and_kinematics():
    T = 6
    pos = np.zeros((T, 1, 2))
    pos[:, 0, 0] = 0.5 * 2.0 * (np.arange(T) * 0.4) ** 2  # a = 2 m/s^2
    v = M.speeds(pos)
    assert np.isfinite(v).all()
    k = M.kinematics(pos)
    np.testing.assert_allclose(k["acceleration"], 2.0, atol=1e-9)
    np.testing.assert_allclose(k["jerk"], 0.0, atol=1e-6)


def test_leader_gap_and_collisions():
    T = 3
    pos = np.full((T, 3, 2), np.nan)
    x = np.arange(T)[:, None] * 2.0
    pos[:, 0] = np.concatenate([x, np.zeros_like(x)], 1)          # follower
    pos[:, 1] = np.concatenate([x + 20.0, np.zeros_like(x)], 1)   # leader 20 m ahead
    pos[:, 2] = np.concatenate([x + 10.0, np.full_like(x, 8.0)], 1)  # other lane, not leader
    g = M.leader_gaps(pos)
    np.testing.assert_allclose(g[:, 0], 20.0 - 4.5)
    assert np.isnan(g[:, 1]).all()
    c = M.collision_rate(pos)
    assert c["rate"] == 0.0
    # move the leader into the follower at step 1 only: collision counted at that step only
    pos[1, 1, 0] = pos[1, 0, 0] + 3.0
    c = M.collision_rate(pos)
    assert c["pairs_per_step"] == pytest.approx(1 / 3)
    assert c["rate"] == pytest.approx(2 / 9)
    # rotated boxes side by side, 2 m apart: no overlap (widths 1.8)
    pos2 = np.zeros((2, 2, 2))
    pos2[:, :, 0] = [[0.0, 0.0], [1.0, 1.0]]
    pos2[:, 1, 1] = 2.0
    assert M.collision_rate(pos2)["rate"] == 0.0


def test_distribution_distance():
    rng = np.random.default_rng(0)
    a = rng.normal(10, 1, 20000)
    d = M.distribution_distance(a + 1.0, a, M.DEFAULT_BINS["speed"])
    assert d["w1"] == pytest.approx(1.0, abs=0.05)
    assert 0 < d["jsd"] < 1
    same = M.distribution_distance(a, a, M.DEFAULT_BINS["speed"])
    assert same == {"w1": 0.0, "jsd": 0.0}


def test_stuck_and_reached():
    T = 400  # 160 s
    pos = np.zeros((T, 2, 2))
    pos[:, 1, 0] = np.arange(T) * 4.0
    assert M.stuck_vehicles(pos) == 1
    dest = np.array([[0.0, 0.0], [0.0, 0.0]])
    assert M.destination_reached_share(pos, dest) == 0.5
