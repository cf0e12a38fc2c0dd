"""``lasil-pyg evaluate``: the paper's short- and long-term protocols and the results tables.

Protocols (on the cache's test periods):

- **short term**: ``n_scenes`` (32) scenes, each at a random step of a random test period
  (drawn with the evaluation seed, so every method of one seed sees the same scenes), 20 s
  (50 steps) ahead, ``n_rollouts`` (20) independent rollouts per scene;
  metrics of :func:`lasil_pyg.metrics.short_term_scores`, averaged over scenes;
- **long term**: 800 s (2000 steps, less when the period is shorter) from each test period's
  first step; :func:`lasil_pyg.metrics.long_term_scores` over the evaluation area, averaged
  over periods; simulated and recorded positions are assigned to edges by the same
  ``RoadNetwork.nearest_edge``, and only points within an edge's road width count for
  density and speed.

The learned rows carry the paper's names (:data:`PAPER_ROWS`, :func:`paper_methods`).

A *method* is any callable ``rollout(period, start_step, n_steps, seed)`` returning an object
with ``steps``, ``agents``, ``pos`` (a ``sim.Rollout`` or a ``SumoRollout``):
:func:`learned_method` (a checkpoint, with optional simulator ablations) and
:func:`sumo_method` (the calibrated SUMO baseline). Results are ``{method: {metric: [value
per seed]}}``, written as JSON and as a markdown table with mean ± std over seeds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lasil_pyg import metrics as M
from lasil_pyg import validation as V
from lasil_pyg.eval_store import ResultStore, file_sha256, fingerprint

SHORT_METRICS = [("pos_rmse", "Pos. RMSE (m)"), ("vel_rmse", "Vel. RMSE (m/s)"),
                 ("min_ade", "minADE (m)"), ("offroad", "Off-road (%)")]
LONG_METRICS = [("density_rmse", "Density RMSE (veh/km)"), ("speed_rmse", "Speed RMSE (m/s)"),
                ("offroad", "Off-road (%)")]
EXTRA_METRICS = ["w1_speed", "w1_acceleration", "w1_jerk", "w1_gap", "jsd_speed", "jsd_gap",
                 "reached", "collision", "stuck", "nan_guard", "not_inserted", "teleports",
                 "cross_track_p90", "overspeed", "peak_speed", "no_entry"]
PERCENT = {"offroad", "collision", "reached", "overspeed", "no_entry"}

RolloutFn = Callable[..., object]


@dataclass
class EvalConfig:
    """Protocol sizes (paper defaults)."""

    n_scenes: int = 32
    n_rollouts: int = 20
    short_s: float = 20.0
    long_s: float = 800.0
    area: list[str] | None = None  # evaluation edge ids; None = all edges
    extended: bool = True
    batched: bool = True
    """A learned method's rollouts step together in one simulator state: the short-term
    rollouts of a scene (replicas), and the long-term rollouts of every test period and
    seed of an evaluation (episodes); same results as one at a time up to floating-point
    summation order."""

    def __post_init__(self) -> None:
        V.require_int(self.n_scenes, "EvalConfig.n_scenes (--scenes)")
        V.require_int(self.n_rollouts, "EvalConfig.n_rollouts (--rollouts)")
        for name in ("short_s", "long_s"):
            V.require_float(getattr(self, name), f"EvalConfig.{name}", 0.0,
                            V.MAX_SIM_SECONDS, lo_open=True)


@dataclass
class MethodResult:
    """Scores of one method and seed, plus the per-edge maps and runtime samples."""

    short: dict = field(default_factory=dict)
    long: dict = field(default_factory=dict)
    maps: dict = field(default_factory=dict)      # density / speed [E] (mean over periods)
    rec_maps: dict = field(default_factory=dict)  # the same for the record
    runtime: list = field(default_factory=list)   # (mean active agents, s per step)
    samples: dict = field(default_factory=dict)   # speed / gap samples (figures)
    example: dict = field(default_factory=dict)   # one long-term rollout (trajectory figure)


# ---------------------------------------------------------------- methods
def learned_method(ckpt: str | Path, net, device: str = "cpu", project: bool | None = None,
                   lqr: bool | None = None, variant: str | None = None) -> RolloutFn:
    """Rollouts of a checkpoint's policy in :class:`~lasil_pyg.sim.Simulator` on ``net``;
    ``project`` / ``lqr`` override the checkpoint's simulator switches (ablations).
    ``variant``: the training variant the checkpoint must have (a paper row's flag given
    another method's checkpoint is an error, not a mislabelled row)."""
    from lasil_pyg.checkpoints import load_policy_module
    from lasil_pyg.sim.policies import LearnedPolicy

    module = load_policy_module(ckpt, map_location=device)  # weights_only: no code runs
    if variant is not None and getattr(module, "variant", None) != variant:
        raise ValueError(f"{ckpt}: a {getattr(module, 'variant', '?')!r} checkpoint, expected "
                         f"variant {variant!r}")
    module.eval()
    base = replace(module.sim_cfg, device=device)
    if project is not None:
        base = replace(base, project=project)
    if lqr is not None:
        base = replace(base, lqr=lqr)
    policy = LearnedPolicy(module.policy, module.scene_cfg, device=device)
    rollout = policy_method(policy, net, base)
    # what makes its results what they are (ResultStore reuses them only when it matches)
    rollout.fingerprint = {"kind": "learned", "checkpoint_sha256": file_sha256(ckpt),
                           "sim_cfg": base, "variant": variant}
    return rollout


def policy_method(policy, net, sim_cfg) -> RolloutFn:
    """Rollouts of a :class:`~lasil_pyg.sim.policies.LearnedPolicy` on ``net`` with
    ``sim_cfg`` (its seed replaced per rollout). The function has a ``many(period, start,
    n_steps, seeds)`` attribute that runs the rollouts of several seeds as replicas of one
    simulator state, one disjoint batch per step (:meth:`~lasil_pyg.sim.simulator.Simulator.
    run_replicas`; same results as one at a time up to floating-point summation order), an
    ``episodes([(period, start_step, n_steps, seed), ...])`` attribute that runs rollouts of
    any periods, starts and seeds that way (:meth:`~lasil_pyg.sim.simulator.Simulator.
    run_episodes`), and ``parts`` = ``(policy, net, sim_cfg)``."""
    from lasil_pyg.sim.simulator import Episode, Simulator

    def rollout(period, start_step: int, n_steps: int, seed: int):
        sim = Simulator(period, net, policy, replace(sim_cfg, seed=int(seed)), policy.scene_cfg)
        return sim.run(start_step, n_steps)

    def many(period, start_step: int, n_steps: int, seeds: list[int]):
        sim = Simulator(period, net, policy, sim_cfg, policy.scene_cfg)
        return sim.run_replicas(start_step, n_steps, [int(s) for s in seeds])

    def episodes(jobs: list[tuple]):
        sim = Simulator(jobs[0][0], net, policy, sim_cfg, policy.scene_cfg)
        return sim.run_episodes([Episode(p, int(s), int(n), int(x)) for p, s, n, x in jobs])

    rollout.many = many
    rollout.episodes = episodes
    rollout.parts = (policy, net, sim_cfg)
    return rollout


PAPER_ROWS = ("SUMO", "BC", "MARL", "MARL+BC", "PS-GAIL", "RAIL", "LASIL", "w/o Augmentation",
              "w/o Context-conditioned", "w/o On-road Projection", "w/o LQR")
"""The rows of the paper's results table, in its order."""

RL_ROWS = {"marl": "MARL", "marl_bc": "MARL+BC", "ps_gail": "PS-GAIL", "rail": "RAIL"}
"""RL baseline variant (:data:`lasil_pyg.models.rl_module.RL_VARIANTS`) -> paper row."""


def paper_methods(net, bc: str | Path | None = None, lasil: str | Path | None = None,
                  naive_vae: str | Path | None = None, device: str = "cpu",
                  ablations: bool = True, rl: dict[str, str | Path] | None = None
                  ) -> dict[str, RolloutFn]:
    """The learned rows of the paper's table, named as in the paper, from the checkpoints
    of the trainings (each optional):

    - ``bc`` (variant ``bc``): **BC** = that policy without on-road projection and LQR
      ("we do not apply on-road projection and LQR for baselines"), and
      **w/o Augmentation** = the same policy with projection and LQR;
    - ``lasil``: **LASIL**, and with ``ablations`` **w/o On-road Projection** and
      **w/o LQR** (the simulator switches off);
    - ``naive_vae``: **w/o Context-conditioned**;
    - ``rl``: ``{variant: checkpoint}`` of the RL baselines (``marl``, ``marl_bc``,
      ``ps_gail``, ``rail``): **MARL**, **MARL+BC**, **PS-GAIL**, **RAIL**, without on-road
      projection and LQR like every baseline.
    """
    rows: dict[str, RolloutFn] = {}
    if bc is not None:
        rows["BC"] = learned_method(bc, net, device, project=False, lqr=False)
    for variant, path in (rl or {}).items():
        if variant not in RL_ROWS:
            raise ValueError(f"paper_methods: unknown RL variant {variant!r} (one of "
                             f"{tuple(RL_ROWS)})")
        rows[RL_ROWS[variant]] = learned_method(path, net, device, project=False, lqr=False,
                                                variant=variant)
    if lasil is not None:
        rows["LASIL"] = learned_method(lasil, net, device)
    if bc is not None:
        rows["w/o Augmentation"] = learned_method(bc, net, device, project=True, lqr=True)
    if naive_vae is not None:
        rows["w/o Context-conditioned"] = learned_method(naive_vae, net, device)
    if lasil is not None and ablations:
        rows["w/o On-road Projection"] = learned_method(lasil, net, device, project=False)
        rows["w/o LQR"] = learned_method(lasil, net, device, lqr=False)
    return rows


def sumo_method(net, net_path: str | Path, calibration, cfg=None) -> RolloutFn:
    """Rollouts of the SUMO baseline (:func:`lasil_pyg.baselines.sumo.run_sumo`)."""
    from lasil_pyg.baselines.sumo import SumoConfig, run_sumo

    base = cfg or SumoConfig()

    def rollout(period, start_step: int, n_steps: int, seed: int):
        return run_sumo(period, net, net_path, calibration, start_step, n_steps,
                        replace(base, seed=int(seed)))

    rollout.fingerprint = {"kind": "sumo", "network_sha256": file_sha256(net_path),
                           "calibration": calibration, "sumo_cfg": base}
    return rollout


# ---------------------------------------------------------------- protocols
def short_term_scenes(cache, n_scenes: int, horizon: int, seed: int) -> list[tuple[str, int]]:
    """``n_scenes`` (test period id, start step) pairs with at least one recorded vehicle."""
    rng = np.random.default_rng(seed)
    pids = cache.period_ids("test")
    if not pids:
        raise ValueError(f"{cache.root}: the cache has no test periods")
    out = []
    for _ in range(n_scenes * 20):
        if len(out) == n_scenes:
            break
        pid = pids[int(rng.integers(len(pids)))]
        p = cache.period(pid)
        hi = p.n_total_steps - horizon - 1
        if hi <= 0:
            continue
        s = int(rng.integers(0, hi))
        if len(p.active_at(s)):
            out.append((pid, s))
    if not out:
        raise ValueError(f"{cache.root}: no test period is longer than {horizon} steps")
    return out


def _timed(rollout: RolloutFn, period, start: int, n: int, seed: int, runtime: list):
    t0 = time.perf_counter()
    ro = rollout(period, start, n, seed)
    wall = time.perf_counter() - t0
    agents = M.present(np.asarray(ro.pos)).sum(1).mean() if n else 0.0
    runtime.append((float(agents), wall / max(n, 1)))
    return ro


def _timed_many(many, period, start: int, n: int, seeds: list[int], runtime: list):
    t0 = time.perf_counter()
    ros = many(period, start, n, seeds)
    wall = (time.perf_counter() - t0) / max(len(ros), 1)
    for ro in ros:
        agents = M.present(np.asarray(ro.pos)).sum(1).mean() if n else 0.0
        runtime.append((float(agents), wall / max(n, 1)))
    return ros


def evaluate_short(cache, rollout: RolloutFn, cfg: EvalConfig, seed: int, net,
                   runtime: list | None = None, log=print) -> dict:
    """Short-term protocol; returns the mean over scenes of each short-term metric."""
    horizon = int(round(cfg.short_s / 0.4))
    scenes = short_term_scenes(cache, cfg.n_scenes, horizon, seed)
    rt = [] if runtime is None else runtime
    log = log or (lambda *_: None)
    per_scene = []
    for n, (pid, s) in enumerate(scenes):
        period = cache.period(pid)
        seeds = [seed * 1000 + k for k in range(cfg.n_rollouts)]
        if hasattr(rollout, "many") and cfg.batched:
            ros = _timed_many(rollout.many, period, s, horizon, seeds, rt)
        else:
            ros = [_timed(rollout, period, s, horizon, k, rt) for k in seeds]
        agents, steps = ros[0].agents, ros[0].steps
        sims = np.stack([_align(r, agents) for r in ros]).astype(np.float64)
        rec = M.recorded_grid(period, steps, agents)
        scores = M.short_term_scores(sims, rec, net)
        scores["overspeed"] = M.overspeed_share(sims)  # a flag, not a paper column
        per_scene.append(scores)
        if (n + 1) % max(1, len(scenes) // 4) == 0:
            log(f"    short term: {n + 1}/{len(scenes)} scenes")
    return {k: float(_nanmean0(np.array([d[k] for d in per_scene]))) for k in per_scene[0]}


def _align(ro, agents: np.ndarray) -> np.ndarray:
    """Rollout positions re-ordered to the column order of ``agents`` (NaN if missing)."""
    a = np.asarray(ro.agents)
    if len(a) == len(agents) and (a == agents).all():
        return np.asarray(ro.pos)
    out = np.full((len(ro.steps), len(agents), 2), np.nan, dtype=np.float32)
    col = {int(v): i for i, v in enumerate(agents)}
    for j, v in enumerate(a):  # rare: only when two methods choose different windows
        if int(v) in col:
            out[:, col[int(v)]] = ro.pos[:, j]
    return out


LONG_REPLICA_BUDGET_MB = 2048.0
"""Upper bound on the recorded positions of one batch of long-term rollouts stepped together
(:func:`evaluate_long_seeds`): more than fit run in several batches."""


def _long_window(period, horizon: int) -> tuple[int, int]:
    """(start step, number of steps) of the long-term rollout of a test period."""
    start = int(np.min(period.first_step)) if period.n_vehicles else 0
    return start, min(horizon, period.n_total_steps - start - 1)


RECORD_CACHE_BUDGET_MB = 1024.0
"""Upper bound on the record-side long-term quantities (:class:`RecordSide`) kept for reuse
by the other methods and seeds of one evaluation; windows beyond it are recomputed."""


class RecordSide:
    """The record-side quantities of the long-term protocol, computed once per test-period
    window and shared by every method and seed of one evaluation: the recorded grid, its
    on-road edge assignment and (``extended``) its leader gaps.

    Keyed by period id, steps and agents (compared exactly), so a reuse is bit-identical to a
    recomputation; a window whose agents differ (another method's window) is recomputed. The
    kept arrays are read-only and bounded by ``budget_mb`` in total.
    """

    def __init__(self, budget_mb: float | None = None):
        budget_mb = RECORD_CACHE_BUDGET_MB if budget_mb is None else budget_mb
        self.budget = float(budget_mb) * 2**20
        self.used = 0
        self.hits = 0
        self._entries: dict[tuple, tuple] = {}

    def get(self, pid: str, period, steps: np.ndarray, agents: np.ndarray, edge_fn,
            vtype: np.ndarray, extended: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(rec [T, A, 2], edges_rec [T, A], gaps_rec [T, A] or None)`` of the window."""
        steps, agents = np.asarray(steps), np.asarray(agents)
        key = (pid, int(steps[0]) if len(steps) else -1, len(steps), len(agents), bool(extended))
        hit = self._entries.get(key)
        if (hit is not None and np.array_equal(hit[0], steps) and np.array_equal(hit[1], agents)
                and np.array_equal(hit[2], vtype)):
            self.hits += 1
            return hit[3:]
        rec = M.recorded_grid(period, steps, agents)
        edges = M.assign_edges(rec, edge_fn, M.ON_EDGE_TOLERANCE_M)
        gaps = M.leader_gaps(rec, vtype) if extended else None
        arrays = [a for a in (rec, edges, gaps) if a is not None]
        size = sum(a.nbytes for a in arrays)
        if key not in self._entries and self.used + size <= self.budget:
            for a in arrays:
                a.flags.writeable = False  # shared by later methods: nobody may change them
            self._entries[key] = (steps.copy(), agents.copy(), np.asarray(vtype).copy(),
                                  rec, edges, gaps)
            self.used += size
        return rec, edges, gaps


class _LongTermScores:
    """One seed's long-term protocol, period by period: :meth:`add` scores a period's
    rollout (and keeps its per-edge maps and, for the first period, the figure samples in
    ``result``), :meth:`finish` returns the mean over periods."""

    def __init__(self, net, cfg: EvalConfig, result: MethodResult, log, tag: str = "",
                 record: RecordSide | None = None):
        self.net, self.cfg, self.result, self.log, self.tag = net, cfg, result, log, tag
        self.record = record if record is not None else RecordSide(budget_mb=0)
        self.area = net.area_mask(cfg.area)
        self.lane_len = np.asarray(net.edge_lane_length, dtype=np.float64)
        self.scores: list[dict] = []
        self.maps: tuple[list, list, list, list] = ([], [], [], [])  # sim / rec density, speed

    def edge_fn(self, p):  # (edge, distance to its lanes): metrics count on-road points only
        return self.net.nearest_edge(p)

    def add(self, pid: str, period, ro, start: int, n: int) -> None:
        net, cfg, result, edge_fn, lane_len = (self.net, self.cfg, self.result, self.edge_fn,
                                                self.lane_len)
        sim = np.asarray(ro.pos, dtype=np.float64)
        agents = np.asarray(ro.agents)
        last = np.asarray(period.first_step + period.n_steps - 1)[agents]
        # the edge queries and leader gaps once, for the scores, maps and samples below; the
        # record's side once per window for all methods and seeds (self.record)
        vtype = np.asarray(period.vtype)[agents]
        rec, edges_rec, gaps_rec = self.record.get(pid, period, ro.steps, agents, edge_fn,
                                                   vtype, cfg.extended)
        near = M.nearest_edges(sim, edge_fn)
        edges_sim = M.on_road_edges(*near)
        # the simulation's headings once, for its leader search and its collision proxy
        heading = M.headings(sim) if cfg.extended else None
        gaps = (M.leader_gaps(sim, vtype, heading=heading), gaps_rec) if cfg.extended else None
        s = M.long_term_scores(sim, rec, net, edge_fn, lane_len, self.area, vtype=vtype,
                               destination=np.asarray(period.destination)[agents],
                               eligible=last <= start + n, extended=cfg.extended,
                               sim_nearest=near, rec_edges=edges_rec,
                               sim_gaps=None if gaps is None else gaps[0],
                               rec_gaps=None if gaps is None else gaps[1], sim_heading=heading)
        counters = getattr(ro, "counters", {}) or {}
        s["nan_guard"] = float(counters.get("nan_guard", 0))
        # vehicles of the record that never appear in the simulation (SUMO insertion failures)
        s["not_inserted"] = float((M.present(rec).any(0) & ~M.present(sim).any(0)).sum())
        s["teleports"] = float(counters.get("teleports", 0))
        if hasattr(ro, "route_stats"):  # simulator rollouts: distance from the own route
            s["cross_track_p90"] = ro.route_stats()["cross_track_p90"]
        # sanity (see method_flags): physical speed, and whether anything entered at all
        s["overspeed"] = M.overspeed_share(sim)
        s["peak_speed"] = M.peak_speed(sim)
        s["no_entry"] = float(bool(M.present(rec).any()) and not M.present(sim).any())
        self.scores.append(s)
        # per-edge maps (mean over steps) for the density/speed figure
        dens, spd, rdens, rspd = self.maps
        for pos, e, d_out, v_out in ((sim, edges_sim, dens, spd),
                                     (rec, edges_rec, rdens, rspd)):
            d_out.append(M.edge_density(e, lane_len).mean(0))
            mean, _ = M.edge_mean_speed(e, M.speeds(pos), n_edges=len(lane_len))
            v_out.append(_nanmean0(mean))
        if not result.samples:
            gap_sim, gap_rec = gaps or (M.leader_gaps(sim, vtype), M.leader_gaps(rec, vtype))
            result.samples = {"speed": M.kinematics(sim)["speed"], "gap": gap_sim.ravel(),
                              "rec_speed": M.kinematics(rec)["speed"],
                              "rec_gap": gap_rec.ravel()}
            result.example = {"period": pid, "sim": sim, "rec": rec, "agents": agents}
        self.log(f"    long term: period {pid}{self.tag} ({n} steps) density RMSE "
                 f"{s['density_rmse']:.2f} veh/km")

    def finish(self, cache) -> dict:
        """Mean over the scored periods; fills ``result.maps`` / ``rec_maps``."""
        if not self.scores:
            raise ValueError(f"{cache.root}: no test period long enough for the long-term "
                             f"protocol")
        dens, spd, rdens, rspd = self.maps
        self.result.maps = {"density": np.mean(dens, 0), "speed": _nanmean0(np.stack(spd))}
        self.result.rec_maps = {"density": np.mean(rdens, 0),
                                "speed": _nanmean0(np.stack(rspd))}
        return {k: float(_nanmean0(np.array([d.get(k, np.nan) for d in self.scores])))
                for k in self.scores[0]}


def _long_periods(cache, cfg: EvalConfig):
    """``(period id, period, start step, steps)`` of every test period long enough for the
    long-term protocol (at least 10 steps)."""
    horizon = int(round(cfg.long_s / 0.4))
    for pid in cache.period_ids("test"):
        period = cache.period(pid)
        start, n = _long_window(period, horizon)
        if n >= 10:
            yield pid, period, start, n


def evaluate_long(cache, rollout: RolloutFn, cfg: EvalConfig, seed: int, net,
                  result: MethodResult, log=print, record: RecordSide | None = None) -> dict:
    """Long-term protocol on every test period; fills ``result.maps`` / ``rec_maps`` too.
    ``record``: record-side quantities shared with other methods and seeds (:class:`RecordSide`)."""
    acc = _LongTermScores(net, cfg, result, log or (lambda *_: None), record=record)
    for pid, period, start, n in _long_periods(cache, cfg):
        acc.add(pid, period, _timed(rollout, period, start, n, seed, result.runtime), start, n)
    return acc.finish(cache)


def evaluate_long_seeds(cache, rollout: RolloutFn, cfg: EvalConfig, seeds: list[int], net,
                        results: dict[int, MethodResult], log=print,
                        record: RecordSide | None = None) -> dict[int, dict]:
    """:func:`evaluate_long` for one or several seeds with the rollouts stepped together:
    the long-term rollouts of every test period and seed run as episodes of one simulator
    state (``rollout.episodes``, :meth:`~lasil_pyg.sim.simulator.Simulator.run_episodes`),
    in batches of at most :data:`LONG_REPLICA_BUDGET_MB` of recorded positions, each scored
    (and dropped) as its batch ends. Each rollout is the one a one-at-a-time run makes, up
    to floating-point summation order. ``results[seed]`` receives the seed's runtime
    samples, maps and figure samples; returns ``{seed: scores}``. ``record`` (default: a
    new :class:`RecordSide`, shared by the seeds) may be shared with other methods too."""
    log = log or (lambda *_: None)
    seeds = [int(x) for x in seeds]
    record = record if record is not None else RecordSide()
    accs = {x: _LongTermScores(net, cfg, results[x], log, f", seed {x}", record) for x in seeds}
    jobs = [(pid, period, start, n, x) for pid, period, start, n in _long_periods(cache, cfg)
            for x in seeds]
    # [T, V, 2] float32 + [T, V] bool per rollout, on the device and again in numpy
    mb = [2 * (n + 1) * max(int(period.n_vehicles), 1) * 9 / 2**20
          for _, period, _, n, _ in jobs]
    i = 0
    while i < len(jobs):
        j, used = i + 1, mb[i]
        while j < len(jobs) and used + mb[j] <= LONG_REPLICA_BUDGET_MB:
            used += mb[j]
            j += 1
        group = jobs[i:j]
        t0 = time.perf_counter()
        ros = rollout.episodes([(period, start, n, x) for _, period, start, n, x in group])
        wall = (time.perf_counter() - t0) / len(group)
        for (pid, period, start, n, x), ro in zip(group, ros):
            agents = M.present(np.asarray(ro.pos)).sum(1).mean()
            results[x].runtime.append((float(agents), wall / max(n, 1)))
            accs[x].add(pid, period, ro, start, n)
        i = j
    return {x: accs[x].finish(cache) for x in seeds}


def _nanmean0(a: np.ndarray) -> np.ndarray:
    """NaN-ignoring mean over axis 0 without warnings (NaN where all are NaN)."""
    a = np.asarray(a, dtype=np.float64)
    ok = np.isfinite(a)
    n = ok.sum(0)
    s = np.where(ok, a, 0.0).sum(0)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def cache_fingerprint(cache) -> str:
    """SHA-256 over the cache's manifest and the files of its test periods (what the
    protocols read; the training periods enter through the SUMO calibration)."""
    root = Path(cache.root)
    h = hashlib.sha256(file_sha256(root / "manifest.json").encode())
    for pid in cache.period_ids("test"):
        for f in sorted((root / "periods" / pid).rglob("*")):
            if f.is_file():
                h.update(f"{f.relative_to(root)}:{file_sha256(f)}".encode())
    return h.hexdigest()


def evaluate_methods(cache, methods: dict[str, RolloutFn], net, protocol: str = "all",
                     seeds: list[int] | None = None, cfg: EvalConfig | None = None,
                     log=print, store: ResultStore | None = None) -> tuple[dict, dict]:
    """Run the protocols for every method and seed.

    With ``store`` (:class:`~lasil_pyg.eval_store.ResultStore`) every finished
    ``(method, seed)`` of a method with a ``fingerprint`` is saved at once, and with
    ``store.resume`` one stored under the same cache, settings, protocol, seed and method
    fingerprint is taken back instead of being computed.

    Returns ``(results, details)``: ``results[method]['short'|'long'][metric] = [per seed]``
    and ``details[method] = [MethodResult per seed]``.
    """
    cfg = cfg or EvalConfig()
    seeds = list(seeds or [0])
    log = log or (lambda *_: None)
    results: dict = {}
    details: dict = {}
    cache_fp = cache_fingerprint(cache) if store is not None else None
    record = RecordSide()  # the record's side of the long-term scores, for every method
    for name, fn in methods.items():
        results[name] = {"short": {}, "long": {}}
        details[name] = []
        digests, stored_all = {}, {}
        for seed in seeds:
            digests[seed] = (fingerprint(cache=cache_fp, cfg=cfg, protocol=protocol,
                                         seed=int(seed), method=fn.fingerprint)
                             if store is not None and hasattr(fn, "fingerprint") else None)
            stored_all[seed] = (store.load(name, seed, digests[seed])
                                if digests[seed] is not None else None)
        todo = [s for s in seeds if stored_all[s] is None]
        fresh = {s: MethodResult() for s in todo}
        long_done: dict = {}
        if protocol in ("long", "all") and cfg.batched and hasattr(fn, "episodes") and todo:
            log(f"[{name}] seeds {todo}: long-term protocol, the rollouts of all test periods "
                f"and seeds stepped together")
            t0 = time.perf_counter()
            long_done = evaluate_long_seeds(cache, fn, cfg, todo, net, fresh, log, record)
            log(f"[{name}] long-term protocol of {len(todo)} seed(s) done in "
                f"{time.perf_counter() - t0:.0f} s")
        for seed in seeds:
            digest, stored = digests[seed], stored_all[seed]
            if stored is not None:
                r = MethodResult(**stored)
                log(f"[{name}] seed {seed}: resumed from {store.paths(name, seed)[0]}")
                _collect(results[name], details[name], r)
                continue
            r = fresh[seed]
            t0 = time.perf_counter()
            if protocol in ("short", "all"):
                log(f"[{name}] seed {seed}: short-term protocol")
                r.short = evaluate_short(cache, fn, cfg, seed, net, r.runtime, log)
            if seed in long_done:
                r.long = long_done[seed]
            elif protocol in ("long", "all"):
                log(f"[{name}] seed {seed}: long-term protocol")
                r.long = evaluate_long(cache, fn, cfg, seed, net, r, log, record)
            log(f"[{name}] seed {seed} done in {time.perf_counter() - t0:.0f} s")
            if digest is not None:
                store.save(name, seed, digest, r)
            _collect(results[name], details[name], r)
    return results, details


def _collect(results: dict, details: list, r: MethodResult) -> None:
    """Append one seed's scores to ``results[proto][metric]`` and ``r`` to ``details``."""
    for proto in ("short", "long"):
        for k, v in getattr(r, proto).items():
            results[proto].setdefault(k, []).append(v)
    details.append(r)


# ---------------------------------------------------------------- flags
FLAG_OVERSPEED_SHARE = 0.0
"""A run is flagged when more than this share of its agent-steps moves faster than
:data:`lasil_pyg.metrics.PHYSICAL_SPEED_MAX_MS` (any at all, by default)."""


def _worst(values: list[float] | None) -> float | None:
    """Largest finite value over seeds (None when there is none)."""
    a = np.asarray(values if values is not None else [], dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def method_flags(r: dict) -> list[str]:
    """Why the scores of one method (``results[method]``) are not normal scores.

    Flags (worst seed): the NaN guard fired; agents moved faster than
    :data:`lasil_pyg.metrics.PHYSICAL_SPEED_MAX_MS` between two steps (short or long
    term); no vehicle entered a test period although the record has some; a paper metric
    has no finite value. Empty list: nothing to flag.
    """
    short, long = r.get("short", {}), r.get("long", {})
    flags = []
    nan = _worst(long.get("nan_guard"))
    if nan:
        flags.append(f"NaN guard fired ({nan:.3g} events per test period)")
    over = [v for v in (_worst(short.get("overspeed")), _worst(long.get("overspeed")))
            if v is not None]
    if over and max(over) > FLAG_OVERSPEED_SHARE:
        peak = _worst(long.get("peak_speed"))
        flags.append(f"{100 * max(over):.2g} % of agent-steps faster than "
                     f"{M.PHYSICAL_SPEED_MAX_MS:.0f} m/s"
                     + (f" (peak {peak:.0f} m/s)" if peak is not None else ""))
    none = _worst(long.get("no_entry"))
    if none:
        flags.append(f"no vehicle entered in {100 * none:.0f} % of the test periods")
    for proto, metrics in (("short", SHORT_METRICS), ("long", LONG_METRICS)):
        d = r.get(proto, {})
        for k, _ in metrics:
            if k in d and _worst(d[k]) is None:
                flags.append(f"no finite {proto}-term {k}")
    return flags


# ---------------------------------------------------------------- tables
def _fmt(values: list[float], key: str) -> str:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0 or not np.isfinite(v).any():
        return "–"
    scale = 100.0 if key in PERCENT else 1.0
    m = float(np.nanmean(v)) * scale
    if v.size == 1:
        return f"{m:.3g}" if abs(m) < 1e4 else f"{m:.0f}"
    s = float(np.nanstd(v)) * scale
    return f"{m:.3g} ± {s:.2g}"


def results_table(results: dict, title: str = "", synthetic: bool = False,
                  cfg: EvalConfig | None = None) -> str:
    """Markdown table in the paper's layout (methods x short/long metrics), mean ± std."""
    cfg = cfg or EvalConfig()
    cols = [("short", k, f"ST {h}") for k, h in SHORT_METRICS] + \
           [("long", k, f"LT {h}") for k, h in LONG_METRICS]
    n_seeds = max((len(v) for r in results.values() for p in r.values() for v in p.values()),
                  default=0)
    lines = []
    if title:
        lines.append(f"### {title}")
    if synthetic:
        lines.append("*Synthetic data (SUMO-generated traffic), not real pNEUMA recordings.*")
    lines.append(f"mean ± std over {n_seeds} seed(s); ST = short term ({cfg.short_s:.0f} s, "
                 f"{cfg.n_scenes} scenes x {cfg.n_rollouts} rollouts), LT = long term (up to "
                 f"{cfg.long_s:.0f} s from each test period's first step, clipped to the "
                 f"period)\n")
    flags = {name: method_flags(r) for name, r in results.items()}
    flagged = any(flags.values())
    lines.append("| method | " + " | ".join(c[2] for c in cols) + (" | flags" if flagged else "")
                 + " |")
    lines.append("|---" * (len(cols) + 1 + flagged) + "|")
    for name, r in results.items():
        mark = (" | " + ("FLAGGED" if flags[name] else "–")) if flagged else ""
        lines.append(f"| {name} | " + " | ".join(_fmt(r[p].get(k, []), k) for p, k, _ in cols)
                     + mark + " |")
    if flagged:
        lines.append("\nFLAGGED rows are failed or non-physical runs, not normal scores:")
        lines += [f"- {name}: " + "; ".join(f) for name, f in flags.items() if f]
    extra = [k for k in EXTRA_METRICS if any(k in r["long"] for r in results.values())]
    if extra:
        lines.append("\nBeyond the paper (long term): W1 = Wasserstein-1 (unit of the "
                     "quantity), JSD in bits, reached/collision in %, cross_track_p90 in m, "
                     "stuck / not_inserted = vehicles, nan_guard / teleports = events, "
                     f"overspeed = % of agent-steps faster than {M.PHYSICAL_SPEED_MAX_MS:.0f} "
                     "m/s, peak_speed in m/s, no_entry = % of test periods without any "
                     "simulated vehicle\n")
        lines.append("| method | " + " | ".join(extra) + " |")
        lines.append("|---" * (len(extra) + 1) + "|")
        for name, r in results.items():
            lines.append(f"| {name} | " + " | ".join(_fmt(r["long"].get(k, []), k)
                                                     for k in extra) + " |")
    return "\n".join(lines)


def summary(results: dict) -> dict:
    """``{method: {proto: {metric: {"mean", "std", "values"}}}}`` (JSON-friendly)."""
    out: dict = {}
    for name, r in results.items():
        out[name] = {}
        for proto, d in r.items():
            out[name][proto] = {}
            for k, v in d.items():
                a = np.asarray(v, dtype=np.float64)
                ok = np.isfinite(a)
                out[name][proto][k] = {
                    "mean": float(a[ok].mean()) if ok.any() else None,
                    "std": float(a[ok].std()) if ok.any() else None,
                    "values": [None if not math.isfinite(x) else float(x) for x in a]}
    return out


def write_results(results: dict, out: Path, title: str, synthetic: bool,
                  cfg: EvalConfig | None = None) -> str:
    """Write ``results.md`` (the table) and ``results.json`` (mean, std, values) to ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    table = results_table(results, title, synthetic, cfg)
    (out / "results.md").write_text(table + "\n")
    (out / "results.json").write_text(json.dumps(
        {"title": title, "synthetic": synthetic, "results": summary(results),
         "flags": {name: method_flags(r) for name, r in results.items()}}, indent=1))
    return table


def is_synthetic(cache) -> bool:
    """True when the cache was prepared from synthetic (``lasil-pyg synth``) data."""
    extra = getattr(cache.manifest, "extra", {}) or {}
    # prepare scores map matching against ground truth only for synthetic data sets
    if "synthetic" in extra:
        return bool(extra["synthetic"])
    return "matching" in extra  # caches prepared before the flag existed


def load_area(net, path: str | None) -> list[str] | None:
    if not path:
        return None
    from lasil_pyg.roads.network import load_evaluation_edges

    ids = load_evaluation_edges(path)
    return [e for e in ids if e in net.edge_index]


# ---------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", nargs="+", default=[],
                        help="checkpoint(s) evaluated as they are; name=PATH sets the row name")
    parser.add_argument("--bc", default=None,
                        help="a `bc` checkpoint: the paper's rows BC (no projection, no LQR) "
                             "and w/o Augmentation")
    parser.add_argument("--lasil", default=None,
                        help="a `lasil` checkpoint: the paper's row LASIL (with --ablations "
                             "also w/o On-road Projection and w/o LQR)")
    parser.add_argument("--naive-vae", default=None,
                        help="a `naive_vae` checkpoint: the paper's row w/o Context-conditioned")
    for variant, row in RL_ROWS.items():
        parser.add_argument(f"--{variant.replace('_', '-')}", dest=variant, default=None,
                            help=f"a `{variant}` RLModule checkpoint: the paper's row {row} "
                                 "(no projection, no LQR)")
    parser.add_argument("--cache", required=True, help="prepared cache directory")
    parser.add_argument("--protocol", choices=("short", "long", "all"), default="all")
    parser.add_argument("--seeds", type=V.positive_int, default=1,
                        help="number of evaluation seeds")
    parser.add_argument("--scenes", type=V.positive_int, default=32, help="short-term scenes")
    parser.add_argument("--rollouts", type=V.positive_int, default=20,
                        help="rollouts per scene (minADE)")
    parser.add_argument("--long-seconds", type=V.sim_seconds, default=800.0)
    parser.add_argument("--area", default=None,
                        help="evaluation-area file (edge ids); default all edges")
    parser.add_argument("--ablations", action="store_true",
                        help="also evaluate each checkpoint without projection / without LQR")
    parser.add_argument("--sumo", action="store_true",
                        help="also calibrate and evaluate the SUMO baseline")
    parser.add_argument("--out", default="results", help="output directory")
    add_resume_argument(parser)
    parser.add_argument("--figures", action="store_true", help="write the figures (PNG)")
    parser.add_argument("--wandb-run", default=None, help="log figures to this wandb run name")
    parser.add_argument("--no-batched", dest="batched", action="store_false",
                        help="run a learned method's rollouts one at a time (by default "
                             "the short-term rollouts of a scene, and the long-term rollouts "
                             "of all test periods and --seeds, step together in one "
                             "simulator, one policy forward per step; same results up to "
                             "float rounding)")
    parser.add_argument("--device", type=V.device, default="cpu")
    parser.add_argument("--threads", type=V.non_negative_int, default=1,
                        help="torch threads (0: torch's default; 1 is fastest for the small "
                             "scene graphs on a CPU)")


def add_resume_argument(parser: argparse.ArgumentParser) -> None:
    """``--resume`` of the commands that evaluate methods (``evaluate``, ``baseline``)."""
    parser.add_argument("--resume", action="store_true",
                        help="take back the (method, seed) results an earlier run with the "
                             "same cache, settings and checkpoints left in OUT/partial (e.g. "
                             "an interrupted one) instead of computing them again")


def evaluate_resumable(cache, methods: dict[str, RolloutFn], net, protocol: str,
                       seeds: list[int], cfg: EvalConfig, out: Path, resume: bool,
                       command: str = "evaluate") -> tuple[dict, dict]:
    """:func:`evaluate_methods` with every finished (method, seed) stored in
    ``out/partial`` (taken back with ``resume``); an interrupt exits with status 130 and
    says how to go on."""
    store = ResultStore(Path(out) / "partial", resume=resume)
    try:
        return evaluate_methods(cache, methods, net, protocol, seeds, cfg, store=store)
    except KeyboardInterrupt:
        print(f"lasil-pyg {command}: interrupted; the finished (method, seed) results are in "
              f"{store.root}: run the same command with --resume to go on", file=sys.stderr)
        raise SystemExit(130) from None


def _named(specs: list[str]) -> dict[str, str]:
    out = {}
    for s in specs:
        name, _, path = s.rpartition("=") if "=" in s else ("", "", s)
        if not Path(path).is_file():
            raise SystemExit(f"lasil-pyg evaluate: checkpoint not found: {path}")
        out[name or Path(path).stem] = path
    return out


def run(args: argparse.Namespace) -> int:
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.roads.network import RoadNetwork

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    cache = Cache(args.cache)
    net = RoadNetwork.load(cache.network_path)
    cfg = EvalConfig(n_scenes=args.scenes, n_rollouts=args.rollouts,
                     long_s=args.long_seconds, area=load_area(net, args.area),
                     batched=args.batched)
    flags = ("bc", "lasil", "naive_vae", *RL_ROWS)
    for flag in flags:
        path = getattr(args, flag, None)
        if path is not None and not Path(path).is_file():
            raise SystemExit(f"lasil-pyg evaluate: --{flag.replace('_', '-')} checkpoint not "
                             f"found: {path}")
    if not (args.ckpt or any(getattr(args, f, None) for f in flags)):
        raise SystemExit("lasil-pyg evaluate: give checkpoints with --ckpt and/or the "
                         "paper's rows with --bc / --lasil / --naive-vae / --marl / --marl-bc "
                         "/ --ps-gail / --rail")
    methods: dict[str, RolloutFn] = {}
    if args.sumo:
        from lasil_pyg.baselines.calibration import calibrate_cache

        cal = calibrate_cache(cache, Path(args.out))
        methods["SUMO"] = sumo_method(net, cache.network_path, cal)
    rl = {v: getattr(args, v) for v in RL_ROWS if getattr(args, v, None)}
    methods.update(paper_methods(net, args.bc, args.lasil, args.naive_vae, args.device,
                                 ablations=args.ablations, rl=rl))
    for name, path in _named(args.ckpt).items():
        methods[name] = learned_method(path, net, args.device)
        if args.ablations:
            methods[f"{name} (no projection)"] = learned_method(path, net, args.device,
                                                                project=False)
            methods[f"{name} (no LQR)"] = learned_method(path, net, args.device, lqr=False)
    results, details = evaluate_resumable(cache, methods, net, args.protocol,
                                          list(range(args.seeds)), cfg, Path(args.out),
                                          args.resume)
    synthetic = is_synthetic(cache)
    table = write_results(results, Path(args.out), f"Results on {cache.root.name}", synthetic,
                          cfg)
    print(table)
    if args.figures:
        from lasil_pyg.figures import write_all

        write_all(details, net, Path(args.out), wandb_run=args.wandb_run)
    print(f"wrote {args.out}/results.md and results.json")
    return 0
