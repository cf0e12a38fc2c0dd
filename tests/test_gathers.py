"""The period gathers (lasil_pyg.scene.gathers): the one implementation behind expert scenes,
the simulator, prepare's route progress and LightSchedule.state."""

from __future__ import annotations

import numpy as np
import torch

from lasil_pyg.scene.gathers import RouteArrays, light_state, period_tensors, waypoint_stride
from lasil_pyg.sim.policies import LogReplayPolicy
from lasil_pyg.sim.simulator import SimConfig, Simulator


def _line_routes(lengths):
    """Straight routes along x, one point per metre, one row per length."""
    xy = torch.cat([torch.stack([torch.arange(n, dtype=torch.float32),
                                 torch.full((n,), float(r))], 1) for r, n in enumerate(lengths)])
    length = torch.tensor(lengths)
    start = torch.cumsum(length, 0) - length
    return RouteArrays(xy, torch.full((len(xy),), 3.0), torch.zeros(len(xy), dtype=torch.long),
                       start, length)


def test_waypoints_clamp_at_the_route_end_and_edge_at_progress():
    r = _line_routes([10, 50])
    rows, prog = torch.tensor([0, 1]), torch.tensor([4, 4])
    xy, width, edge = r.waypoints(rows, prog, 4, waypoint_stride(3.0, 1.0))
    assert xy[0, :, 0].tolist() == [7.0, 9.0, 9.0, 9.0]  # clamped to the last point
    assert xy[1, :, 0].tolist() == [7.0, 10.0, 13.0, 16.0] and (xy[1, :, 1] == 1).all()
    assert width.shape == (2, 4) and edge.tolist() == [0, 0]
    assert waypoint_stride(0.2, 1.0) == 1


def test_advance_is_monotone_and_bounded_by_the_distance_driven():
    r = _line_routes([100])
    rows = torch.tensor([0, 0, 0])
    prog = torch.tensor([10, 10, 10])
    pos = torch.tensor([[5.0, 0.0], [12.2, 0.0], [60.0, 0.0]])
    moved = torch.tensor([1.0, 2.2, 1.0])
    new = r.advance(rows, prog, pos, moved, 1.0, 20)
    # behind: stays; ahead: nearest; far ahead but moved 1 m: at most ceil(1) + 3 points
    assert new.tolist() == [10, 12, 14]


def test_follow_is_the_simulators_replayed_progress(toy):
    """prepare's ``prog`` (RouteArrays.follow from each track's first point) is what the
    simulator's progress becomes when it drives the recorded positions."""
    period, _ = toy
    pt = period_tensors(period)
    v = torch.arange(pt.n_vehicles)
    follow = pt.routes.follow(pt.pos, v, pt.offset, pt.prog[pt.offset].long(), pt.route_ds, 20)
    sim = Simulator(period, None, LogReplayPolicy(period), SimConfig())
    seen = []

    def check(s, simr):
        idx = torch.nonzero(simr.state == 1).squeeze(1)
        ci, ok = period.point_index(simr.veh_np[idx.numpy()], np.array([s + 1]))
        seen.append(simr.prog[idx].numpy()[ok[:, 0]] - follow.numpy()[ci[ok[:, 0], 0]])

    sim.run(int(period.first_step.min()), 150, callback=check)
    d = np.concatenate(seen)
    assert len(d) > 500 and (d == 0).all()


def test_select_keeps_each_rows_gathers():
    r = _line_routes([10, 50, 7])
    sub = r.select(torch.tensor([2, 0]))
    prog = torch.tensor([3, 8])
    a = sub.waypoints(torch.tensor([0, 1]), prog, 5, 2)
    b = r.waypoints(torch.tensor([2, 0]), prog, 5, 2)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_light_state_bounds_checks_edges():
    table = torch.tensor([[90.0, 10.0, 40.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    out = light_state(table, torch.tensor([0, 1, -1, 2, 99]), 15.0)
    assert out[0].tolist() == [2.0, 5.0, 90.0, 40.0]
    assert (out[1:] == 0).all()
    empty = light_state(table[:0], torch.tensor([0, -1]), 3.0)
    # a time per edge
    per = light_state(table, torch.tensor([0, 0]), torch.tensor([15.0, 55.0]))
    assert per[:, 0].tolist() == [2.0, 1.0] and per[:, 1].tolist() == [5.0, 5.0]
    assert empty.shape == (2, 4) and (empty == 0).all()
