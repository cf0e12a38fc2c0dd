"""Light schedules from tlLogic and estimated from start/stop events of a known program."""

from __future__ import annotations

import re
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from lasil_pyg.features import LIGHT_GREEN, LIGHT_RED
from lasil_pyg.roads import lights as L
from lasil_pyg.roads.network import RoadNetwork


@pytest.fixture(scope="module")
def grid_path(tmp_path_factory):
    sumolib = pytest.importorskip("sumolib")
    path = tmp_path_factory.mktemp("lights") / "grid.net.xml"
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", "3",
                    "--grid.length", "100", "--default.lanenumber", "2", "--tls.guess", "true",
                    "-o", str(path)], check=True, capture_output=True)
    return path


def test_schedule_from_network_offset_and_shift(grid_path, tmp_path):
    net = RoadNetwork.load(grid_path, use_cache=False)
    base = L.schedule_from_network(net)
    lit = np.flatnonzero(base.has_light)
    assert len(lit) > 0
    prog = next(iter(net.tl_programs.values()))
    assert np.allclose(base.cycle[lit], prog.cycle)
    assert (base.green_duration[lit] > 0).all() and (base.green_duration[lit] < prog.cycle).all()
    # SUMO: first phase starts at sim time `offset`; period time = sumo time - shift
    text = re.sub(r'offset="0"', 'offset="10"', grid_path.read_text())
    shifted_path = tmp_path / "off.net.xml"
    shifted_path.write_text(text)
    net2 = RoadNetwork.load(shifted_path, use_cache=False)
    s2 = L.schedule_from_network(net2, time_shift=25.0)
    want = np.mod(base.green_start[lit] + 10.0 - 25.0, base.cycle[lit])
    assert np.allclose(s2.green_start[lit], want)
    # state query agrees with the phases: the edge is green right after its green start
    st = s2.state(lit, s2.green_start[lit] + 0.5)
    assert (st[:, 0] == LIGHT_GREEN).all()
    st = s2.state(lit, s2.green_start[lit] + s2.green_duration[lit] + 0.5)
    assert (st[:, 0] == LIGHT_RED).all()


def test_longest_window():
    dur = np.array([10.0, 3.0, 20.0, 3.0, 5.0])
    green = np.array([True, False, True, False, True])
    # windows: [0,10) and [36,41)+[0,10) circular = 15 s starting at 36, vs 20 s at 13
    assert L._longest_window(green, dur) == (13.0, 20.0)
    green = np.array([True, False, False, False, True])
    assert L._longest_window(green, dur) == (36.0, 15.0)
    assert L._longest_window(np.zeros(5, bool), dur) is None


def _events_from_truth(truth, edges, horizon, rng, p_queue=0.8):
    """Simulated queues: stops during red, starts cascading from green onset (+1 s)."""
    ee, tt, kk = [], [], []
    for e in edges:
        c, g, gd = truth.cycle[e], truth.green_start[e], truth.green_duration[e]
        for k in range(-1, int(horizon / c) + 2):
            gs = g + k * c
            if rng.random() > p_queue:
                continue
            nq = int(rng.integers(1, 6))
            stops = gs + gd + 1.5 + np.sort(rng.uniform(0, c - gd - 2, nq))
            starts = gs + 1.0 + 1.8 * np.arange(nq) + rng.normal(0, 0.3, nq)
            ee += [e] * (2 * nq)
            tt += list(stops) + list(starts)
            kk += [L.STOP] * nq + [L.START] * nq
    t = np.array(tt)
    m = (t > 0) & (t < horizon)
    return L.LightEvents(np.array(ee)[m], t[m], np.array(kk, np.int8)[m])


def test_estimate_recovers_known_program(grid_path):
    net = RoadNetwork.load(grid_path, use_cache=False)
    truth = L.schedule_from_network(net, time_shift=37.0)
    lit = np.flatnonzero(truth.has_light)
    ev = _events_from_truth(truth, lit, 900.0, np.random.default_rng(0))
    est = L.estimate_from_events(net, ev, start_delay=1.0)
    assert np.allclose(est.cycle[lit], truth.cycle[lit])
    acc = L.schedule_accuracy(est, truth, None, 0.0, 900.0)
    assert acc >= 0.95
    # a wrong schedule scores badly: the measure can fail
    wrong = L.LightSchedule(truth.cycle, truth.green_start + 45.0, truth.green_duration)
    assert L.schedule_accuracy(wrong, truth, None, 0.0, 900.0) < 0.3


