"""Map matching on a tiny netgenerate grid: straight, turning, U-turn, border-crossing tracks."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from lasil_pyg.roads.matching import MapMatcher
from lasil_pyg.roads.network import RoadNetwork


def make_grid(path, n: int = 3, length: float = 100.0, lanes: int = 2) -> RoadNetwork:
    sumolib = pytest.importorskip("sumolib")
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", str(n),
                    "--grid.length", str(length), "--default.lanenumber", str(lanes),
                    "--tls.guess", "true", "-o", str(path)],
                   check=True, capture_output=True)
    return RoadNetwork.load(path, use_cache=False)


def drive(net: RoadNetwork, route: list[int], lane: int = 0, speed: float = 10.0,
          noise: float = 0.5, rng=None, dt: float = 0.4) -> np.ndarray:
    """[T, 2] positions along the lane centre lines of ``route`` every ``dt`` s, plus noise."""
    rng = rng or np.random.default_rng(0)
    pts = []
    for e in route:
        lanes = np.flatnonzero(net.lane_edge == e)
        pts.append(net.lane_shape[lanes[min(lane, len(lanes) - 1)]][:, :2])
    poly = np.concatenate(pts)
    seg = np.hypot(*np.diff(poly, axis=0).T)
    poly = poly[np.concatenate([[True], seg > 1e-6])]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
    s = np.arange(0.0, cum[-1], speed * dt)
    xy = np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], axis=1)
    return xy + rng.normal(0.0, noise, xy.shape)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    net = make_grid(tmp_path_factory.mktemp("grid") / "grid.net.xml")
    return net, MapMatcher(net)


def ids(net, route):
    return [net.edge_ids[e] for e in route]


def test_turning_route_exact(grid):
    net, m = grid
    ix = net.edge_index
    route = [ix["A0A1"], ix["A1B1"], ix["B1B2"], ix["B2C2"]]
    res = m.match(drive(net, route, noise=1.0))
    assert res.ok and res.reason == ""
    assert res.route == route
    # connected in the network
    assert all(net.is_connected(a, b) for a, b in zip(res.route[:-1], res.route[1:]))
    assert res.edge_per_step.shape == res.dist_per_step.shape == res.lane_per_step.shape
    assert set(res.edge_per_step.tolist()) <= set(route)
    assert float(np.median(res.dist_per_step)) < 2.0
    # per-step edges follow the route order (monotone occurrences)
    assert (np.diff(res.occ_per_step) >= 0).all()
    # lanes belong to the step's edge
    assert (net.lane_edge[res.lane_per_step] == res.edge_per_step).all()


def test_u_turn(grid):
    net, m = grid
    ix = net.edge_index
    route = [ix["A0A1"], ix["A1B1"], ix["B1A1"], ix["A1A2"]]
    res = m.match(drive(net, route, noise=0.5))
    assert ids(net, res.route) == ["A0A1", "A1B1", "B1A1", "A1A2"]


def test_two_way_street_heading(grid):
    """Opposite directions of one street are a few metres apart: heading decides."""
    net, m = grid
    ix = net.edge_index
    fwd = m.match(drive(net, [ix["A1B1"], ix["B1C1"]], noise=1.0))
    bwd = m.match(drive(net, [ix["C1B1"], ix["B1A1"]], noise=1.0))
    assert ids(net, fwd.route) == ["A1B1", "B1C1"]
    assert ids(net, bwd.route) == ["C1B1", "B1A1"]


def test_border_crossing_track(grid):
    """A track entering from beyond the network edge and leaving it again."""
    net, m = grid
    ix = net.edge_index
    route = [ix["A0B0"], ix["B0B1"], ix["B1C1"]]
    xy = drive(net, route, noise=0.5)
    d0 = (xy[1] - xy[0]) / np.linalg.norm(xy[1] - xy[0])
    d1 = (xy[-1] - xy[-2]) / np.linalg.norm(xy[-1] - xy[-2])
    pre = xy[0] - d0 * np.arange(60.0, 0.0, -4.0)[:, None]
    post = xy[-1] + d1 * np.arange(4.0, 80.0, 4.0)[:, None]
    res = m.match(np.concatenate([pre, xy, post]))
    assert res.route == route  # no edges invented for the off-network ends
    assert res.dist_per_step[0] > 40 and res.dist_per_step[-1] > 40  # reported, not hidden
    inner = res.dist_per_step[len(pre):len(pre) + len(xy)]
    assert np.median(inner) < 1.5


def test_stationary_then_moving_and_no_cycles(grid):
    net, m = grid
    ix = net.edge_index
    route = [ix["B0B1"], ix["B1B2"]]
    xy = drive(net, route, noise=0.3)
    rng = np.random.default_rng(3)
    xy = np.concatenate([xy[:1] + rng.normal(0, 0.5, (150, 2)), xy])  # waits 60 s
    res = m.match(xy)
    assert res.route == route
    assert len(set(res.route)) == len(res.route)


def test_off_network_and_tiny_tracks(grid):
    net, m = grid
    far = np.array([[5000.0, 5000.0], [5010.0, 5000.0], [5020.0, 5000.0]])
    res = m.match(far)
    assert not res.ok and "off-network" in res.reason
    assert (res.edge_per_step == -1).all()
    one = m.match(drive(net, [net.edge_index["A0A1"]])[:1])
    assert one.ok and one.route == [net.edge_index["A0A1"]]


def test_batch_equals_single_and_accuracy(grid):
    net, m = grid
    rng = np.random.default_rng(7)
    tracks, truth = [], []
    for _ in range(40):
        r = [int(rng.integers(net.n_edges))]
        for _ in range(3):
            nxt = [int(x) for x in net.successors(r[-1])
                   if net.edge_to[x] != net.edge_from[r[-1]]]  # no U-turns here
            if not nxt:
                break
            r.append(int(rng.choice(nxt)))
        truth.append(r)
        tracks.append(drive(net, r, lane=int(rng.integers(2)), speed=rng.uniform(3, 14),
                            noise=1.0, rng=rng))
    batch = m.match_many(tracks)
    assert [b.route for b in batch[:5]] == [m.match(t).route for t in tracks[:5]]
    tp = sum(len(set(b.route) & set(t)) for b, t in zip(batch, truth))
    fp = sum(len(set(b.route) - set(t)) for b, t in zip(batch, truth))
    fn = sum(len(set(t) - set(b.route)) for b, t in zip(batch, truth))
    assert tp / (tp + fp) >= 0.97 and tp / (tp + fn) >= 0.97
