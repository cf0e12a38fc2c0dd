"""Traffic-light schedules: read from a SUMO ``tlLogic`` or estimated from trajectories.

Both producers return a :class:`~lasil_pyg.roads.schedule.LightSchedule` (one fixed-time
green window per edge, period time).

**From a network** (:func:`schedule_from_network`): an edge is green in a phase when any of
its controlled links (connections with the light's ``linkIndex``) shows ``G`` or ``g``;
yellow ``y`` and red ``r``/``u``/``s`` count as not green; links that are off (``o``/``O``)
in every phase are unregulated and ignored (an edge with only such links has no light).
A cycle can hold several green windows for one edge (e.g. a protected left-turn phase);
the schedule keeps the longest (circularly contiguous) one. SUMO starts the program's
first phase at simulation time ``offset``, so the cycle position at SUMO time ``t`` is
``(t - offset) mod cycle``; ``period_time = sumo_time - time_shift``.

**Estimated** (:func:`estimate_schedule`, the procedure of the paper's supplement):

1. :func:`detect_events`: a *stop* event when a vehicle's speed falls below ``v_stop``, a
   *start* event when a stopped vehicle (stopped at least ``min_stop`` s) exceeds
   ``v_start``; kept only on signalised incoming edges within ``near_stop_line`` m of the edge
   end (the stop line), clustered by incoming edge (one light per edge).
2. Green onsets: start events preceded by a gap of more than ``gap`` (5 s) without any start
   event on that edge, moved back by ``start_delay`` (1 s, the first vehicle's reaction);
   red onsets likewise from stop events.
3. Per junction (traffic-light id) one cycle in ``cycles`` (45 or 90 s) and per light the
   first green time on a ``grid`` (0.01 s) grid, maximising
   ``sum_observed max(0, 1 - |d| / tol) - miss_weight * #predicted onsets without an observed
   one within tol`` over the time span with observations.
4. Red onset of a light, from its stop-line crossings (*pass* events: the last point of a
   track on the edge before it moves on) when it has ``min_passes`` of them: crossings
   fill the green and yellow of the cycle and leave the red empty, so the largest circular
   gap of their cycle positions, when it ends near the green onset, is the red; the green
   ends ``pass_lag`` s before the crossing that opens it. Otherwise: the earliest green onset
   of another light of the junction that is not (nearly) simultaneous with its own
   (``min_green`` s or more later), minus the ``clearance`` time (yellow, 5 s: netgenerate
   programs use 3 s, the Athens nets 5 s); a junction with one estimated light fits its red
   onsets like the green ones. Without any, green lasts half the cycle minus the clearance.
5. A light with fewer than ``min_onsets`` green onsets takes the window of the estimated
   light of its junction whose approach is most nearly parallel (the same window when within
   45 degrees, the complementary one otherwise). A junction without any start event but
   with ``min_passes`` crossings on an approach is estimated from the crossings alone
   (:func:`_from_passes_only`).
6. A junction still without any estimate: from its few crossings when an approach has at
   least ``sparse_passes`` (:func:`_from_sparse_passes`: cycle of the nearest estimated
   junction unless the crossings tell, green widened to the typical share around them);
   without any observation (``neighbour_fill``) the windows of the nearest estimated
   junction's approach of the same or crossing direction group, a recorded guess
   (``provenance`` says which edges got one). Only with ``neighbour_fill=False`` are
   approaches left ``unknown`` in the schedule (never a silent "no light").

Defaults (``v_stop`` 1 m/s, ``min_stop`` 3 s, ``near_stop_line`` 25 m, ``gap`` 5 s, ``tol``
1.5 s, ``miss_weight`` 0.25, ``clearance`` 5 s, ``min_passes`` 20, ``pass_near`` 0.15,
``pass_weight`` 6: the cycle of a junction is chosen by its onset fit plus ``pass_weight``
times the red-gap share of its crossings) were tuned on synthetic Athens periods 15, 16, 18
and 19 (seeds 0, 1, 7, 5) and 16 (seed 11), two 5-minute files each, and are reported on
period 17 with seed 3, a period and seed they were not tuned on:
``benchmarks/bench_lights.py --search``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lasil_pyg.constants import LIGHT_NONE
from lasil_pyg.roads.schedule import LightSchedule

START, STOP, PASS = 0, 1, 2


# ----------------------------------------------------------------------- ground truth
def _edge_links(network) -> dict[str, dict[int, list[int]]]:
    """tl id -> {edge: signalled link indices} (one pass over the connections).

    Links that are off (``o``/``O``) in every phase of the light's program are not
    signalled (SUMO treats them as unregulated); an edge with only such links has no light.
    """
    out: dict[str, dict[int, set[int]]] = {}
    for i, tl in enumerate(network.conn_tl):
        li = int(network.conn_link_index[i])
        e = int(network.conn_from_edge[i])
        if not tl or li < 0 or e < 0:
            continue
        prog = network.tl_programs.get(tl)
        if prog is not None and prog.phases and all(
                li >= len(st) or st[li] in "oO" for _, st in prog.phases):
            continue
        out.setdefault(tl, {}).setdefault(e, set()).add(li)
    return {tl: {e: sorted(v) for e, v in d.items()} for tl, d in out.items()}


def _longest_window(green: np.ndarray, dur: np.ndarray) -> tuple[float, float] | None:
    """Longest circular run of green phases: ``(start within the cycle, duration)``."""
    if not green.any():
        return None
    if green.all():
        return 0.0, float(dur.sum())
    starts = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
    n = len(green)
    best = None
    for i in range(n):
        if green[i] and not green[i - 1]:  # run starts at phase i (circular predecessor)
            length, j = 0.0, i
            while green[j % n] and j < i + n:
                length += dur[j % n]
                j += 1
            if best is None or length > best[1]:
                best = (float(starts[i]), length)
    return best


def schedule_from_network(network, n_edges: int | None = None,
                          time_shift: float = 0.0) -> LightSchedule:
    """Per-edge schedule from the net's static ``tlLogic`` programs (see module docstring).

    Args:
        network: a :class:`~lasil_pyg.roads.network.RoadNetwork`.
        n_edges: schedule length (default ``network.n_edges``).
        time_shift: SUMO time of period time 0 (``sumo_time_at_file_start`` of synthetic
            data); ``period_time = sumo_time - time_shift``.
    """
    n = int(network.n_edges if n_edges is None else n_edges)
    sched = LightSchedule.empty(n)
    for tl, edges in _edge_links(network).items():
        prog = network.tl_programs.get(tl)
        if prog is None or not prog.phases:
            continue
        dur = np.array([d for d, _ in prog.phases], dtype=np.float64)
        cycle = float(dur.sum())
        if cycle <= 0:
            continue
        for e, links in edges.items():
            if e >= n:
                continue
            green = np.array([any(li < len(st) and st[li] in "Gg" for li in links)
                              for _, st in prog.phases])
            win = _longest_window(green, dur)
            if win is None:  # never green: a permanently red approach is still a light
                sched.cycle[e], sched.green_start[e], sched.green_duration[e] = cycle, 0.0, 0.0
                continue
            start, length = win
            if length >= cycle:  # always green: no light in effect
                continue
            sched.cycle[e] = cycle
            sched.green_start[e] = np.mod(start + prog.offset - time_shift, cycle)
            sched.green_duration[e] = length
    return sched


def signalised_edges(network) -> dict[str, list[int]]:
    """tl id -> incoming edges it controls."""
    return {tl: sorted(d) for tl, d in _edge_links(network).items()}


# ------------------------------------------------------------------------- estimation
@dataclass
class LightEvents:
    """Start/stop events near stop lines (``N`` events)."""

    edge: np.ndarray  # [N] int32
    time: np.ndarray  # [N] float64 period time (s)
    kind: np.ndarray  # [N] int8 START / STOP


def detect_events(network, t: np.ndarray, pos: np.ndarray, speed: np.ndarray,
                  edge: np.ndarray, offsets: np.ndarray, v_stop: float = 1.0,
                  v_start: float = 1.5, min_stop: float = 3.0,
                  near_stop_line: float = 25.0) -> LightEvents:
    """Start and stop events of all tracks on signalised edges near their stop line.

    Args:
        network: the road network (edge shapes and light-controlled connections).
        t: [P] period time of every point; pos [P, 2]; speed [P] (m/s); edge [P] (-1 unknown).
        offsets: [V+1] points of track v are ``offsets[v]:offsets[v+1]`` (time-ordered).
    """
    t = np.asarray(t, dtype=np.float64)
    speed = np.asarray(speed, dtype=np.float64)
    edge = np.asarray(edge, dtype=np.int64)
    offsets = np.asarray(offsets, dtype=np.int64)
    n = len(t)
    lit = np.zeros(network.n_edges, dtype=bool)
    for edges in signalised_edges(network).values():
        lit[edges] = True
    ends = np.array([s[-1] for s in network.edge_shape], dtype=np.float64)
    if n < 2:
        return LightEvents(np.zeros(0, np.int32), np.zeros(0), np.zeros(0, np.int8))
    same = np.ones(n, dtype=bool)
    same[offsets[:-1][offsets[:-1] < n]] = False  # first point of each track has no previous
    # hysteresis state: stopped until speed exceeds v_start, moving until it falls below v_stop
    low = speed < v_stop
    high = speed > v_start
    # state machine vectorised: last "decisive" sample (low or high) carries forward per track
    decisive = low | high
    idx = np.where(decisive | ~same, np.arange(n), -1)
    idx = np.maximum.accumulate(idx)
    stopped = np.where(idx >= 0, low[np.maximum(idx, 0)], False)
    prev_stopped = np.concatenate([[False], stopped[:-1]]) & same
    stop_ev = stopped & ~prev_stopped & same
    start_ev = ~stopped & prev_stopped
    # duration of the stop ending at each start event
    stop_time = np.where(stop_ev | (stopped & ~same), t, np.nan)
    k = np.where(~np.isnan(stop_time), np.arange(n), -1)
    k = np.maximum.accumulate(k)
    began = np.where(k >= 0, t[np.maximum(k, 0)], -np.inf)
    start_ev &= (t - began) >= min_stop
    e = np.where(edge >= 0, edge, 0)
    near = (edge >= 0) & lit[e] & (np.hypot(*(np.asarray(pos, np.float64) - ends[e]).T)
                                   <= near_stop_line)
    sel = (start_ev | stop_ev) & near
    # passes: the last point of a track on a signalised edge before it moves to another edge
    # (it crossed the stop line, i.e. during green or yellow)
    nxt = np.concatenate([edge[1:], [-1]])
    same_next = np.concatenate([same[1:], [False]])
    passing = (edge >= 0) & lit[e] & same_next & (nxt >= 0) & (nxt != edge)
    ev_e = np.concatenate([edge[sel], edge[passing]]).astype(np.int32)
    ev_t = np.concatenate([t[sel], t[passing]])
    ev_k = np.concatenate([np.where(start_ev[sel], START, STOP),
                           np.full(int(passing.sum()), PASS)]).astype(np.int8)
    order = np.argsort(ev_t, kind="stable")
    return LightEvents(ev_e[order], ev_t[order], ev_k[order])


def onsets(times: np.ndarray, gap: float = 7.0) -> np.ndarray:
    """Events preceded by more than ``gap`` s without an event (sorted)."""
    times = np.sort(np.asarray(times, dtype=np.float64))
    if len(times) == 0:
        return times
    keep = np.concatenate([[True], np.diff(times) > gap])
    return times[keep]


def fit_phase(obs: np.ndarray, cycle: float, grid: float = 0.01, tol: float = 2.0,
              miss_weight: float = 0.5, span: tuple[float, float] | None = None
              ) -> tuple[float, float]:
    """Best onset phase in ``[0, cycle)`` for observed onset times ``obs``.

    Returns ``(phase, score)`` with score ``sum max(0, 1 - |d|/tol)`` over observed onsets
    minus ``miss_weight`` times the number of predicted onsets in ``span`` (default: the
    observations' span) with no observed onset within ``tol``.
    """
    obs = np.sort(np.asarray(obs, dtype=np.float64))
    if len(obs) == 0:
        return 0.0, -np.inf
    phases = np.arange(0.0, cycle, grid)
    d = np.mod(obs[None, :] - phases[:, None] + cycle / 2, cycle) - cycle / 2  # [G, n]
    reward = np.clip(1.0 - np.abs(d) / tol, 0.0, None).sum(axis=1)
    lo, hi = span if span is not None else (obs[0] - tol, obs[-1] + tol)
    k0 = int(np.floor((lo - cycle) / cycle))
    k1 = int(np.ceil(hi / cycle)) + 1
    pred = phases[:, None] + cycle * np.arange(k0, k1)[None, :]  # [G, Kp]
    inside = (pred >= lo) & (pred <= hi)
    # nearest observed onset of every predicted one (obs sorted)
    j = np.clip(np.searchsorted(obs, pred), 1, len(obs) - 1) if len(obs) > 1 else \
        np.zeros(pred.shape, dtype=np.int64)
    near = np.minimum(np.abs(obs[j] - pred), np.abs(obs[np.maximum(j - 1, 0)] - pred))
    missed = (inside & (near > tol)).sum(axis=1)
    score = reward - miss_weight * missed
    b = int(np.argmax(score))
    return float(phases[b]), float(score[b])


def estimate_from_events(network, events: LightEvents, cycles: tuple[float, ...] = (45.0, 90.0),
                         gap: float = 5.0, grid: float = 0.01, tol: float = 1.5,
                         miss_weight: float = 0.25, min_onsets: int = 1,
                         min_green: float = 5.0, clearance: float = 5.0,
                         start_delay: float = 1.0, n_edges: int | None = None,
                         min_passes: int = 20, pass_lag: float = 1.0,
                         pass_near: float = 0.15, pass_weight: float = 6.0,
                         min_red_share: float = 0.2, sparse_passes: int = 1,
                         neighbour_fill: bool = True,
                         provenance: dict[int, str] | None = None) -> LightSchedule:
    """Fit a schedule from start/stop events (steps 2-4 of the module docstring).

    ``start_delay`` is subtracted from green onsets (reaction time of the first vehicle).
    Edges with fewer than ``min_onsets`` green onsets get no light. ``provenance``, when
    given, is filled with how each signalised edge got its window: ``"onsets"`` (its own
    green onsets), ``"passes"`` (its own crossings, junction without start events),
    ``"sibling"`` (another approach of its junction), ``"sparse"`` (junction with only a few
    crossings, at least ``sparse_passes``, see :func:`_from_sparse_passes`),
    ``"neighbour"`` (junction without any observation, ``neighbour_fill``: the nearest
    estimated junction's window of the same direction group, a guess), ``"unknown"``.
    """
    n = int(network.n_edges if n_edges is None else n_edges)
    sched = LightSchedule.empty(n)
    prov: dict[int, str] = {} if provenance is None else provenance
    by_edge_start: dict[int, np.ndarray] = {}
    by_edge_stop: dict[int, np.ndarray] = {}
    for kind, store in ((START, by_edge_start), (STOP, by_edge_stop)):
        m = events.kind == kind
        ev_e, ev_t = events.edge[m], events.time[m]
        order = np.lexsort((ev_t, ev_e))
        ev_e, ev_t = ev_e[order], ev_t[order]
        bounds = np.flatnonzero(np.diff(ev_e)) + 1
        for part_e, part_t in zip(np.split(ev_e, bounds), np.split(ev_t, bounds)):
            if len(part_e):
                store[int(part_e[0])] = onsets(part_t, gap)
    by_edge_pass: dict[int, np.ndarray] = {}
    m = events.kind == PASS
    for e_ in np.unique(events.edge[m]):
        by_edge_pass[int(e_)] = np.sort(events.time[m & (events.edge == e_)])
    span_all = (float(events.time.min()), float(events.time.max())) if len(events.time) else \
        (0.0, 0.0)
    for _tl, edges in signalised_edges(network).items():
        green_obs = {e: by_edge_start[e] - start_delay for e in edges
                     if e < n and len(by_edge_start.get(e, ())) >= min_onsets}
        if not green_obs:
            if _from_passes_only(sched, edges, n, by_edge_pass, cycles, min_passes, pass_lag,
                                 start_delay, min_red_share):
                prov.update({e: "passes" for e in edges if e < n and sched.cycle[e] > 0})
                _fill_from_siblings(network, sched, [e for e in edges if e < n], clearance)
            continue
        # one cycle for the junction: the best total score
        best = None
        for c in cycles:
            fits = {e: fit_phase(o, c, grid, tol, miss_weight) for e, o in green_obs.items()}
            total = sum(s for _, s in fits.values())
            if pass_weight > 0:  # the true cycle leaves the red empty of crossings
                total += pass_weight * sum(_red_gap_share(by_edge_pass.get(e), c, min_passes)
                                           for e in edges if e < n)
            if best is None or total > best[0]:
                best = (total, c, fits)
        _, cycle, fits = best
        g0 = {e: p for e, (p, _) in fits.items()}
        for e, phase in g0.items():
            # red onset: next green onset of another, non-simultaneous light, minus clearance
            later = [np.mod(p - phase, cycle) for o, p in g0.items() if o != e]
            later = [d for d in later if min_green <= d <= cycle - min_green]
            if later:
                green_dur = min(later) - clearance
            else:
                red = by_edge_stop.get(e, np.zeros(0))
                if len(red) >= min_onsets:
                    r0, _ = fit_phase(red, cycle, grid, tol, miss_weight, span=span_all)
                    green_dur = float(np.mod(r0 - phase, cycle))
                else:
                    green_dur = cycle / 2 - clearance
            from_passes = _green_from_passes(by_edge_pass.get(e), phase, cycle, min_passes,
                                             pass_lag, pass_near)
            if from_passes is not None:
                green_dur = from_passes
            green_dur = float(np.clip(green_dur, 1.0, cycle - 1.0))
            sched.cycle[e] = cycle
            sched.green_start[e] = phase
            sched.green_duration[e] = green_dur
            prov[e] = "onsets"
        _fill_from_siblings(network, sched, [e for e in edges if e < n], clearance)
    _fill_unknown_junctions(network, sched, n, by_edge_pass, cycles, sparse_passes,
                            pass_lag, start_delay, clearance, neighbour_fill, prov)
    # signalised approaches still without any estimate: explicitly unknown, never a silent
    # "no light"
    for edges in signalised_edges(network).values():
        for e in edges:
            if e < n and sched.cycle[e] <= 0:
                sched.unknown[e] = True
                prov[e] = "unknown"
            elif e < n:
                prov.setdefault(e, "sibling")
    return sched


def _red_gap_share(passes: np.ndarray | None, cycle: float, min_passes: int) -> float:
    """Largest circular gap of the crossings folded onto ``cycle``, as a share of it."""
    if passes is None or len(passes) < min_passes:
        return 0.0
    ph = np.sort(np.mod(passes, cycle))
    return float(np.diff(np.concatenate([ph, [ph[0] + cycle]])).max() / cycle)


def _from_passes_only(sched: LightSchedule, edges: list[int], n: int, by_edge_pass: dict,
                      cycles: tuple[float, ...], min_passes: int, lag: float,
                      start_delay: float, min_red_share: float) -> bool:
    """Windows of a junction whose vehicles cross without stopping (no start events).

    The cycle is the candidate whose folded crossings leave the largest red gaps; a light's
    green starts ``start_delay`` s before the first crossing after its gap and ends ``lag``
    s before the last one before it. Gaps under ``min_red_share`` of the cycle tell nothing
    (no light is set). Returns whether any light of the junction was set.
    """
    obs = {e: by_edge_pass[e] for e in edges
           if e < n and len(by_edge_pass.get(e, ())) >= min_passes}
    if not obs:
        return False
    cycle = max(cycles, key=lambda c: sum(_red_gap_share(p, c, min_passes)
                                          for p in obs.values()))
    done = False
    for e, p in obs.items():
        ph = np.sort(np.mod(p, cycle))
        ext = np.concatenate([ph, [ph[0] + cycle]])
        gaps = np.diff(ext)
        j = int(np.argmax(gaps))
        if gaps[j] < min_red_share * cycle:
            continue
        start = float(np.mod(ext[j + 1] - start_delay, cycle))
        dur = float(np.mod(ph[j] - lag - start, cycle))
        sched.cycle[e] = cycle
        sched.green_start[e] = start
        sched.green_duration[e] = float(np.clip(dur, 1.0, cycle - 1.0))
        done = True
    return done


def _green_from_passes(passes: np.ndarray | None, phase: float, cycle: float,
                       min_passes: int, lag: float, near: float) -> float | None:
    """Green duration from stop-line crossings, or ``None`` when they do not tell.

    Crossings happen in green (and yellow), so in cycle position ``(t - phase) mod cycle``
    they fill ``[0, green + yellow)`` and leave the red empty: the largest circular gap
    between crossing positions is the red when it ends within ``near * cycle`` of the
    green onset; the green ends ``lag`` s before the crossing that opens that gap.
    """
    if passes is None or len(passes) < min_passes:
        return None
    ph = np.sort(np.mod(passes - phase, cycle))
    ext = np.concatenate([ph, [ph[0] + cycle]])
    gaps = np.diff(ext)
    j = int(np.argmax(gaps))
    gap_end = float(np.mod(ext[j + 1], cycle))
    if min(gap_end, cycle - gap_end) > near * cycle:
        return None
    return float(ph[j]) - lag


def _junction_centre(network, edges: list[int]) -> np.ndarray:
    """Mean stop-line position (edge end) of a junction's approaches."""
    return np.mean([np.asarray(network.edge_shape[e], dtype=np.float64)[-1] for e in edges],
                   axis=0)


def _from_sparse_passes(sched: LightSchedule, obs: dict[int, np.ndarray],
                        cycles: tuple[float, ...], prior_cycle: float, green_share: float,
                        lag: float, start_delay: float) -> None:
    """Windows of the approaches of a junction that saw only a few crossings (``obs``).

    The cycle is the candidate whose folded crossings leave the largest gaps (as in
    :func:`_from_passes_only`) when some approach has two or more crossings and the
    candidates differ, else ``prior_cycle`` (the nearest estimated junction's). A light's
    green covers its crossings: from ``start_delay`` s before the first one after their
    largest gap to ``lag`` s before the last one, widened symmetrically to at least
    ``green_share`` of the cycle (the typical estimated share; a few crossings span less than
    the green they fell into).
    """
    scores = {c: sum(_red_gap_share(p, c, 2) for p in obs.values()) for c in cycles}
    best = max(scores.values())
    tied = [c for c in cycles if scores[c] >= best - 1e-9]
    cycle = prior_cycle if prior_cycle in tied else tied[0]
    for e, p in obs.items():
        ph = np.sort(np.mod(p, cycle))
        ext = np.concatenate([ph, [ph[0] + cycle]])
        j = int(np.argmax(np.diff(ext)))
        start = float(ext[j + 1] - start_delay)
        dur = float(np.mod(ph[j] - lag - start, cycle)) if len(ph) > 1 else 0.0
        want = green_share * cycle
        if dur < want:
            start -= (want - dur) / 2
            dur = want
        sched.cycle[e] = cycle
        sched.green_start[e] = float(np.mod(start, cycle))
        sched.green_duration[e] = float(np.clip(dur, 1.0, cycle - 1.0))


def _fill_unknown_junctions(network, sched: LightSchedule, n: int, by_edge_pass: dict,
                            cycles: tuple[float, ...], sparse_passes: int, lag: float,
                            start_delay: float, clearance: float, neighbour_fill: bool,
                            prov: dict[int, str]) -> None:
    """Junctions left without any estimate: from their few crossings, else a neighbour.

    A junction with at least ``sparse_passes`` crossings on some approach is estimated from
    them (:func:`_from_sparse_passes`, provenance ``"sparse"``); its other approaches follow
    as siblings. A junction without any observation takes, when ``neighbour_fill``, the
    windows of the nearest junction with an estimate (the approach of the same or the
    crossing direction group, as :func:`_fill_from_siblings` does within a junction;
    provenance ``"neighbour"``): a guess, never better than that junction's coordination with
    it, but not a silent "no light".
    """
    sig = {tl: [e for e in edges if e < n] for tl, edges in signalised_edges(network).items()}
    sig = {tl: edges for tl, edges in sig.items() if edges}
    known = [tl for tl, edges in sig.items() if any(sched.cycle[e] > 0 for e in edges)]
    todo = [tl for tl in sig if tl not in set(known)]
    if not known or not todo:
        return
    centre = {tl: _junction_centre(network, edges) for tl, edges in sig.items()}
    kc = np.stack([centre[tl] for tl in known])
    lit = [e for tl in known for e in sig[tl] if sched.cycle[e] > 0]
    share = float(np.median(sched.green_duration[lit] / sched.cycle[lit]))
    for tl in todo:
        near = known[int(np.argmin(np.hypot(*(kc - centre[tl]).T)))]
        edges = sig[tl]
        obs = {e: by_edge_pass[e] for e in edges
               if sparse_passes > 0 and len(by_edge_pass.get(e, ())) >= sparse_passes}
        if obs:
            prior = float(max(sched.cycle[e] for e in sig[near]))
            _from_sparse_passes(sched, obs, cycles, prior, share, lag, start_delay)
            prov.update({e: "sparse" for e in obs})
            _fill_from_siblings(network, sched, edges, clearance)
        elif neighbour_fill:
            _fill_from_siblings(network, sched, edges + [e for e in sig[near]
                                                         if sched.cycle[e] > 0], clearance)
            prov.update({e: "neighbour" for e in edges if sched.cycle[e] > 0})


def _approach_dir(network, e: int, back: float = 20.0) -> np.ndarray:
    """Unit direction of edge ``e`` over its last ``back`` metres (towards the stop line)."""
    sh = np.asarray(network.edge_shape[e], dtype=np.float64)
    seg = np.hypot(*np.diff(sh, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s0 = max(cum[-1] - back, 0.0)
    p0 = np.array([np.interp(s0, cum, sh[:, 0]), np.interp(s0, cum, sh[:, 1])])
    d = sh[-1] - p0
    return d / max(np.hypot(*d), 1e-9)


def _fill_from_siblings(network, sched: LightSchedule, edges: list[int],
                        clearance: float) -> None:
    """Lights of a junction without enough events of their own, from the estimated ones.

    An approach (anti-)parallel (within 45 degrees) to an estimated one of the same junction
    shares its window (opposite approaches move together in a two-phase program); a
    crossing one gets the complementary window (green from the other's red onset plus
    ``clearance``, for the rest of the cycle minus two clearances).
    """
    known = [e for e in edges if sched.cycle[e] > 0]
    missing = [e for e in edges if sched.cycle[e] <= 0]
    if not known or not missing:
        return
    kdir = np.stack([_approach_dir(network, e) for e in known])
    for m in missing:
        cos = kdir @ _approach_dir(network, m)
        j = int(np.argmax(np.abs(cos)))
        k = known[j]
        c, g, gd = float(sched.cycle[k]), float(sched.green_start[k]), \
            float(sched.green_duration[k])
        sched.cycle[m] = c
        if abs(cos[j]) >= np.cos(np.pi / 4):
            sched.green_start[m], sched.green_duration[m] = g, gd
        else:
            sched.green_start[m] = np.mod(g + gd + clearance, c)
            sched.green_duration[m] = float(np.clip(c - gd - 2 * clearance, 1.0, c - 1.0))


def estimate_schedule(network, t: np.ndarray, pos: np.ndarray, speed: np.ndarray,
                      edge: np.ndarray, offsets: np.ndarray, event_kw: dict | None = None,
                      **fit_kw) -> LightSchedule:
    """Estimate a period's schedule from its tracks (flat arrays as in :func:`detect_events`).

    ``event_kw`` goes to :func:`detect_events`, the rest to :func:`estimate_from_events`.
    """
    ev = detect_events(network, t, pos, speed, edge, offsets, **(event_kw or {}))
    return estimate_from_events(network, ev, **fit_kw)


def estimate_schedule_for_period(network, period, **kw) -> LightSchedule:
    """:func:`estimate_schedule` on a :class:`~lasil_pyg.data.cache.PeriodData`."""
    steps = np.concatenate([np.arange(f, f + k) for f, k in
                            zip(period.first_step, period.n_steps)]) if period.n_vehicles else \
        np.zeros(0, np.int64)
    offsets = np.concatenate([period.offset, [len(period.pos)]]).astype(np.int64)
    return estimate_schedule(network, steps * period.dt, period.pos, period.speed, period.edge,
                             offsets, **kw)


# ------------------------------------------------------------------------- evaluation
def schedule_accuracy(est: LightSchedule, truth: LightSchedule, edges: np.ndarray | None,
                      t0: float, t1: float, dt: float = 0.4) -> float:
    """Fraction of (edge, step) pairs on ``t0 <= k*dt < t1`` whose state (none/red/green)
    agrees; ``edges`` defaults to the edges with a light in ``truth``."""
    if edges is None:
        edges = np.flatnonzero(truth.has_light)
    edges = np.asarray(edges, dtype=np.int64)
    if len(edges) == 0:
        return float("nan")
    times = np.arange(np.ceil(t0 / dt - 1e-9), np.ceil(t1 / dt - 1e-9)) * dt
    e = np.repeat(edges, len(times))
    tt = np.tile(times, len(edges))
    a = est.state(e, tt)[:, 0]
    b = truth.state(e, tt)[:, 0]
    return float((a == b).mean())


def write_tllogic(schedule: LightSchedule, network, path: str | Path,
                  program_id: str = "estimated", time_shift: float = 0.0) -> Path:
    """Write a SUMO additional file with one static ``tlLogic`` per light of ``network``.

    Every link of an edge gets that edge's green window (``G``), then 3 s yellow (or less)
    and red; links of edges without an estimate keep ``o`` (off, blinking = yield).
    ``time_shift`` converts period time back to SUMO time (``sumo = period + shift``).
    """
    path = Path(path)
    lines = ["<additional>"]
    for tl, edges in sorted(_edge_links(network).items()):
        prog = network.tl_programs.get(tl)
        n_links = max((li for ls in edges.values() for li in ls), default=-1) + 1
        if prog is not None and prog.phases:
            n_links = max(n_links, len(prog.phases[0][1]))
        lit = [e for e in edges if schedule.cycle[e] > 0]
        if not lit:
            continue
        cycle = float(max(schedule.cycle[e] for e in lit))
        # breakpoints of all windows within one cycle (starting at 0)
        cuts = {0.0, cycle}
        for e in lit:
            g = float(np.mod(schedule.green_start[e] + time_shift, cycle))
            gd = float(schedule.green_duration[e])
            y = min(3.0, max(0.0, cycle - gd))
            for b in (g, g + gd, g + gd + y):
                cuts.add(float(np.mod(b, cycle)))
        cuts = sorted(c for c in cuts if 0.0 <= c <= cycle)
        lines.append(f'    <tlLogic id="{tl}" type="static" programID="{program_id}" '
                     'offset="0">')
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b - a < 1e-3:
                continue
            mid = 0.5 * (a + b)
            state = ["o"] * n_links
            for e, links in edges.items():
                if schedule.cycle[e] <= 0:
                    continue
                g = float(np.mod(schedule.green_start[e] + time_shift, cycle))
                ph = np.mod(mid - g, cycle)
                gd = float(schedule.green_duration[e])
                ch = "G" if ph < gd else ("y" if ph < gd + min(3.0, cycle - gd) else "r")
                for li in links:
                    state[li] = ch
            lines.append(f'        <phase duration="{b - a:.2f}" state="{"".join(state)}"/>')
        lines.append("    </tlLogic>")
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n")
    return path


__all__ = [
    "LIGHT_NONE", "LightEvents", "START", "STOP", "detect_events", "estimate_from_events",
    "estimate_schedule", "estimate_schedule_for_period", "fit_phase", "onsets",
    "schedule_accuracy", "schedule_from_network", "signalised_edges", "write_tllogic",
]