def test_fit_phase_prefers_right_cycle():
    obs = 13.0 + 45.0 * np.arange(20) + np.random.default_rng(1).normal(0, 0.4, 20)
    p45, s45 = L.fit_phase(obs, 45.0)
    p90, s90 = L.fit_phase(obs, 90.0)
    assert s45 > s90 and abs(p45 - 13.0) < 0.5
    obs90 = obs[::2]
    assert L.fit_phase(obs90, 90.0)[1] > L.fit_phase(obs90, 45.0)[1]


def test_onsets_gap_rule():
    t = np.array([0.0, 1.5, 3.0, 20.0, 21.0, 27.9, 40.0])
    assert np.allclose(L.onsets(t, gap=7.0), [0.0, 20.0, 40.0])


def test_detect_events_on_tracks(grid_path):
    """A vehicle decelerating to a stop near the stop line, waiting, then leaving."""
    net = RoadNetwork.load(grid_path, use_cache=False)
    lit = np.flatnonzero(L.schedule_from_network(net).has_light)
    e = int(lit[0])
    end = net.edge_shape[e][-1]
    start = net.edge_shape[e][0]
    u = (end - start) / np.linalg.norm(end - start)
    t = np.arange(0.0, 40.0, 0.4)
    speed = np.where(t < 10, 8.0, np.where(t < 25, 0.0, 5.0))
    pos = end - u * 15.0 + u[None] * (np.cumsum(speed) * 0.4 - 80.0)[:, None] * 0.1
    ev = L.detect_events(net, t, pos, speed, np.full(len(t), e), np.array([0, len(t)]))
    assert list(ev.kind) == [L.STOP, L.START]
    assert np.allclose(ev.time, [10.0, 25.2])  # first samples below / above the thresholds
    # far from the stop line: no events
    ev2 = L.detect_events(net, t, pos - u * 200, speed, np.full(len(t), e),
                          np.array([0, len(t)]))
    assert len(ev2.time) == 0


def test_write_tllogic(grid_path, tmp_path):
    net = RoadNetwork.load(grid_path, use_cache=False)
    truth = L.schedule_from_network(net)
    out = L.write_tllogic(truth, net, tmp_path / "tl.add.xml")
    root = ET.parse(out).getroot()
    logics = root.findall("tlLogic")
    assert len(logics) == len({tl for tl in net.conn_tl if tl})
    for lg in logics:
        total = sum(float(p.get("duration")) for p in lg.findall("phase"))
        assert total == pytest.approx(90.0, abs=0.05)


def test_green_duration_from_passes(grid_path):
    """Stop-line crossings spread over green + yellow give the green's end."""
    net = RoadNetwork.load(grid_path, use_cache=False)
    truth = L.schedule_from_network(net, time_shift=11.0)
    lit = np.flatnonzero(truth.has_light)
    rng = np.random.default_rng(2)
    ev = _events_from_truth(truth, lit, 900.0, rng)
    ee, tt = [ev.edge], [ev.time]
    for e in lit:  # crossings: 2 s headways through each green (+ up to 2 s of yellow)
        c, g, gd = truth.cycle[e], truth.green_start[e], truth.green_duration[e]
        for k in range(int(900 / c) + 1):
            t = g + k * c + 1.0 + np.arange(0.0, gd + 1.0, 2.0) + rng.normal(0, 0.2)
            ee.append(np.full(len(t), e))
            tt.append(t)
    kinds = np.concatenate([ev.kind, np.full(sum(len(t) for t in tt[1:]), L.PASS)])
    ev2 = L.LightEvents(np.concatenate(ee).astype(np.int32), np.concatenate(tt),
                        kinds.astype(np.int8))
    est = L.estimate_from_events(net, ev2)
    assert np.abs(est.green_duration[lit] - truth.green_duration[lit]).max() < 3.0
    assert L.schedule_accuracy(est, truth, None, 0.0, 900.0) >= 0.95


def test_junction_without_events_is_unknown(grid_path, tmp_path):
    """No estimate for a junction: its approaches are marked unknown, not silently unlit."""
    from lasil_pyg.roads.schedule import LightSchedule

    net = RoadNetwork.load(grid_path, use_cache=False)
    truth = L.schedule_from_network(net)
    tls = L.signalised_edges(net)
    first = next(iter(tls))
    keep = np.array([e for e in tls[first] if truth.has_light[e]])
    ev = _events_from_truth(truth, keep, 900.0, np.random.default_rng(0))
    prov: dict[int, str] = {}
    est = L.estimate_from_events(net, ev, neighbour_fill=False, provenance=prov)
    assert est.has_light[keep].all() and not est.unknown[keep].any()
    others = [e for tl, es in tls.items() if tl != first for e in es if truth.has_light[e]]
    assert len(others) and est.unknown[others].all() and not est.has_light[others].any()
    assert {prov[e] for e in others} == {"unknown"} and {prov[e] for e in keep} == {"onsets"}
    est.save(tmp_path / "l.npz")
    back = LightSchedule.load(tmp_path / "l.npz")
    assert (back.unknown == est.unknown).all()
    # an old file without the mask loads with nothing unknown
    LightSchedule(truth.cycle, truth.green_start, truth.green_duration).save(tmp_path / "o.npz")
    assert not LightSchedule.load(tmp_path / "o.npz").unknown.any()
    with pytest.raises(ValueError):
        LightSchedule(truth.cycle, truth.green_start, truth.green_duration,
                      unknown=truth.has_light)


def test_junction_with_crossings_only(grid_path):
    """Vehicles that never stop still show the red as a gap in their stop-line crossings."""
    net = RoadNetwork.load(grid_path, use_cache=False)
    truth = L.schedule_from_network(net, time_shift=23.0)
    lit = np.flatnonzero(truth.has_light)
    rng = np.random.default_rng(4)
    ee, tt = [], []
    for e in lit:
        c, g, gd = truth.cycle[e], truth.green_start[e], truth.green_duration[e]
        for k in range(-1, int(900 / c) + 1):
            t = g + k * c + 1.0 + np.sort(rng.uniform(0.0, gd, 6))
            ee.append(np.full(len(t), e))
            tt.append(t)
    t = np.concatenate(tt)
    ev = L.LightEvents(np.concatenate(ee).astype(np.int32), t,
                       np.full(len(t), L.PASS, np.int8))
    est = L.estimate_from_events(net, ev)
    assert est.has_light[lit].all() and not est.unknown.any()
    assert np.allclose(est.cycle[lit], truth.cycle[lit])
    assert L.schedule_accuracy(est, truth, None, 0.0, 900.0) >= 0.9


def test_junction_without_observations_takes_nearest_junction(grid_path):
    """A junction nobody was seen at gets the windows of the nearest estimated junction's
    approach of the same direction group (a recorded guess, ``neighbour``), not "no light"."""
    net = RoadNetwork.load(grid_path, use_cache=False)
    truth = L.schedule_from_network(net, time_shift=5.0)
    tls = L.signalised_edges(net)
    first = next(iter(tls))
    keep = np.array([e for e in tls[first] if truth.has_light[e]])
    ev = _events_from_truth(truth, keep, 900.0, np.random.default_rng(0))
    prov: dict[int, str] = {}
    est = L.estimate_from_events(net, ev, provenance=prov)
    others = [e for tl, es in tls.items() if tl != first for e in es if truth.has_light[e]]
    assert est.has_light[others].all() and not est.unknown.any()
    assert {prov[e] for e in others} == {"neighbour"}
    for e in others:  # each copies an estimated approach of the first junction (or its complement)
        d = L._approach_dir(net, e)
        k = max(keep, key=lambda k: abs(float(L._approach_dir(net, k) @ d)))
        assert est.cycle[e] == est.cycle[k]
        if abs(float(L._approach_dir(net, k) @ d)) > 0.9:
            assert est.green_start[e] == est.green_start[k]


def test_junction_with_few_crossings_is_estimated_sparse(grid_path):
    """A junction with only a handful of stop-line crossings: its green covers them."""
    net = RoadNetwork.load(grid_path, use_cache=False)
    truth = L.schedule_from_network(net, time_shift=17.0)
    tls = L.signalised_edges(net)
    first, second = list(tls)[:2]
    keep = np.array([e for e in tls[first] if truth.has_light[e]])
    ev = _events_from_truth(truth, keep, 900.0, np.random.default_rng(3))
    e2 = next(e for e in tls[second] if truth.has_light[e])
    c, g, gd = truth.cycle[e2], truth.green_start[e2], truth.green_duration[e2]
    few = g + c * np.array([1.0, 3.0, 6.0]) + np.array([0.3, 0.5, 0.6]) * gd  # 3 crossings
    ev2 = L.LightEvents(np.concatenate([ev.edge, np.full(3, e2)]).astype(np.int32),
                        np.concatenate([ev.time, few]),
                        np.concatenate([ev.kind, np.full(3, L.PASS)]).astype(np.int8))
    prov: dict[int, str] = {}
    est = L.estimate_from_events(net, ev2, provenance=prov)
    assert prov[e2] == "sparse" and est.cycle[e2] == c
    state = est.state(np.full(3, e2), few)[:, 0]
    assert (state == LIGHT_GREEN).all()
    assert est.green_duration[e2] >= 0.3 * c  # widened to a typical share, not the 3 s span
    assert all(prov[e] in ("sparse", "sibling") for e in tls[second] if truth.has_light[e])
